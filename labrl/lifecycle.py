"""The run lifecycle, shared by ``labrl run``/``eval`` and every sweep trial.

Open the backend before anything is written (an unreachable instrument
leaves nothing behind), make the run directory, run the body, and on every
path (end, exception, Ctrl-C, SIGTERM) close the backend first (outputs
off), then write summary.json and rewards.png. Nothing here prints; the
caller reports the :class:`Outcome`.
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from labrl.backend import ReservoirBackend
from labrl.errors import DivergenceError, Error, InstrumentError
from labrl.loop import make_backend, summary_of
from labrl.plots import plot_rewards
from labrl.recipe import Recipe
from labrl.runs import RunDirectory
from labrl.task import check_task, reward_threshold

EpisodeCallback = Callable[[dict[str, Any]], None]


def _ignore(row: dict[str, Any]) -> None:
    """The per-episode callback of a run with no progress display."""


class Interrupted(KeyboardInterrupt):
    """Raised by the SIGTERM handler so a terminated run unwinds like Ctrl-C."""


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While inside, SIGTERM raises :class:`Interrupted` (cleanup runs as for Ctrl-C)."""

    def handler(signum: int, frame: object) -> None:
        raise Interrupted(f"signal {signum}")

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def finish_run(run_dir: Any, recipe: Recipe, status: str, **extra: Any) -> dict[str, Any]:
    """Write summary.json and rewards.png from what episodes.csv holds."""
    summary = summary_of(recipe, run_dir, status=status, **extra)
    run_dir.write_summary(summary)
    returns = run_dir.returns()
    if returns.size:
        plot_rewards(
            [(run_dir.path.name, returns)],
            run_dir.plot_path,
            title=f"{recipe.env.id} on {recipe.backend.kind} ({run_dir.path.name})",
            threshold=reward_threshold(recipe.env.id),
        )
    return summary


@dataclass
class Outcome:
    """How a run ended: exit code, summary status, the message to report, its directory."""

    code: int
    status: str
    message: str | None
    run_dir: Any
    summary: dict[str, Any] | None = None


def run_with_cleanup(
    recipe: Recipe,
    out: Path,
    body: Callable[[ReservoirBackend, Any, EpisodeCallback], dict[str, Any]],
    run_dir: Any = None,
    name: str | None = None,
    meta: dict[str, Any] | None = None,
    progress: AbstractContextManager[EpisodeCallback] | None = None,
) -> Outcome:
    """Open the backend, make the run directory, run ``body``, and clean up on every path.

    The backend is opened before the run directory exists, so an instrument
    that cannot be reached leaves nothing behind. Whatever happens next
    (end, exception, Ctrl-C, SIGTERM) the backend is closed first (outputs
    off), then summary.json and rewards.png are written. Prints nothing but
    what ``progress`` (a context giving the per-episode callback) shows; the
    caller reports the outcome.
    """
    check_task(recipe)  # bad task arguments, bounds or memory are input errors: fail first
    backend = make_backend(recipe)
    status, code, message, summary = "completed", 0, None, None
    with sigterm_as_interrupt():
        try:
            backend.open()
            if run_dir is None:
                run_dir = RunDirectory.create(out, name or recipe.name)
                run_dir.write_recipe(recipe.to_yaml())
            run_dir.write_meta(
                {"seed": recipe.run.seed, "backend": backend.describe(), **(meta or {})}
            )
            with progress if progress is not None else nullcontext(_ignore) as on_episode:
                body(backend, run_dir, on_episode)
        except KeyboardInterrupt:
            status, code, message = "interrupted", 130, "interrupted; the run can be resumed"
        except DivergenceError as exc:
            status, code, message = "diverged", 1, str(exc)
        except InstrumentError as exc:
            status, code, message = "failed", 1, f"instrument fault: {exc}"
        except Error as exc:
            status, code, message = "failed", exc.exit_code, str(exc)
        except Exception as exc:
            status, code, message = "failed", 1, f"{type(exc).__name__}: {exc}"
            if run_dir is None:
                backend.close()
                raise
        finally:
            try:
                backend.close()
            finally:
                if run_dir is not None:
                    summary = finish_run(run_dir, recipe, status)
    return Outcome(code, status, message, run_dir, summary)
