"""Matplotlib drawings of one padded scene graph (global frame), with optional predictions."""

from __future__ import annotations

import re

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hdgt_jax.batch import SceneGraph
from hdgt_jax.enums import AgentType, SignType
from hdgt_jax.ops import geometry

_AGENT_COLORS = {
    int(AgentType.VEHICLE): "tab:blue",
    int(AgentType.PEDESTRIAN): "tab:green",
    int(AgentType.CYCLIST): "tab:purple",
    int(AgentType.OTHER): "tab:gray",
}
_SIGN_COLORS = {
    int(SignType.CROSSWALK): "gold",
    int(SignType.STOP_SIGN): "red",
    int(SignType.SPEED_BUMP): "orange",
    int(SignType.DRIVEWAY): "khaki",
    int(SignType.ROAD_EDGE): "black",
    int(SignType.ROAD_EDGE_MEDIAN): "dimgray",
}


def draw_graph(
    ax,
    graph: SceneGraph,
    trajectories: np.ndarray | None = None,
    probabilities: np.ndarray | None = None,
    title: str | None = None,
) -> None:
    """Draws lanes, signs, agent histories (solid), ground-truth futures (dashed) and, if given,
    predicted modes (global ``trajectories [A, K, F, 2]``, alpha by ``probabilities [A, K]``)
    for the target agents. ``graph`` holds one scene (no batch axis), numpy arrays."""
    g = graph
    for p in np.flatnonzero(g.lane_mask):
        pts = geometry.to_global(np.asarray(g.lane_points[p], np.float64), g.lane_ref[p])
        ax.plot(pts[:, 0], pts[:, 1], color="lightgray", lw=1.0, zorder=1)
        ax.annotate("", pts[-1], pts[-2], arrowprops={"arrowstyle": "->", "color": "silver"})
    for s in np.flatnonzero(g.sign_mask):
        pts = geometry.to_global(np.asarray(g.sign_points[s], np.float64), g.sign_ref[s])
        sign_type = SignType(int(g.sign_type[s]))
        color = _SIGN_COLORS.get(int(sign_type), "peru")
        if sign_type.is_polygon:
            ax.fill(pts[:, 0], pts[:, 1], color=color, alpha=0.5, zorder=2)
        else:
            dashed = sign_type in (SignType.LINE_BROKEN_WHITE, SignType.LINE_BROKEN_YELLOW)
            ax.plot(pts[:, 0], pts[:, 1], color=color, lw=0.8, ls="--" if dashed else "-", zorder=2)
    for i in np.flatnonzero(g.agent_mask):
        color = _AGENT_COLORS.get(int(g.agent_type[i]), "tab:gray")
        ref = np.asarray(g.agent_ref[i], np.float64)
        hist = geometry.to_global(np.asarray(g.agent_hist[i, :, :2], np.float64), ref)
        target = bool(g.agent_is_target[i])
        ax.plot(hist[:, 0], hist[:, 1], color=color, lw=2.0 if target else 1.0, zorder=4)
        ax.scatter(
            ref[0],
            ref[1],
            color=color,
            s=25 if target else 8,
            zorder=5,
            edgecolors="black" if target else "none",
        )
        fut_mask = np.asarray(g.agent_future_mask[i])
        if fut_mask.any():
            fut = geometry.to_global(np.asarray(g.agent_future[i], np.float64), ref)[fut_mask]
            ax.plot(fut[:, 0], fut[:, 1], color=color, ls="--", lw=1.0, zorder=3)
        if trajectories is not None and target:
            probs = np.ones(trajectories.shape[1]) if probabilities is None else probabilities[i]
            for k in range(trajectories.shape[1]):
                alpha = float(np.clip(0.15 + 0.85 * probs[k] / max(probs.max(), 1e-6), 0, 1))
                traj = trajectories[i, k]
                ax.plot(traj[:, 0], traj[:, 1], color="tab:red", alpha=alpha, lw=1.2, zorder=6)
    ax.set_aspect("equal")
    if title:
        ax.set_title(title, fontsize=9)


def save_graph_plot(path, graph: SceneGraph, **kwargs) -> None:
    """Draws one scene into a PNG file at ``path``."""
    fig, ax = plt.subplots(figsize=(8, 8))
    draw_graph(ax, graph, **kwargs)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def file_name(name: str) -> str:
    """``name`` (e.g. a scene id) with every character a file name should not hold as "_",
    and no leading dot (``..`` is no directory, ``.x`` no hidden file)."""
    out = re.sub(r"[^A-Za-z0-9_.-]+", "_", name)
    return re.sub(r"^\.+", lambda m: "_" * len(m.group(0)), out) or "_"


class UniqueNames:
    """File stems for scene ids, distinct within one output directory: ``file_name(id)``,
    then ``-2``, ``-3``, ... where two ids give the same stem (``x/y`` and ``x_y``, or one id
    twice). ``stem(id)`` returns the stem and whether it had to be changed."""

    def __init__(self):
        self._used: set[str] = set()

    def stem(self, name: str) -> tuple[str, bool]:
        base = file_name(name)
        stem, k = base, 1
        while stem.lower() in self._used:  # also distinct on case-insensitive file systems
            k += 1
            stem = f"{base}-{k}"
        self._used.add(stem.lower())
        return stem, stem != base
