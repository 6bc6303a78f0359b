"""Sweep figures: best 100-episode average against a grid key (the paper's Fig. 5a/5b).

One curve per value of a second grid key; each marker is the **median** over
the trials (seeds) of the point, the error bar spans their minimum to maximum
(the paper's Fig. 5 bars are max/min over 10 trials as well). PNG by default,
SVG or PDF by the output file's extension.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

from labrl.errors import InputError  # noqa: E402
from labrl.plots import SUPPORTED, save_figure  # noqa: E402

#: Axis names of the keys the paper sweeps; other keys are shown as they are.
KEY_LABELS = {
    "reservoir.input_bias": "input bias b",
    "reservoir.input_scale": "input scaling \u03bc",
    "backend.dde.feedback_strength": "feedback strength \u03ba",
    "backend.dde.noise_strength": "noise strength",
    "backend.sim.noise_std": "measurement noise (std)",
    "agent.alpha": "learning rate \u03b1",
    "agent.gamma": "discount rate \u03b3",
}
MARKERS = ["D", "o", "s", "^", "v", "P", "X", "*"]


def key_label(key: str) -> str:
    """A readable axis or legend name for a dotted recipe key."""
    return KEY_LABELS.get(key, key)


def _number(text: str) -> float | None:
    try:
        v = yaml.safe_load(text)
    except yaml.YAMLError:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v)


def load_sweep(sweep_dir: str | Path) -> tuple[list[dict[str, str]], dict[str, Any]]:
    """The latest row of every trial in DIR/trials.csv, and DIR/sweep.json.

    Raises:
        InputError: ``sweep_dir`` has no trials.csv.
    """
    d = Path(sweep_dir)
    path = d / "trials.csv"
    if not path.is_file():
        raise InputError(f"{d}: not a labrl sweep folder (no trials.csv)")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    latest: dict[tuple[str, str], dict[str, str]] = {}
    for r in rows:
        latest[(r["point"], r["seed"])] = r  # a re-run trial's newest row wins
    meta_path = d / "sweep.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    if "grid" not in meta:
        fixed = {"point", "seed", "status", "best_ma100", "solved_at", "mean_return"}
        fixed |= {"episodes", "steps", "wall_s", "run_dir", "recipe_sha", "message"}
        meta["grid"] = {k: [] for k in (rows[0] if rows else {}) if k not in fixed}
    return list(latest.values()), meta


def sweep_table(
    rows: Sequence[dict[str, str]], x: str, curve: str | None, metric: str = "best_ma100"
) -> dict[str, dict[str, np.ndarray]]:
    """Per curve value: x values and the median, min, max and count of ``metric`` over trials.

    Only completed trials with a value count. Curves and x values keep numeric
    order where the values are numbers.
    """
    groups: dict[str, dict[str, list[float]]] = {}
    for r in rows:
        if r.get("status") != "completed" or r.get(metric, "") in ("", None):
            continue
        c = r[curve] if curve else ""
        groups.setdefault(c, {}).setdefault(r[x], []).append(float(r[metric]))

    def order(texts: Sequence[str]) -> list[str]:
        nums = [_number(t) for t in texts]
        if all(n is not None for n in nums):
            return [t for _, t in sorted(zip(nums, texts, strict=True))]
        return list(texts)

    table: dict[str, dict[str, np.ndarray]] = {}
    for c in order(list(groups)):
        xs = order(list(groups[c]))
        vals = [np.asarray(groups[c][t]) for t in xs]
        xnum = [_number(t) for t in xs]
        table[c] = {
            "x_text": np.asarray(xs),
            "x": np.asarray(
                xnum if all(v is not None for v in xnum) else range(len(xs)), dtype=float
            ),
            "median": np.array([np.median(v) for v in vals]),
            "min": np.array([v.min() for v in vals]),
            "max": np.array([v.max() for v in vals]),
            "n": np.array([v.size for v in vals]),
        }
    return table


def plot_sweep(
    rows: Sequence[dict[str, str]],
    out: str | Path,
    x: str,
    curve: str | None = None,
    threshold: float | None = None,
    title: str | None = None,
    metric: str = "best_ma100",
    ylabel: str | None = None,
) -> Path:
    """Median of ``metric`` over trials against grid key ``x``, min-max bars, a curve per ``curve``.

    Args:
        rows: trials.csv rows (latest per trial).
        out: the figure file (.png, .svg, .pdf).
        x: grid key on the x axis, e.g. ``reservoir.input_bias`` (Fig. 5a).
        curve: grid key with one curve per value, e.g. ``backend.dde.feedback_strength``.
        threshold: the task's solved line (CartPole-v0 195, MountainCar-v0 -110), dashed.
        metric: trials.csv column; ``best_ma100`` is the maximum 100-episode average.

    Raises:
        InputError: an unsupported file type, or no completed trial with a value.
    """
    out = Path(out)
    if out.suffix.lower() not in SUPPORTED:
        raise InputError(f"--out {out}: unsupported figure type; use one of {sorted(SUPPORTED)}")
    table = sweep_table(rows, x, curve, metric)
    if not table:
        raise InputError(f"no completed trial has a {metric} value to plot")
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    numeric_x = all(_number(t) is not None for c in table.values() for t in c["x_text"])
    n_max = 0
    # Curves share x values: shift each a little so their min-max bars do not hide each other.
    all_x = np.concatenate([t["x"] for t in table.values()])
    span = float(all_x.max() - all_x.min()) or 1.0
    shift = 0.008 * span
    for i, (cval, t) in enumerate(table.items()):
        n_max = max(n_max, int(t["n"].max()))
        label = f"{key_label(curve)} = {cval}" if curve else "median over trials"
        ax.errorbar(
            t["x"] + (i - (len(table) - 1) / 2) * shift,
            t["median"],
            yerr=[t["median"] - t["min"], t["max"] - t["median"]],
            color=colours[i % len(colours)],
            marker=MARKERS[i % len(MARKERS)],
            ms=5,
            lw=1.4,
            capsize=3,
            label=label,
        )
    if not numeric_x:
        first = next(iter(table.values()))
        ax.set_xticks(first["x"], first["x_text"])
    if threshold is not None:
        ax.axhline(threshold, color="tab:gray", ls="--", lw=1.0, label=f"solved ({threshold:g})")
    ax.set_xlabel(key_label(x))
    ax.set_ylabel(ylabel or "max of the 100-episode average reward")
    ax.set_title(title or f"median of {n_max} trials; bars: min to max", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return save_figure(fig, out)


def plot_sweep_dir(
    sweep_dir: str | Path,
    out: str | Path | None = None,
    x: str | None = None,
    curve: str | None = None,
    title: str | None = None,
) -> Path:
    """The sweep figure of a folder made by ``labrl sweep`` (what ``labrl sweep-plot`` draws).

    ``x`` defaults to the first grid key, ``curve`` to the second (if any).
    Runs shorter than 100 episodes have no 100-episode average; their figure
    shows the mean return per trial instead, and says so on the y axis.

    Raises:
        InputError: not a sweep folder, a key that is not a grid key, nothing to plot.
    """
    d = Path(sweep_dir)
    rows, meta = load_sweep(d)
    keys = list(meta.get("grid", {}))
    if x is None:
        if not keys:
            raise InputError(f"{d}: the sweep has no grid key to put on the x axis")
        x = keys[0]
    if curve is None and len(keys) > 1:
        curve = next(k for k in keys if k != x)
    for opt, k in (("--x", x), ("--curve", curve)):
        if k is not None and k not in keys:
            raise InputError(f"{opt} {k}: not a grid key of this sweep; grid keys: {keys}")
    if curve == x:
        raise InputError(f"--curve {curve}: the same key as --x")
    metric, ylabel = "best_ma100", None
    if not any(r.get("best_ma100") for r in rows if r.get("status") == "completed"):
        metric, ylabel = "mean_return", "mean reward per episode (runs < 100 episodes)"
    others = [k for k in keys if k not in {x, curve}]
    if others:
        # A third key would be averaged away silently; keep the figure honest instead.
        raise InputError(
            f"{d}: the grid also varies {others}; plot a slice with a sweep of two keys"
        )
    if title is None:
        title = (
            f"{meta.get('env_id', '')} on {meta.get('backend', '')}, "
            f"{meta.get('episodes', '?')} episodes: median of {len(meta.get('seeds', [])) or '?'}"
            " trials, bars min-max"
        )
    return plot_sweep(
        rows,
        out or d / "sweep.png",
        x,
        curve,
        threshold=meta.get("reward_threshold"),
        title=title,
        metric=metric,
        ylabel=ylabel,
    )


__all__ = ["key_label", "load_sweep", "plot_sweep", "plot_sweep_dir", "sweep_table"]
