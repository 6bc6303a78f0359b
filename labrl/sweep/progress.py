"""The sweep's progress display: trials done / running / failed, elapsed time (rich)."""

from __future__ import annotations

import sys


class SweepProgress:
    """Rich display on stderr: trials done / running / failed, elapsed time.

    Args:
        total: trials in the plan.
        done: trials already completed (recorded by an earlier run).
        quiet: show nothing.
    """

    def __init__(self, total: int, done: int, quiet: bool):
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        # Bound to the real stderr now: trials redirect sys.stderr while they run.
        self.progress = Progress(
            TextColumn("[bold]trials"),
            MofNCompleteColumn(),
            BarColumn(),
            TextColumn("{task.fields[stats]}"),
            TimeElapsedColumn(),
            console=Console(file=sys.stderr, stderr=True),
            disable=quiet,
            redirect_stdout=False,
            redirect_stderr=False,
        )
        self.done, self.failed, self.running = done, 0, 0
        self.task = self.progress.add_task("sweep", total=total, completed=done, stats="")
        self._show()

    def _show(self) -> None:
        self.progress.update(
            self.task,
            completed=self.done + self.failed,
            stats=f"done {self.done}  running {self.running}  failed {self.failed}",
        )

    def finished(self, ok: bool) -> None:
        """One trial recorded: completed (``ok``) or not."""
        if ok:
            self.done += 1
        else:
            self.failed += 1
        self._show()

    def set_running(self, n: int) -> None:
        """``n`` trials are running now."""
        if n != self.running:
            self.running = n
            self._show()

    def __enter__(self) -> SweepProgress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(*exc)


__all__ = ["SweepProgress"]
