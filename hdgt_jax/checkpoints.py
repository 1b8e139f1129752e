"""Checkpoints of a training run: orbax managers for the periodic and the best state.

Layout under the run's ``checkpoints/`` directory::

  periodic/<step>/   the last ``keep`` periodic checkpoints (resume reads the newest)
  best/<step>/       the single best checkpoint by a validation metric (lower is better)
  damaged/           checkpoints found unreadable on resume, moved out of the way (kept)

Each checkpoint holds two items: ``state`` (the train-state pytree: step, parameters,
optimizer state) and ``extra`` (JSON: the RNG key data, the data-iterator position, the
validation metrics at that step).
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import jax
import orbax.checkpoint as ocp
from absl import logging
from jax.experimental import multihost_utils

_MAX_REPORT = 1000  # characters of orbax's tree-mismatch report quoted in the error
PERIODIC = "periodic"
BEST = "best"
DAMAGED = "damaged"
STATE_METADATA = "state/_METADATA"


class DamagedCheckpointError(ValueError):
    """A checkpoint whose files cannot be read (as opposed to one of another model)."""


class Checkpoints:
    """The periodic and best managers of one run directory.

    Args:
      directory: the run's checkpoint root (created if missing).
      keep: how many periodic checkpoints to keep.
      best_metric: name of the validation metric that ranks the ``best`` checkpoints.
    """

    def __init__(self, directory: str, *, keep: int = 3, best_metric: str = "minFDE"):
        if keep < 1:
            raise ValueError(f"train.keep_checkpoints must be >= 1, got {keep}")
        self.directory = os.path.abspath(directory)
        self.best_metric = best_metric
        # Both managers may save the same step at once (a periodic step that is also the best
        # so far): with several processes their barriers must not share a name (orbax names
        # them by step: "Barrier _async_write_complete.N is already ongoing").
        self.periodic = ocp.CheckpointManager(
            os.path.join(self.directory, PERIODIC),
            options=ocp.CheckpointManagerOptions(
                max_to_keep=keep, create=True, multiprocessing_options=_barriers(PERIODIC)
            ),
            item_names=("state", "extra"),
        )
        self.best = ocp.CheckpointManager(
            os.path.join(self.directory, BEST),
            options=ocp.CheckpointManagerOptions(
                max_to_keep=1,
                best_fn=lambda m: m[best_metric],
                best_mode="min",
                create=True,
                multiprocessing_options=_barriers(BEST),
            ),
            item_names=("state", "extra"),
        )
        # Kept in memory: the metrics of an asynchronous save are readable only once it ends.
        step = self.best.best_step()
        self._best_value = None if step is None else float(self.best.metrics(step)[best_metric])

    def latest_step(self) -> int | None:
        """Newest periodic step, or None for a fresh run."""
        return self.periodic.latest_step()

    def best_value(self) -> float | None:
        """The best checkpoint's metric value, or None when there is none yet."""
        return self._best_value

    def save(self, step: int, state: Any, extra: dict[str, Any]) -> None:
        """Saves a periodic checkpoint (asynchronously; ``wait`` blocks until it is on disk)."""
        self.periodic.save(step, args=_save_args(state, extra), force=True)

    def save_if_best(
        self, step: int, state: Any, extra: dict[str, Any], metrics: dict[str, float]
    ) -> bool:
        """Saves to ``best`` when ``metrics[best_metric]`` is finite and beats the stored best;
        returns whether it did."""
        value = float(metrics[self.best_metric])
        best = self.best_value()
        if not math.isfinite(value) or (best is not None and not value < best):
            return False
        self.best.save(
            step, args=_save_args(state, extra), metrics={self.best_metric: value}, force=True
        )
        self._best_value = value
        return True

    def resolve(self, which: str | int) -> tuple[ocp.CheckpointManager, int]:
        """Maps "latest", "best" or a step number to (manager, step); ValueError if absent."""
        if which == "best":
            step = self.best.best_step()
            if step is None:
                raise ValueError(
                    f"no best checkpoint in {self.directory}/{BEST}: no evaluation "
                    "has been saved yet"
                )
            return self.best, step
        if which == "latest":
            step = self.periodic.latest_step()
            if step is None:
                raise ValueError(f"no checkpoint in {self.directory}/{PERIODIC}")
            return self.periodic, step
        try:
            step = int(which)
        except ValueError:
            raise ValueError(
                f"checkpoint {which!r}: expected 'latest', 'best' or a step number"
            ) from None
        for manager in (self.periodic, self.best):
            if step in manager.all_steps():
                return manager, step
        available = sorted(set(self.periodic.all_steps()) | set(self.best.all_steps()))
        raise ValueError(
            f"no checkpoint at step {step} in {self.directory}; available: {available}"
        )

    def restore(self, which: str | int, abstract_state: Any) -> tuple[Any, dict[str, Any], int]:
        """Restores (state, extra, step) from "latest", "best" or a step.

        ``abstract_state`` gives the pytree structure, shapes, dtypes and shardings (e.g.
        ``jax.eval_shape`` of the init, with shardings attached).

        Raises:
          DamagedCheckpointError: the checkpoint's files cannot be read (missing, truncated
            or corrupted); the message names it, says why, and lists the other checkpoints.
          ValueError: the checkpoint was written for another model (different tree or shapes).
        """
        manager, step = self.resolve(which)
        return self._restore(manager, step, abstract_state)

    def restore_newest_intact(self, abstract_state: Any) -> tuple[Any, dict[str, Any], int]:
        """Restores the newest periodic checkpoint that can be read (the resume target).

        A damaged checkpoint newer than it is reported and moved to ``damaged/`` (kept for
        inspection, out of the managers' way, so that the resumed run can save that step
        again). Raises DamagedCheckpointError when none can be read, ValueError for a
        checkpoint of another model.
        """
        failures = []
        for step in sorted(self.periodic.all_steps(), reverse=True):
            try:
                result = self._restore(self.periodic, step, abstract_state)
            except DamagedCheckpointError as e:
                failures.append(str(e))
                moved = self._set_aside(PERIODIC, step)
                logging.warning("%s; moved to %s, trying an older checkpoint", e, moved)
                print(f"warning: {e}; moved it to {moved} and trying an older checkpoint")
                continue
            if failures:
                print(f"resuming from the newest intact checkpoint, step {step}")
            return result
        raise DamagedCheckpointError(
            f"no periodic checkpoint in {self.directory}/{PERIODIC} can be read: "
            + " | ".join(failures)
            + ". Start a new run in another workdir (or remove the checkpoints)"
        )

    def _restore(
        self, manager: ocp.CheckpointManager, step: int, abstract_state: Any
    ) -> tuple[Any, dict[str, Any], int]:
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state), extra=ocp.args.JsonRestore()
        )
        where = os.path.join(str(manager.directory), str(step))
        try:
            restored = manager.restore(step, args=args)
        except Exception as e:  # noqa: BLE001 - orbax / tensorstore raise many types
            # Only now read the saved tree (a successful restore needs no second read).
            on_disk = _saved_tree(where)
            if on_disk is None:
                raise DamagedCheckpointError(
                    f"checkpoint {where} cannot be read: its state metadata "
                    f"({STATE_METADATA}) is missing or damaged. {self._others(manager, step)}"
                ) from e
            mismatch = _tree_mismatch(on_disk, abstract_state)
            if mismatch:
                raise ValueError(
                    f"checkpoint {where} does not fit the train state built from the config: "
                    f"it was written for another model (config or code version): {mismatch}"
                ) from e
            raise DamagedCheckpointError(
                f"checkpoint {where} cannot be read: its files are truncated or corrupted "
                f"({type(e).__name__}: {_summary(e)}). {self._others(manager, step)}"
            ) from e
        return restored["state"], dict(restored["extra"]), step

    def _others(self, manager: ocp.CheckpointManager, step: int) -> str:
        """The other checkpoints whose metadata can be read, for an error message."""
        others = [
            f"step {s}" + (" (best)" if name == BEST else "")
            for name, m in ((PERIODIC, self.periodic), (BEST, self.best))
            for s in m.all_steps()
            if (m, s) != (manager, step)
            and _saved_tree(os.path.join(str(m.directory), str(s))) is not None
        ]
        if not others:
            return "No other readable checkpoint"
        steps = ", ".join(others)
        return f"Readable checkpoints: {steps} (evaluate one with --checkpoint STEP or best)"

    def _set_aside(self, kind: str, step: int) -> str:
        """Moves a checkpoint to ``damaged/`` (process 0 does, on the shared directory)."""
        manager = self.periodic if kind == PERIODIC else self.best
        target = os.path.join(self.directory, DAMAGED, f"{kind}_{step}")
        if jax.process_index() == 0:
            target += f"_{int(time.time())}"
            os.makedirs(os.path.dirname(target), exist_ok=True)
            os.replace(os.path.join(str(manager.directory), str(step)), target)
        if jax.process_count() > 1:
            multihost_utils.sync_global_devices(f"checkpoint {kind} {step} set aside")
        manager.reload()
        return target

    def wait(self) -> None:
        """Blocks until every pending asynchronous save is on disk."""
        self.periodic.wait_until_finished()
        self.best.wait_until_finished()

    def close(self) -> None:
        self.periodic.close()
        self.best.close()


def _barriers(kind: str) -> ocp.options.MultiprocessingOptions:
    """Multi-process options of one manager: barrier names of its own."""
    return ocp.options.MultiprocessingOptions(barrier_sync_key_prefix=f"hdgt_{kind}")


def _save_args(state: Any, extra: dict[str, Any]) -> ocp.args.Composite:
    return ocp.args.Composite(state=ocp.args.StandardSave(state), extra=ocp.args.JsonSave(extra))


def _saved_tree(step_dir: str) -> dict[str, tuple[int, ...]] | None:
    """{key path: shape} of a checkpoint's saved state, from its metadata; None when
    the metadata is missing, unreadable or empty."""
    try:
        meta = ocp.StandardCheckpointer().metadata(os.path.join(step_dir, "state"))
    except Exception:  # noqa: BLE001 - any read failure means the same: damaged
        return None
    leaves = jax.tree_util.tree_leaves_with_path(getattr(meta, "item_metadata", meta))
    out = {_path(path): tuple(leaf.shape) for path, leaf in leaves if hasattr(leaf, "shape")}
    return out or None


def _tree_mismatch(saved: dict[str, tuple[int, ...]], abstract: Any) -> str:
    """What differs between the saved tree and the expected one ("" when they fit; dtypes
    are cast on restore)."""
    expected = {
        _path(path): tuple(getattr(leaf, "shape", ()))  # python scalars: ()
        for path, leaf in jax.tree_util.tree_leaves_with_path(abstract)
    }
    missing = sorted(set(expected) - set(saved))
    extra = sorted(set(saved) - set(expected))
    shapes = [
        f"{k}: saved {saved[k]}, expected {expected[k]}"
        for k in sorted(set(saved) & set(expected))
        if saved[k] != expected[k]
    ]
    parts = []
    if missing:
        parts.append(f"{len(missing)} parameter(s) missing, e.g. {missing[:3]}")
    if extra:
        parts.append(f"{len(extra)} unexpected, e.g. {extra[:3]}")
    if shapes:
        parts.append(f"{len(shapes)} of another shape, e.g. {shapes[:3]}")
    return "; ".join(parts)


def _path(path: tuple) -> str:
    """A key path as "a/b/0/c", whatever the containers (saved trees are dicts and lists)."""
    return "/".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def _summary(error: BaseException) -> str:
    """The first line of an orbax / tensorstore error, without the store spec it dumps."""
    text = str(error).split("See full TensorStore details")[0].strip()
    return text.splitlines()[0][:_MAX_REPORT] if text else type(error).__name__
