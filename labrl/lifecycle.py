"""The run lifecycle, shared by ``labrl run``/``eval`` and every sweep trial.

One run (:func:`run_with_cleanup`) is the one-trial case of a group of
trials on one backend (:func:`run_group`); both go through ``_run``:

1. take the lock of every run directory given, and of every instrument
   resource the backend names (``ReservoirBackend.resources()``): a second
   owner is refused with :class:`~labrl.errors.LockedError` before anything
   is opened or sent;
2. open the backend, make the run directory if none was given (so an
   instrument that cannot be reached leaves nothing behind), run the body;
3. on every path (end, exception, Ctrl-C, SIGTERM, SIGHUP) close the backend first
   (outputs off), then write each trial's summary.json and rewards.png, then
   let go of the locks.

An error while writing the records (a full disk) never hides the error that
ended the run. Nothing here prints; the caller reports the :class:`Outcome`.
"""

from __future__ import annotations

import contextlib
import errno
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, ExitStack, contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from labrl.backend import ReservoirBackend
from labrl.errors import DivergenceError, Error, InstrumentError
from labrl.locks import resource_lock
from labrl.recipe import Recipe
from labrl.runs import RunDirectory, storage_error
from labrl.signals import signals_as_interrupt

EpisodeCallback = Callable[[dict[str, Any]], None]
TrialEpisodeCallback = Callable[[int, dict[str, Any]], None]
GroupBody = Callable[[ReservoirBackend, list[RunDirectory], TrialEpisodeCallback], list[dict]]

#: The message of a trial whose weights diverged while the others of its group went on.
DIVERGED = "the readout weights became NaN/inf"


def _ignore(*args: Any) -> None:
    """The per-episode callback of a run with no progress display."""


def finish_run(run_dir: Any, recipe: Recipe, status: str, **extra: Any) -> dict[str, Any]:
    """Write summary.json and rewards.png from what episodes.csv holds.

    Raises:
        StorageError: a file could not be written (no temporary file is left).
    """
    from labrl.loop import summary_of
    from labrl.plots import plot_rewards  # matplotlib: only once a run has a figure to draw
    from labrl.task import reward_threshold

    summary = summary_of(recipe, run_dir, status=status, **extra)
    run_dir.write_summary(summary)
    returns = run_dir.returns()
    if returns.size:
        out = run_dir.plot_path
        try:
            plot_rewards(
                [(run_dir.path.name, returns)],
                out,
                title=f"{recipe.env.id} on {recipe.backend.kind} ({run_dir.path.name})",
                threshold=reward_threshold(recipe.env.id),
            )
        except BaseException as exc:
            # labrl.plots.save_figure's temporary name
            with contextlib.suppress(OSError):
                out.with_name(out.stem + ".tmp" + out.suffix).unlink()
            if isinstance(exc, OSError):
                raise storage_error(exc, out) from exc
            raise
    return summary


@dataclass
class Outcome:
    """How a run ended: exit code, summary status, the message to report, its directory."""

    code: int
    status: str
    message: str | None
    run_dir: Any
    summary: dict[str, Any] | None = None


def _ended_by(exc: BaseException) -> tuple[str, int, str]:
    """(status, exit code, message) of a run ended by ``exc``."""
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted", 130, "interrupted; the run can be resumed"
    if isinstance(exc, DivergenceError):
        return "diverged", 1, str(exc)
    if isinstance(exc, InstrumentError):
        return "failed", 1, f"instrument fault: {exc}"
    if isinstance(exc, Error):
        return "failed", exc.exit_code, str(exc)
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "failed", 1, f"no space left on device writing {exc.filename or 'a file'}"
    return "failed", 1, f"{type(exc).__name__}: {exc}"


def _run(
    recipes: list[Recipe],
    body: GroupBody,
    run_dirs: list[RunDirectory] | None,
    create: Callable[[], RunDirectory] | None,
    meta: dict[str, Any] | None,
    progress: AbstractContextManager[TrialEpisodeCallback] | None,
) -> list[Outcome]:
    """The lifecycle of one backend and its trials (see the module docstring).

    ``run_dirs`` are locked before the backend opens; with ``run_dirs`` None,
    ``create()`` makes the one run directory once the backend is open.
    """
    # the loop and the task (numba, gymnasium) are imported once a run starts
    from labrl.loop import make_backend
    from labrl.task import check_task

    check_task(recipes[0], trials=len(recipes))  # bad task, bounds or memory: fail first
    if len(recipes) == 1:
        backend = make_backend(recipes[0])
    else:
        backend = make_backend(recipes[0], trial_seeds=[r.run.seed for r in recipes])
    status, code, message = "completed", 0, None
    summaries: list[dict[str, Any]] | None = None
    dirs: list[RunDirectory] = list(run_dirs or [])
    with ExitStack() as owned:
        for d in dirs:
            owned.enter_context(d.owned())
        for resource in backend.resources():
            owned.enter_context(resource_lock(resource))
        with signals_as_interrupt():
            try:
                backend.open()
                if create is not None:
                    dirs = [create()]
                    owned.enter_context(dirs[0].owned())
                for d, recipe in zip(dirs, recipes, strict=True):
                    d.write_meta(
                        {"seed": recipe.run.seed, "backend": backend.describe(), **(meta or {})}
                    )
                if len(dirs) == 1:  # where a backend may keep raw records (traces/)
                    backend.run_path = dirs[0].path
                with progress if progress is not None else nullcontext(_ignore) as on_episode:
                    summaries = body(backend, dirs, on_episode)
            except (Exception, KeyboardInterrupt) as exc:
                status, code, message = _ended_by(exc)
                if not dirs and not isinstance(exc, Error | KeyboardInterrupt | OSError):
                    backend.close()
                    raise  # a bug before anything was recorded: let it show
            finally:
                try:
                    backend.close()  # outputs off before anything else
                except KeyboardInterrupt as exc:
                    # a signal the backend held while its outputs went off, delivered after
                    # (labrl.signals.signals_held), or one that came while it closed
                    if status == "completed":
                        status, code, message = _ended_by(exc)
                except Exception as exc:  # e.g. an output not verified off
                    close_message = _ended_by(exc)[2]
                    code = 1 if code in (0, 130) else code
                    message = f"{message}; {close_message}" if message else close_message
                    status = "failed" if status == "completed" else status
                outcomes = _finish(recipes, dirs, summaries, status, code, message)
    return outcomes


def _finish(
    recipes: list[Recipe],
    dirs: list[RunDirectory],
    summaries: list[dict[str, Any]] | None,
    status: str,
    code: int,
    message: str | None,
) -> list[Outcome]:
    """Write each trial's summary.json and rewards.png with its own status.

    A trial whose summary says ``diverged`` keeps that status; the others
    take the group's. A failure to write (a full disk) becomes the trial's
    outcome only if nothing else went wrong first.
    """
    if not dirs:
        return [Outcome(code, status, message, None)]
    extra = {"lockstep_trials": len(dirs)} if len(dirs) > 1 else {}
    outcomes = []
    for i, (recipe, d) in enumerate(zip(recipes, dirs, strict=True)):
        t_status, t_code, t_message = status, code, message
        if (
            summaries is not None
            and i < len(summaries)
            and summaries[i].get("status") == "diverged"
        ):
            t_status, t_code = "diverged", max(code, 1)
            t_message = message or summaries[i].get("message") or DIVERGED
        summary = None
        try:
            summary = finish_run(d, recipe, t_status, **extra)
        except Exception as exc:
            if t_code == 0:
                _, t_code, t_message = _ended_by(exc)
                t_status = "failed"
        outcomes.append(Outcome(t_code, t_status, t_message, d, summary))
    return outcomes


def run_group(
    recipes: list[Recipe],
    run_dirs: list[RunDirectory],
    body: GroupBody,
    progress: AbstractContextManager[TrialEpisodeCallback] | None = None,
) -> list[Outcome]:
    """Run trials ``recipes[i]`` into ``run_dirs[i]`` on one backend, cleaning up on every path.

    Locks every run directory and the backend's instrument resources, opens one
    backend built by ``make_backend(recipes[0], trial_seeds=[r.run.seed ...])``,
    runs ``body(backend, run_dirs, on_episode)`` (``on_episode(trial, row)``,
    from ``progress``), closes the backend first on every path, then writes
    each trial's summary.json and rewards.png. Returns one :class:`Outcome`
    per trial: ``diverged`` for a trial whose returned summary says so, else
    the group's status.

    Raises:
        LockedError: a run directory or an instrument is owned by another
            process (nothing opened, nothing sent).
    """
    if not recipes or len(recipes) != len(run_dirs):
        raise ValueError("run_group: give one run directory per recipe")
    return _run(recipes, body, list(run_dirs), None, None, progress)


def run_with_cleanup(
    recipe: Recipe,
    out: Path,
    body: Callable[[ReservoirBackend, Any, EpisodeCallback], dict[str, Any]],
    run_dir: Any = None,
    name: str | None = None,
    meta: dict[str, Any] | None = None,
    progress: AbstractContextManager[EpisodeCallback] | None = None,
) -> Outcome:
    """One trial: :func:`run_group` of ``recipe`` alone, into ``run_dir`` or a new one.

    With ``run_dir`` None the run directory ``out/<stamp>-<name>`` is made
    once the backend is open, so an instrument that cannot be reached leaves
    nothing behind. ``progress`` is a context giving the per-episode
    callback; nothing else is printed.

    Raises:
        LockedError: the run directory or an instrument is owned by another process.
    """

    def group_body(
        backend: ReservoirBackend, dirs: list[RunDirectory], on_episode: TrialEpisodeCallback
    ) -> list[dict[str, Any]]:
        return [body(backend, dirs[0], lambda row: on_episode(0, row))]

    def create() -> RunDirectory:
        made = RunDirectory.create(out, name or recipe.name)
        made.write_recipe(recipe.to_yaml())
        return made

    outcomes = _run(
        [recipe],
        group_body,
        None if run_dir is None else [run_dir],
        create if run_dir is None else None,
        meta,
        None if progress is None else _first_trial(progress),
    )
    return outcomes[0]


@contextmanager
def _first_trial(
    progress: AbstractContextManager[EpisodeCallback],
) -> Iterator[TrialEpisodeCallback]:
    """A one-trial progress context as a group's: ``(trial, row) -> progress(row)``."""
    with progress as on_episode:
        yield lambda trial, row: on_episode(row)
