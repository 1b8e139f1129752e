"""The datasets, by name: which module reads each one and how a split is opened.

``DATASET_MODULES`` names the loader module of every file-based dataset; each meets the
contract of ``hdgt_jax.data.datasets.base.DatasetModule``. ``load_scenes`` opens a split of
any dataset (``synthetic`` included) as a ``SceneSource``."""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from hdgt_jax.data.datasets.base import SceneSource
from hdgt_jax.data.datasets.synthetic import SyntheticSource

# Loader modules of the file-based datasets, each a ``base.DatasetModule``; imported on first
# use, so that a synthetic run never loads lanelet2, pyarrow or protobuf. A new dataset is its
# module, one line here, its config and its tests.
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


def leaderboard_module(dataset: str) -> Any | None:
    """The dataset's ``hdgt_jax.leaderboard`` module (its benchmark metrics and submission
    writer), or None (synthetic, or a dataset without a benchmark)."""
    if dataset == "synthetic":
        return None
    name = dataset_module(dataset).LEADERBOARD
    return None if name is None else importlib.import_module(f"hdgt_jax.leaderboard.{name}")


def path_options() -> dict[str, tuple[str, str]]:
    """{option: (help, dataset)} of every dataset's ``PATH_OPTIONS``, for the commands that
    read paths; each option belongs to one dataset."""
    out = {}
    for name in DATASET_MODULES:
        for option, (_, help_text) in dataset_module(name).PATH_OPTIONS.items():
            out[option] = (help_text, name)
    return out


def add_path_options(parser: Any) -> None:
    """Adds every dataset's ``PATH_OPTIONS`` to a command's parser (``add_argument``, default
    None)."""
    for option, (help_text, _) in path_options().items():
        parser.add_argument(f"--{option}", default=None, help=help_text)


def given_path_options(args: Any) -> dict[str, Any]:
    """{option: value} of the path options in parsed ``args`` (``add_path_options``)."""
    return {o: getattr(args, o.replace("-", "_")) for o in path_options()}


def path_kwargs(dataset: str, given: Mapping[str, Any]) -> dict[str, Any]:
    """The ``scenes_from_path`` keywords of the options ``given`` ({option: value or None});
    ValueError for an option of another dataset."""
    own = dataset_module(dataset).PATH_OPTIONS
    out = {}
    for option, value in given.items():
        if value is None:
            continue
        if option not in own:
            owner = path_options()[option][1]
            raise ValueError(f"--{option} is for --dataset {owner} only")
        out[own[option][0]] = value
    return out


def scenes_of_paths(
    dataset: str,
    paths: Sequence[str],
    options: Mapping[str, Any],
    *,
    on_error: Callable[[str, ValueError], None] | None = None,
) -> Iterator:
    """The scenes of every path (``scenes_from_path`` with the path options), in order. A
    path without a scene (an empty file, a header-only CSV, a folder without track files) is
    said on stderr, ``0 scenes in PATH``; ValueError when no path has any.

    A path whose reading raises ValueError ends the iteration with that error, or with
    ``on_error`` is handed to ``on_error(path, error)`` (which may raise) and the next path
    is read (the scenes of the path read before the error have been yielded)."""
    import sys

    module = dataset_module(dataset)
    kwargs = path_kwargs(dataset, options)
    total = 0
    for path in paths:
        count = 0
        try:
            for scene in module.scenes_from_path(path, **kwargs):
                count += 1
                yield scene
        except ValueError as e:
            if on_error is None:
                raise
            on_error(path, e)
            total += count
            continue
        if not count:
            print(f"warning: 0 scenes in {path} (dataset {dataset!r})", file=sys.stderr)
        total += count
    if not total:
        raise ValueError(f"no {dataset} scene in {', '.join(paths)}")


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
