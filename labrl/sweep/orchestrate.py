"""``run_sweep``: check the options, hold the folder's lock, run what is still to do, draw.

Every check runs before anything is written; bad input found later (a
scheduler that cannot be reached) removes what this run created. The lock
is released on every path, Ctrl-C, SIGTERM and SIGHUP included.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from labrl.errors import Error, InputError
from labrl.sweep.checks import check_run_options
from labrl.sweep.executors import dask_client, make_tasks, run_dask, run_sequential
from labrl.sweep.ledger import (
    FIGURE_FILE,
    LOCK_FILE,
    SWEEP_FILE,
    TRIALS_FILE,
    TrialsFile,
    load_sweep,
    write_sweep_meta,
)
from labrl.sweep.plan import SweepPlan, TrialSpec, still_to_do
from labrl.sweep.progress import SweepProgress
from labrl.sweep.trial import run_trial


class SweepLock:
    """DIR/.sweep.lock, held for the whole sweep: one ``labrl sweep`` per folder.

    An ``flock`` on the file, which the kernel releases when the process ends,
    so a dead sweep never leaves a stale lock. The file names its holder (pid,
    host, since) and is removed on release. Entering creates DIR (and missing
    parents) if needed; ``created`` lists what it made, deepest first.

    Raises:
        InputError: another sweep holds the lock, or DIR cannot be created.
    """

    def __init__(self, out: Path):
        self.out, self.path = out, out / LOCK_FILE
        self.created: list[Path] = []
        self._fd: int | None = None

    def __enter__(self) -> SweepLock:
        missing = [p for p in [self.out, *self.out.parents] if not p.exists()]
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--out {self.out}: cannot create the sweep folder: {exc}") from None
        self.created = missing
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock
            return self
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.read(fd, 200).decode(errors="replace").strip()
                os.close(fd)
                held_by = f" ({holder})" if holder else ""
                raise InputError(
                    f"--out {self.out}: another labrl sweep is running there{held_by}"
                ) from None
            # The holder removes the file on release: lock the file that is there now.
            try:
                if os.stat(self.path).st_ino == os.fstat(fd).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        since = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} since {since}".encode())
        self._fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.unlink(self.path)  # while still held: no other sweep has it yet
            os.close(self._fd)
            self._fd = None

    def remove_created(self, paths: list[Path]) -> None:
        """After release: remove ``paths`` (files, empty folders), then the folders entering
        made (if empty)."""
        for p in [*paths, *self.created]:
            with contextlib.suppress(OSError):
                p.rmdir() if p.is_dir() else p.unlink()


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
    from labrl.plots import plot_sweep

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
    others = [k for k in keys if k not in {x, curve}]
    if others:
        # A third key would be averaged away silently; keep the figure honest instead.
        raise InputError(
            f"{d}: the grid also varies {others}; plot a slice with a sweep of two keys"
        )
    metric, ylabel = "best_ma100", None
    if not any(r.get("best_ma100") for r in rows if r.get("status") == "completed"):
        metric, ylabel = "mean_return", "mean reward per episode (runs < 100 episodes)"
    if title is None:
        title = (
            f"{meta.get('env_id', '')} on {meta.get('backend', '')}, "
            f"{meta.get('episodes', '?')} episodes: median of {len(meta.get('seeds', [])) or '?'}"
            " trials, bars min-max"
        )
    threshold = meta.get("reward_threshold")
    return plot_sweep(
        rows, out or d / FIGURE_FILE, x, curve, threshold, title, metric=metric, ylabel=ylabel
    )


def _counts(plan: SweepPlan, rows: list[dict[str, str]]) -> tuple[int, int]:
    """(completed, failed or diverged) trials of the plan, by their latest rows."""
    latest = {plan.row_key(r): r["status"] for r in rows}
    wanted = [latest.get(plan.row_key(s.row_values)) for s in plan.trials]
    n_ok = sum(st == "completed" for st in wanted)
    return n_ok, sum(st is not None and st != "completed" for st in wanted)


def run_sweep(
    plan: SweepPlan,
    scheduler: str | None = None,
    workers: int | None = None,
    retries: int = 2,
    quiet: bool = False,
    figure: bool = True,
    trial_fn: Callable[[TrialSpec], dict[str, Any]] = run_trial,
    lockstep: int = 1,
) -> int:
    """Run the trials of ``plan`` still to do, record them, draw DIR/sweep.png.

    ``lockstep`` > 1 runs up to that many seeds of a grid point as one task
    (:func:`labrl.sweep.trial.run_trials_lockstep`); ``trial_fn`` runs one trial
    otherwise. Trials run in this process with ``workers=0`` or an instrument
    backend, else on a LocalCluster of ``workers`` processes (default: the
    cores) or on ``scheduler``.

    Returns:
        0 all trials completed, 1 some failed, 130 interrupted.

    Raises:
        InputError: bad options, another sweep in DIR, DIR holds another sweep;
            nothing is left behind.
    """
    from labrl.signals import signals_as_interrupt

    check_run_options(plan, lockstep, workers, scheduler)
    out = plan.out
    trials = TrialsFile(out / TRIALS_FILE, plan.columns)
    still_to_do(plan, trials.read())  # another sweep's folder is refused before the lock
    sequential = plan.sequential or workers == 0
    interrupted = False
    lock = SweepLock(out)
    made: list[Path] = []
    try:
        with lock:
            made = [p for p in (out / SWEEP_FILE, out / "trials") if not p.exists()]
            todo, done = still_to_do(plan, trials.read())
            (out / "trials").mkdir(exist_ok=True)
            write_sweep_meta(out, plan.meta)
            tasks = make_tasks(todo, lockstep, trial_fn)

            def record(row: dict[str, Any]) -> bool:
                with contextlib.suppress(ValueError):
                    row["run_dir"] = str(Path(row["run_dir"]).relative_to(out))
                trials.append(row)
                made.clear()  # the sweep has results now: nothing of it is removed
                return row.get("status") == "completed"

            with contextlib.ExitStack() as stack:
                stack.enter_context(signals_as_interrupt())
                try:
                    client = None
                    if tasks and not sequential:  # connected before the display starts
                        n = workers or os.cpu_count() or 1
                        client = stack.enter_context(dask_client(scheduler, n, retries))
                    progress = stack.enter_context(SweepProgress(len(plan.trials), done, quiet))
                    if client is not None:
                        run_dask(client, tasks, record, progress, retries)
                    elif tasks:
                        interrupted = run_sequential(tasks, record, progress)
                except KeyboardInterrupt:
                    interrupted = True
            n_ok, n_failed = _counts(plan, trials.read())
            if figure and n_ok:
                with contextlib.suppress(Error):  # a sweep without plottable values succeeds
                    plot_sweep_dir(out, out / FIGURE_FILE)
    except InputError:
        lock.remove_created(made)  # bad input found late (e.g. --scheduler): leave nothing
        raise
    msg = f"{out}: {n_ok} of {len(plan.trials)} trials completed, {n_failed} failed"
    if interrupted:
        sys.stderr.write(f"labrl: interrupted; {msg}; run the same command to resume\n")
        return 130
    fig = out / FIGURE_FILE
    sys.stdout.write(msg + (f"; {fig}" if fig.exists() else "") + "\n")
    return 0 if n_ok == len(plan.trials) else 1


__all__ = ["SweepLock", "plot_sweep_dir", "run_sweep"]
