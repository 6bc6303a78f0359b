"""Figures: reward curves (the paper's Fig. 3/4) and sweep figures (Fig. 5a/5b).

Figures are drawn with matplotlib's object API (``matplotlib.figure.Figure``
and its own canvas), so no pyplot state and no backend switch: importing
this module changes nothing for a notebook, and files are written on
machines without a screen. PNG by default; SVG or PDF by the output file's
extension.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib as mpl
import numpy as np
import yaml
from matplotlib.figure import Figure

from labrl.errors import InputError
from labrl.runs import moving_average

SUPPORTED = {".png", ".svg", ".pdf"}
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


def _check_out(out: Path) -> None:
    if out.suffix.lower() not in SUPPORTED:
        raise InputError(f"--out {out}: unsupported figure type; use one of {sorted(SUPPORTED)}")


def _colours() -> list[str]:
    return mpl.rcParams["axes.prop_cycle"].by_key()["color"]


def save_figure(fig: Figure, out: Path) -> Path:
    """Lay out and write ``fig`` (to a temporary name, then renamed, so a kill leaves no
    half-written figure)."""
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    try:
        fig.savefig(tmp)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


# -- reward curves -------------------------------------------------------------------------
def plot_rewards(
    curves: Sequence[tuple[str, np.ndarray]],
    out: str | Path,
    title: str | None = None,
    threshold: float | None = None,
    window: int = 100,
) -> Path:
    """Reward per episode (thin) and its moving average (thick) for one or several runs.

    Args:
        curves: (label, returns) pairs; each run gets its own colour.
        out: the figure file (.png, .svg, .pdf).
        threshold: the task's solved line (e.g. 195 or -110), dashed.
    """
    out = Path(out)
    _check_out(out)
    return save_figure(reward_figure(curves, title, threshold, window), out)


def reward_figure(
    curves: Sequence[tuple[str, np.ndarray]],
    title: str | None = None,
    threshold: float | None = None,
    window: int = 100,
) -> Figure:
    """The figure :func:`plot_rewards` writes.

    The average is :func:`labrl.runs.moving_average` (full windows), drawn at
    each window's last episode from episode ``window`` on: the curve that
    summary.json's ``best_ma100`` and ``solved_at`` are read from.
    """
    fig = Figure(figsize=(7.0, 4.0), dpi=110)
    ax = fig.subplots()
    colours = _colours()
    single = len(curves) == 1
    for i, (label, returns) in enumerate(curves):
        returns = np.asarray(returns, dtype=np.float64)
        if returns.size == 0:
            continue
        c = colours[i % len(colours)]
        ep = np.arange(1, returns.size + 1)
        ax.plot(
            ep,
            returns,
            color="black" if single else c,
            lw=0.7,
            alpha=0.5 if single else 0.3,
            label="reward per episode" if single else (label if returns.size < window else None),
        )
        ma = moving_average(returns, window)
        if ma.size:
            ax.plot(
                ep[window - 1 :],
                ma,
                color="red" if single else c,
                lw=2.0,
                label=f"{window}-episode average" if single else label,
            )
    if threshold is not None:
        ax.axhline(threshold, color="tab:blue", ls="--", lw=1.0, label=f"solved ({threshold:g})")
    ax.set_xlabel("episode")
    ax.set_ylabel("total reward")
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig


# -- sweep figures -------------------------------------------------------------------------
def key_label(key: str) -> str:
    """A readable axis or legend name for a dotted recipe key."""
    return KEY_LABELS.get(key, key)


def _number(text: str) -> float | None:
    try:
        v = yaml.safe_load(text)
    except (yaml.YAMLError, ValueError):
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    try:
        return float(v)
    except OverflowError:
        return None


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

    Each marker is the **median** over the trials (seeds) of the point, the
    error bar spans their minimum to maximum (the paper's Fig. 5 bars are
    max/min over 10 trials as well).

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
    _check_out(out)
    table = sweep_table(rows, x, curve, metric)
    if not table:
        raise InputError(f"no completed trial has a {metric} value to plot")
    fig = Figure(figsize=(6.4, 4.2), dpi=110)
    ax = fig.subplots()
    colours = _colours()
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


__all__ = [
    "key_label",
    "plot_rewards",
    "plot_sweep",
    "reward_figure",
    "save_figure",
    "sweep_table",
]
