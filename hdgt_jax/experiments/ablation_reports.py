"""The reports of an ablation sweep (``hdgt_jax.commands.ablations``): from the runs'
records, the mean and spread per variant (``summarise``), ``results.json``, the tables of
``results.md`` (``format_markdown``) and the val curves of ``val_curves.png``; the reports of
several sweeps of one base config that differ in their seeds (``merge``), e.g. seeds run on
different machines."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from hdgt_jax import evaluation, run_config
from hdgt_jax.metrics import GROUPS, METRICS, TRAJECTORY_GROUPS, TRAJECTORY_TYPES


def summarise(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean and sample standard deviation (0 for one run) over runs, per group and metric,
    and of the steps and wall-clock."""
    if not runs:
        return {}

    def stats(values):
        values = np.asarray(values, np.float64)
        spread = float(values.std(ddof=1)) if len(values) > 1 else 0.0
        return {"mean": float(values.mean()), "std": spread, "n": len(values)}

    out: dict[str, Any] = {
        "steps": stats([r["steps"] for r in runs]),
        "wall_clock_s": stats([r["wall_clock_s"] for r in runs]),
    }
    groups = [g for g in GROUPS + TRAJECTORY_GROUPS if all(g in r["metrics"] for r in runs)]
    for group in groups:
        out[group] = {k: stats([r["metrics"][group][k] for r in runs]) for k in METRICS}
        out[group]["num_targets"] = sorted({r["metrics"][group]["num_targets"] for r in runs})
    return out


def write_reports(workdir: str, results: Mapping[str, Any], quiet: bool = False) -> None:
    """``results.json``, ``results.md`` and ``val_curves.png`` in ``workdir`` (``quiet``:
    without saying so)."""
    with open(os.path.join(workdir, "results.json"), "w") as f:
        json.dump(evaluation.json_safe(results), f, indent=2, allow_nan=False)
    with open(os.path.join(workdir, "results.md"), "w") as f:
        f.write(format_markdown(results))
    plot_val_curves(results, os.path.join(workdir, "val_curves.png"))
    if not quiet:
        print(f"wrote {workdir}/results.json, results.md and val_curves.png", flush=True)


def _cell(stat: Mapping[str, float] | None, digits: int = 3) -> str:
    if not stat:
        return ""
    if stat["n"] < 2:
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def format_markdown(results: Mapping[str, Any]) -> str:
    """The tables of ``results.md``: overall, then one per agent type with targets."""
    mr = f"MR@{results['miss_threshold_m']:g}m"
    if results["budget_minutes"] > 0:
        budget = (
            f"every training run had {results['budget_minutes']:g} min of wall-clock "
            "(start-up and compilation included), its learning-rate schedule decaying to 0 at "
            "the budget's end"
        )
        steps_column = "steps in budget"
    else:
        budget = "equal steps: every training run trained its config's whole schedule"
        steps_column = "steps"
    lines = [
        "# Ablation sweep",
        "",
        f"Val split; {budget}; seeds {results['seeds']}; mean ± sample standard deviation "
        "over the seeds.",
        "",
        f"| variant | what changes | runs | {steps_column} | minADE (m) | minFDE (m) | {mr} | "
        "brier-minFDE | targets |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    problems = []
    for v in results["variants"]:
        head = f"| {v['variant']} | {v['description']} |"
        if v["status"] == "unavailable":
            lines.append(f"{head} {v['reason']} | | | | | | |")
            continue
        ok = [r for r in v["runs"] if r["status"] == "ok"]
        crashed = [r for r in v["runs"] if r["status"] != "ok"]
        problems += [f"- {v['variant']} seed {r['seed']}: {r['error']}" for r in crashed]
        runs = f"{len(ok)}" + (f" ({len(crashed)} crashed)" if crashed else "")
        if v.get("same_as"):
            runs += f" (= {v['same_as']})"
        s = v.get("summary") or {}
        o = s.get("overall", {})
        targets = "/".join(str(n) for n in o.get("num_targets", []))
        steps = ""
        if ok and v["kind"] != "constant_velocity":
            steps = _cell(s["steps"], 0)
        lines.append(
            f"{head} {runs} | {steps} | {_cell(o.get('minADE'))} | {_cell(o.get('minFDE'))} | "
            f"{_cell(o.get('MR'))} | {_cell(o.get('brier_minFDE'))} | {targets} |"
        )
    for group in GROUPS[1:]:
        rows = [v for v in results["variants"] if group in (v.get("summary") or {})]
        if not rows:
            continue
        lines += [
            "",
            f"## {group} targets",
            "",
            f"| variant | minADE (m) | minFDE (m) | {mr} | brier-minFDE | targets |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for v in rows:
            g = v["summary"][group]
            targets = "/".join(str(n) for n in g["num_targets"])
            lines.append(
                f"| {v['variant']} | {_cell(g['minADE'])} | {_cell(g['minFDE'])} | "
                f"{_cell(g['MR'])} | {_cell(g['brier_minFDE'])} | {targets} |"
            )
    lines += _trajectory_table(results)
    if problems:
        lines += ["", "## Crashed runs", "", *problems]
    return "\n".join(lines) + "\n"


def _trajectory_table(results: Mapping[str, Any]) -> list[str]:
    """minADE per trajectory type of the targets (Waymo's classes), one row per variant;
    the types that every variant's runs have targets of."""
    rows = [v for v in results["variants"] if v.get("summary")]
    names = [
        (name, group)
        for name, group in zip(TRAJECTORY_TYPES, TRAJECTORY_GROUPS, strict=True)
        if rows and all(group in v["summary"] for v in rows)
    ]
    if not names:
        return []
    counts = "/".join(
        "/".join(str(n) for n in rows[0]["summary"][g]["num_targets"]) for _, g in names
    )
    lines = [
        "",
        "## minADE (m) by trajectory type",
        "",
        "What each target does in its future, by Waymo Open Motion's classes "
        f"(`metrics.trajectory_types`); targets per type: {counts}.",
        "",
        "| variant | " + " | ".join(n.replace("_", " ") for n, _ in names) + " |",
        "| --- |" + " --- |" * len(names),
    ]
    for v in rows:
        cells = " | ".join(_cell(v["summary"][g]["minADE"]) for _, g in names)
        lines.append(f"| {v['variant']} | {cells} |")
    return lines


def plot_val_curves(results: Mapping[str, Any], path: str) -> None:
    """Val minADE against the step for every run (one colour per variant, one marker per
    seed, log scale); constant velocity as dashed lines."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 6))
    ax = fig.subplots()
    variants = [v for v in results["variants"] if v["status"] == "ran" and not v.get("same_as")]
    colours = colormaps["tab20"].resampled(max(len(variants), 1))
    for i, v in enumerate(variants):
        ok = [r for r in v["runs"] if r["status"] == "ok"]
        if v["kind"] == "constant_velocity":
            for j, r in enumerate(ok):
                value = r["metrics"]["overall"]["minADE"]
                label = "constant velocity" if j == 0 else None
                ax.axhline(value, linestyle="--", color="grey", linewidth=1, label=label)
            continue
        for j, r in enumerate(ok):
            steps, values = zip(*r["curve"], strict=True)
            ax.plot(
                steps,
                values,
                color=colours(i),
                marker="os^vD"[j % 5],  # one marker per seed
                markersize=3,
                linewidth=1,
                label=v["variant"] if j == 0 else None,
            )
    # Log scale: the first evaluations of a barely trained model are metres above the rest.
    ax.set_yscale("log")
    ax.set_xlim(left=0)
    ax.set_xlabel("step")
    ax.set_ylabel("val minADE (m)")
    per_run = (
        f"{results['budget_minutes']:g} min per run"
        if results["budget_minutes"] > 0
        else "equal steps"
    )
    ax.set_title(f"val minADE, {per_run}")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


# Fields that may differ between the sweeps ``merge`` combines: the first seed, and the
# graph cache that each sweep keeps in its own directory.
MERGE_MAY_DIFFER = ("seed", "data.cache_dir")


def merge(sweep_dirs: Sequence[str]) -> dict[str, Any]:
    """The ``results.json`` of several sweeps as one: every variant's runs of every sweep,
    their mean and spread recomputed. The sweeps must have the same budget and base config
    (``sweep.json``) apart from ``MERGE_MAY_DIFFER``, and no variant may have a seed twice:
    each is an error naming the sweeps and the fields or the run."""
    if len(sweep_dirs) < 2:
        raise ValueError(f"merging needs 2 or more sweep directories, got {list(sweep_dirs)}")
    loaded = []
    for d in sweep_dirs:
        pair = []
        for name in ("sweep.json", "results.json"):
            path = os.path.join(d, name)
            if not os.path.isfile(path):
                raise ValueError(f"{path}: not found; {d!r} is not a sweep directory with reports")
            with open(path) as f:
                pair.append(json.load(f))
        loaded.append((d, *pair))
    first_dir, first_settings, _ = loaded[0]
    for d, settings, _ in loaded[1:]:
        diffs = [
            diff
            for diff in run_config.config_differences(first_settings["config"], settings["config"])
            if diff.split(":", 1)[0] not in MERGE_MAY_DIFFER
        ]
        if first_settings["budget_s"] != settings["budget_s"]:
            diffs.insert(0, f"budget_s: {first_settings['budget_s']} -> {settings['budget_s']}")
        if diffs:
            raise ValueError(
                f"sweeps {first_dir!r} and {d!r} have other settings, their runs are not "
                f"comparable: {'; '.join(diffs)}"
            )
    variants: dict[str, dict[str, Any]] = {}
    seen: dict[tuple[str, int], str] = {}
    for d, _, results in loaded:
        for v in results["variants"]:
            entry = variants.setdefault(v["variant"], {**v, "runs": []})
            if v["status"] == "ran":
                entry["status"] = "ran"
            for run in v["runs"]:
                key = (v["variant"], run["seed"])
                if key in seen:
                    raise ValueError(
                        f"variant {key[0]} seed {key[1]} is in both {seen[key]!r} and {d!r}"
                    )
                seen[key] = d
                entry["runs"].append(run)
    for entry in variants.values():
        entry["runs"].sort(key=lambda r: r["seed"])
        entry["summary"] = summarise([r for r in entry["runs"] if r["status"] == "ok"])
        if not entry["runs"] and entry["status"] != "unavailable":
            entry["status"] = "not run"
    first_results = loaded[0][2]
    return {
        "budget_minutes": first_results["budget_minutes"],
        "seeds": sorted({seed for _, seed in seen}),
        "miss_threshold_m": first_results["miss_threshold_m"],
        "variants": list(variants.values()),
        "merged_from": list(sweep_dirs),
    }


def write_merged(out_dir: str, sweep_dirs: Sequence[str]) -> dict[str, Any]:
    """``merge`` of ``sweep_dirs`` written as the reports of ``out_dir`` (its ``sweep.json``
    the first sweep's), which may then be merged again."""
    results = merge(sweep_dirs)
    os.makedirs(out_dir, exist_ok=True)
    shutil.copyfile(os.path.join(sweep_dirs[0], "sweep.json"), os.path.join(out_dir, "sweep.json"))
    write_reports(out_dir, results)
    return results
