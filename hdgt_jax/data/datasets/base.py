"""The contracts of the data layer: ``SceneSource`` (what every split offers: the loaders'
splits and the synthetic source implement it; the cache and the feeding read it) and
``DatasetModule`` (what a dataset's loader module offers; ``registry`` lists the modules and
every caller reads them through it)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any, Protocol

import numpy as np

from hdgt_jax.scene import Scene


class SceneSource(Protocol):
    """The scenes of one split, by index; ``describe`` identifies them for the cache key."""

    dt: float
    num_history: int
    num_future: int

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Scene: ...

    def describe(self) -> dict[str, Any]: ...


class DatasetModule(Protocol):
    """A file-based dataset's loader module (``registry.DATASET_MODULES``).

    Module attributes:
      DT: seconds between steps. NUM_HISTORY, NUM_FUTURE: observed and future steps of a
        scene (graph configs are sized by them).
      LEADERBOARD: the name of the dataset's module in ``hdgt_jax.leaderboard`` (its own
        metric definitions and its submission writer), or None.
      PATH_OPTIONS: {command-line option: (keyword of ``scenes_from_path``, help)}: what a
        path needs beside itself (INTERACTION: ``--map``, the map of a track CSV); the
        commands that read paths (``hdgt-inspect``, ``hdgt-predict``) offer these options.

    Functions:
      open_split(data_dir, split, num_scenes, *, cache_dir): the split ("train" | "val" |
        "test") of a dataset directory as a ``SceneSource`` (``num_scenes`` <= 0: all).
      scenes_from_path(path, **options): the scenes of one file or directory.
    """

    DT: float
    NUM_HISTORY: int
    NUM_FUTURE: int
    LEADERBOARD: str | None
    PATH_OPTIONS: Mapping[str, tuple[str, str]]

    def open_split(
        self, data_dir: str, split: str, num_scenes: int = 0, *, cache_dir: str = ""
    ) -> SceneSource: ...

    def scenes_from_path(self, path: str, **options: Any) -> Iterator[Scene]: ...


def jsonable(value: Any) -> Any:
    """Makes dataclass dicts JSON-stable (int keys -> str, tuples -> lists, numpy -> python):
    what ``SceneSource.describe`` returns goes into cache keys and manifests."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value
