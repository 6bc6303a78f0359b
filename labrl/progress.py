"""The progress display of a run on the terminal (stderr): one rich progress bar.

``labrl run`` and ``labrl eval`` pass it to :func:`labrl.lifecycle.run_with_cleanup`
as the per-episode callback; a sweep has its own (:mod:`labrl.sweep.progress`).
"""

from __future__ import annotations

import time
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from labrl.runs import moving_average


def ma100_last(returns: list[float]) -> float:
    """Mean of the last (up to) 100 returns, for progress displays."""
    tail = returns[-100:]
    return float(moving_average(tail, len(tail))[0]) if tail else float("nan")


class EpisodeProgress:
    """Rich progress bar: episode, return, 100-episode average, epsilon, steps/s."""

    def __init__(self, total: int, done: int, quiet: bool, console: Console):
        self.quiet = quiet
        self.returns: list[float] = []
        self.t0 = time.perf_counter()
        self.steps0: int | None = None
        self.progress = Progress(
            TextColumn("[bold]episode"),
            MofNCompleteColumn(),
            BarColumn(bar_width=12),
            TextColumn("{task.fields[stats]}"),
            TimeElapsedColumn(),
            console=console,
            disable=quiet,
            transient=False,
        )
        self.task = self.progress.add_task("train", total=total, completed=done, stats="")

    def __enter__(self) -> EpisodeProgress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(*exc)

    def __call__(self, row: dict[str, Any]) -> None:
        self.returns.append(float(row["return"]))
        if self.steps0 is None:
            self.steps0 = int(row["total_steps"]) - int(row["steps"])
        rate = (int(row["total_steps"]) - self.steps0) / max(time.perf_counter() - self.t0, 1e-9)
        stats = (
            f"return {float(row['return']):6.1f} avg100 {ma100_last(self.returns):6.1f} "
            f"eps {float(row['epsilon']):.3f} {rate:,.0f} steps/s"
        )
        self.progress.update(self.task, completed=int(row["episode"]), stats=stats)
