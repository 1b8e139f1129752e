"""Where a run's numbers and pictures go: metrics.jsonl, TensorBoard, curve and scene plots."""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

from matplotlib.figure import Figure  # no pyplot: no global backend state, no display needed
from tensorboardX import SummaryWriter

from hdgt_jax import files


def flatten(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """``{"val": {"overall": {"minADE": 1}}}`` -> ``{"val/overall/minADE": 1.0}``."""
    out: dict[str, float] = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, prefix=f"{name}/"))
        else:
            out[name] = float(value)
    return out


class MetricWriter:
    """Appends one JSON object per logged step to ``metrics.jsonl`` and mirrors the scalars to
    TensorBoard (``tensorboard/``).

    On resume (``start_step`` > 0) rows beyond ``start_step`` (written after the checkpoint
    being resumed) are dropped, so the file reads as one uninterrupted run.
    """

    def __init__(self, workdir: str, *, start_step: int = 0, enabled: bool = True):
        self.path = os.path.join(workdir, "metrics.jsonl")
        self.enabled = enabled
        if enabled:  # a link's target, some other file of the user's, is not rewritten
            files.refuse_symlink(self.path, "metrics log")
        self.rows: list[dict[str, Any]] = (
            [row for row in read_metrics(self.path) if row["step"] <= start_step]
            if start_step > 0
            else []
        )
        if not enabled:
            self._tb = None
            return
        with files.atomic_file(self.path) as f:
            for row in self.rows:
                f.write(json.dumps(row) + "\n")
        self._tb = SummaryWriter(logdir=os.path.join(workdir, "tensorboard"))

    def write(self, step: int, metrics: Mapping[str, Any]) -> dict[str, Any]:
        """Logs ``metrics`` (nested dicts allowed) at ``step``; returns the flat row."""
        row = {"step": int(step), **flatten(metrics)}
        self.rows.append(row)
        if self.enabled:
            with open(self.path, "a") as f:
                f.write(json.dumps(row) + "\n")
            for key, value in row.items():
                if key != "step" and math.isfinite(value):
                    self._tb.add_scalar(key, value, global_step=step)
            self._tb.flush()
        return row

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def read_metrics(path: str) -> list[dict[str, Any]]:
    """The rows of a ``metrics.jsonl`` file ([] if it does not exist).

    A torn last line (a crash while it was written) is dropped with a warning; a damaged line
    before it is a ValueError naming the file and line. Where a step appears twice (a run
    restarted without a checkpoint in between) its last row wins.
    """
    if not os.path.exists(path):
        return []
    with open(path) as f:
        lines = [(n, line) for n, line in enumerate(f, start=1) if line.strip()]
    rows: dict[int, dict[str, Any]] = {}
    for k, (n, line) in enumerate(lines):
        try:
            row = json.loads(line)
            step = int(row["step"])
        except (ValueError, KeyError, TypeError) as e:
            if k == len(lines) - 1:
                warnings.warn(
                    f"{path}: dropped its torn last line {n} (a crash mid-write?): {line[:80]!r}",
                    stacklevel=2,
                )
                break
            raise ValueError(
                f"{path}: line {n} is not a metrics row ({e}): {line[:80]!r}. Fix or delete "
                "the line; the checkpoints are not affected"
            ) from None
        rows.pop(step, None)
        rows[step] = row
    return sorted(rows.values(), key=lambda r: r["step"])


# ----------------------------------------------------------------------------------------
# Plots
# ----------------------------------------------------------------------------------------


def plot_curves(
    rows: Sequence[Mapping[str, Any]], path: str, *, baseline: Mapping[str, float] | None = None
) -> None:
    """Training curves: losses, validation minADE/minFDE (with the constant-velocity baseline
    as dashed lines) and the learning rate, against the step."""
    fig = Figure(figsize=(15, 4))
    axes = fig.subplots(1, 3)
    loss_keys = sorted(
        {k for r in rows for k in r if k.startswith("train/") and k.endswith("loss")}
    )
    _plot_series(axes[0], rows, loss_keys, log=True)
    axes[0].set_title("training loss")
    val_keys = [
        k for k in ("val/overall/minADE", "val/overall/minFDE") if any(k in r for r in rows)
    ]
    _plot_series(axes[1], rows, val_keys, marker="o")
    for name, value in (baseline or {}).items():
        axes[1].axhline(value, linestyle="--", color="grey", linewidth=1)
        axes[1].annotate(
            f"const. velocity {name}",
            (0, value),
            fontsize=7,
            color="grey",
            xycoords=("axes fraction", "data"),
            va="bottom",
        )
    axes[1].set_title("validation (m)")
    _plot_series(axes[2], rows, ["train/lr"])
    axes[2].set_title("learning rate")
    for ax in axes:
        ax.set_xlabel("step")
    fig.tight_layout()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=100)


def _plot_series(ax, rows, keys, *, log: bool = False, marker: str | None = None) -> None:
    for key in keys:
        points = [(r["step"], r[key]) for r in rows if key in r and math.isfinite(r[key])]
        if points:
            steps, values = zip(*points, strict=True)
            ax.plot(steps, values, label=key.split("/", 1)[-1], marker=marker, markersize=3)
    if log and any(ax.get_lines()):
        ax.set_yscale("log")
    if keys:
        ax.legend(fontsize=7)
