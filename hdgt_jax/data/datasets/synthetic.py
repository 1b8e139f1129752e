"""The synthetic dataset: scenes of ``hdgt_jax.data.simulators.synthetic`` as a scene source."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from hdgt_jax.data.datasets.base import jsonable
from hdgt_jax.scene import Scene


@dataclasses.dataclass(frozen=True)
class SyntheticSource:
    """Procedurally generated scenes (``hdgt_jax.data.simulators.synthetic``); scene i is a pure
    function
    of (split, seed, i), so nothing is stored and every split is reproducible.

    ``overrides`` replaces fields of the preset's ``SyntheticConfig`` (e.g. ``max_agents``).
    """

    split: str
    num_scenes: int
    seed: int
    preset: str
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.num_scenes < 1:
            raise ValueError(f"data.num_{self.split}_scenes must be >= 1, got {self.num_scenes}")
        self.synthetic_config()  # fail early on an unknown preset

    def synthetic_config(self):
        from hdgt_jax.data.simulators import synthetic

        presets = {"interaction": synthetic.INTERACTION_LIKE, "waymo": synthetic.WAYMO_LIKE}
        if self.preset not in presets:
            raise ValueError(
                f"data.preset: unknown synthetic preset {self.preset!r}; known: {sorted(presets)}"
            )
        known = {f.name for f in dataclasses.fields(synthetic.SyntheticConfig)}
        unknown = sorted(set(self.overrides) - known)
        if unknown:
            raise ValueError(
                f"data.synthetic.{unknown[0]}: not a SyntheticConfig field; known: {sorted(known)}"
            )
        return dataclasses.replace(presets[self.preset], **self.overrides)

    @property
    def dt(self) -> float:
        return float(self.synthetic_config().dt)

    @property
    def num_history(self) -> int:
        return int(self.synthetic_config().num_history)

    @property
    def num_future(self) -> int:
        return int(self.synthetic_config().num_future)

    def __len__(self) -> int:
        return self.num_scenes

    def __getitem__(self, index: int) -> Scene:
        from hdgt_jax.data.simulators import synthetic

        if not 0 <= index < self.num_scenes:
            raise IndexError(f"scene {index} outside the {self.num_scenes} {self.split} scenes")
        return synthetic.make_scene(
            index, split=self.split, seed=self.seed, cfg=self.synthetic_config()
        )

    def describe(self) -> dict[str, Any]:
        return {
            "dataset": "synthetic",
            "split": self.split,
            "num_scenes": self.num_scenes,
            "seed": self.seed,
            "generator": jsonable(dataclasses.asdict(self.synthetic_config())),
        }
