"""What every scene source offers (the protocol the loaders' splits and the synthetic
source implement, and that the cache and the feeding read)."""

from __future__ import annotations

from typing import Any, Protocol

from hdgt_jax.scene import Scene

# ----------------------------------------------------------------------------------------
# Scene sources and dataset dispatch
# ----------------------------------------------------------------------------------------


class SceneSource(Protocol):
    """The scenes of one split, by index; ``describe`` identifies them for the cache key."""

    dt: float
    num_history: int
    num_future: int

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Scene: ...

    def describe(self) -> dict[str, Any]: ...
