"""The datasets, by name: which module reads each one and how a split is opened.

``DATASET_MODULES`` names the loader module of every file-based dataset; each meets the
contract of ``hdgt_jax.data.datasets.base.DatasetModule``. ``load_scenes`` opens a split of
any dataset (``synthetic`` included) as a ``SceneSource``."""

from __future__ import annotations

import importlib
import os
from collections.abc import Mapping
from typing import Any

from hdgt_jax.data.datasets.base import SceneSource
from hdgt_jax.data.datasets.synthetic import SyntheticSource

# Loader modules of the file-based datasets. Each has ``open_split(data_dir, split, num_scenes,
# *, cache_dir)`` -> SceneSource and ``scenes_from_path(path, ...)``; imported on first use, so
# that a synthetic run never loads lanelet2, pyarrow or protobuf.
DATASET_MODULES: dict[str, str] = {
    "interaction": "hdgt_jax.data.datasets.interaction",
    "waymo": "hdgt_jax.data.datasets.waymo",
    "argoverse2": "hdgt_jax.data.datasets.argoverse2",
}


def dataset_module(dataset: str) -> Any:
    """The loader module of a file-based dataset."""
    if dataset not in DATASET_MODULES:
        known = ["synthetic", *sorted(DATASET_MODULES)]
        raise ValueError(f"data.dataset: no loader for dataset {dataset!r}; known: {known}")
    return importlib.import_module(DATASET_MODULES[dataset])


def load_scenes(
    dataset: str,
    split: str,
    *,
    data_dir: str = "",
    num_scenes: int = 0,
    preset: str = "",
    seed: int = 0,
    synthetic_overrides: Mapping[str, Any] | None = None,
    cache_dir: str = "",
) -> SceneSource:
    """Returns the scene source of ``split`` of ``dataset``.

    Args:
      dataset: "synthetic" or a name in ``DATASET_MODULES``.
      split: "train", "val" or "test".
      data_dir: root of the dataset files (file-based datasets only); it must exist and hold
        at least one entry.
      num_scenes: how many scenes (synthetic: required; file-based: <= 0 for all).
      preset: synthetic generator preset ("interaction" or "waymo").
      seed: synthetic generator seed.
      synthetic_overrides: ``SyntheticConfig`` fields replacing the preset's values.
      cache_dir: where file-based loaders keep their indexes (next to the graph cache).
    """
    if dataset == "synthetic":
        return SyntheticSource(
            split=split,
            num_scenes=num_scenes,
            seed=seed,
            preset=preset,
            overrides=dict(synthetic_overrides or {}),
        )
    check_data_dir(data_dir, dataset)
    return dataset_module(dataset).open_split(data_dir, split, num_scenes, cache_dir=cache_dir)


def check_data_dir(data_dir: str, dataset: str) -> None:
    """Raises a ValueError naming the path when a dataset's directory is missing or empty."""
    if not data_dir:
        raise ValueError(
            f"data.data_dir is not set: dataset {dataset!r} is read from files; pass "
            f"--config.data.data_dir=/path/to/{dataset}"
        )
    if not os.path.isdir(data_dir):
        raise ValueError(f"data.data_dir {data_dir!r} (dataset {dataset!r}) does not exist")
    if not os.listdir(data_dir):
        raise ValueError(f"data.data_dir {data_dir!r} (dataset {dataset!r}) is empty")
