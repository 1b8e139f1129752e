"""Checkpoints of a training run: orbax managers for the periodic and the best state.

Layout under the run's ``checkpoints/`` directory::

  periodic/<step>/   the last ``keep`` periodic checkpoints (resume reads the newest)
  best/<step>/       the single best checkpoint by a validation metric (lower is better)

Each checkpoint holds two items: ``state`` (the train-state pytree: step, parameters,
optimizer state) and ``extra`` (JSON: the RNG key data, the data-iterator position, the
validation metrics at that step).
"""

from __future__ import annotations

import math
import os
from typing import Any

import orbax.checkpoint as ocp

_MAX_REPORT = 1000  # characters of orbax's tree-mismatch report quoted in the error
PERIODIC = "periodic"
BEST = "best"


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
        self.periodic = ocp.CheckpointManager(
            os.path.join(self.directory, PERIODIC),
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True),
            item_names=("state", "extra"),
        )
        self.best = ocp.CheckpointManager(
            os.path.join(self.directory, BEST),
            options=ocp.CheckpointManagerOptions(
                max_to_keep=1, best_fn=lambda m: m[best_metric], best_mode="min", create=True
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
        """
        manager, step = self.resolve(which)
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state), extra=ocp.args.JsonRestore()
        )
        try:
            restored = manager.restore(step, args=args)
        except ValueError as e:
            # Orbax prints both trees in full; lead with what happened.
            raise ValueError(
                f"checkpoint {manager.directory}/{step} does not fit the train state built "
                "from the config: it was written for another model (config or code version). "
                f"Orbax reports: {str(e)[:_MAX_REPORT]} ..."
            ) from e
        return restored["state"], dict(restored["extra"]), step

    def wait(self) -> None:
        """Blocks until every pending asynchronous save is on disk."""
        self.periodic.wait_until_finished()
        self.best.wait_until_finished()

    def close(self) -> None:
        self.periodic.close()
        self.best.close()


def _save_args(state: Any, extra: dict[str, Any]) -> ocp.args.Composite:
    return ocp.args.Composite(state=ocp.args.StandardSave(state), extra=ocp.args.JsonSave(extra))
