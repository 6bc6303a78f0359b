"""Figures: reward per episode with its 100-episode moving average (the paper's Fig. 3/4).

PNG by default; SVG or PDF by the output file's extension. Matplotlib runs
headless (Agg), so figures are written on machines without a screen.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from labrl.errors import InputError  # noqa: E402

SUPPORTED = {".png", ".svg", ".pdf"}


def trailing_mean(returns: np.ndarray, window: int = 100) -> np.ndarray:
    """Mean of the last ``min(k, window)`` returns at each episode k (partial at the start)."""
    r = np.asarray(returns, dtype=np.float64)
    c = np.cumsum(np.concatenate([[0.0], r]))
    k = np.arange(1, r.size + 1)
    lo = np.maximum(0, k - window)
    return (c[k] - c[lo]) / (k - lo)


def _check_out(out: Path) -> None:
    if out.suffix.lower() not in SUPPORTED:
        raise InputError(f"--out {out}: unsupported figure type; use one of {sorted(SUPPORTED)}")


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
    fig, ax = plt.subplots(figsize=(7.0, 4.0), dpi=110)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, returns) in enumerate(curves):
        returns = np.asarray(returns, dtype=np.float64)
        if returns.size == 0:
            continue
        c = colours[i % len(colours)]
        ep = np.arange(1, returns.size + 1)
        single = len(curves) == 1
        ax.plot(
            ep,
            returns,
            color="black" if single else c,
            lw=0.7,
            alpha=0.5 if single else 0.3,
            label="reward per episode" if single else None,
        )
        ax.plot(
            ep,
            trailing_mean(returns, window),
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
    return save_figure(fig, out)


def save_figure(fig: plt.Figure, out: Path) -> Path:
    """Lay out, write (to a temporary name, then rename) and close ``fig``."""
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)
    return out
