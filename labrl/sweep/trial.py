"""One trial, or one lockstep group of trials, run on a worker; returns trials.csv rows.

A trial is an ordinary labrl run in its own directory, through the same
lifecycle as ``labrl run`` (:mod:`labrl.lifecycle`): the backend is opened
in the worker and closed on every path, then summary.json and rewards.png
are written. Its directory, left by an earlier attempt, is
:func:`prepare_run_dir`'s to judge: kept as finished, resumed from its saved
state, or started afresh. Nothing here raises: a trial that fails is a row
with its message.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from labrl.lifecycle import Outcome, run_group, run_with_cleanup
from labrl.locks import run_lock
from labrl.recipe import Recipe, load_recipe
from labrl.runs import RunDirectory
from labrl.sweep.ledger import failed_row, trial_row
from labrl.sweep.plan import TrialSpec

#: What :func:`prepare_run_dir` found in a trial's directory.
DONE, RESUME, START = "done", "resume", "start"


def prepare_run_dir(recipe: Recipe, spec: TrialSpec) -> tuple[RunDirectory, str]:
    """The trial's run directory and what to do with it.

    ``DONE``: it holds this recipe and a completed summary of all its episodes
    (the trial finished before the sweep was killed); ``RESUME``: it holds this
    recipe and a saved state (a killed attempt); ``START``: anything else (no
    directory, another recipe, or the last attempt failed), made afresh. The
    directory is judged and cleared under its run lock, so a run another
    process owns (``labrl run --resume`` on a trial) is refused, not deleted.

    Raises:
        LockedError: another process owns the trial's run directory.
    """
    rd = RunDirectory(Path(spec.run_dir))
    if not rd.path.exists():
        _start_afresh(rd, recipe)
        return rd, START
    with rd.owned():
        same = rd.recipe_path.is_file() and rd.recipe_path.read_text() == recipe.to_yaml()
        if same and not spec.fresh:
            summary = rd.read_summary()
            if summary.get("status") == "completed" and summary.get("episodes") == (
                recipe.run.episodes
            ):
                return rd, DONE
            if rd.load_state() is not None:
                return rd, RESUME
        _start_afresh(rd, recipe)
    return rd, START


def _start_afresh(rd: RunDirectory, recipe: Recipe) -> None:
    """An empty run directory holding only the trial's recipe.yaml (and the run lock
    ``state/lock``, which the caller holds if the directory existed)."""
    lock = run_lock(rd.path).path
    if rd.path.exists():
        state = [*lock.parent.iterdir()] if lock.parent.is_dir() else []
        for entry in [*rd.path.iterdir(), *state]:
            if entry in (lock, lock.parent):
                continue
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
    (rd.path / "checkpoints").mkdir(parents=True, exist_ok=True)
    (rd.path / "state").mkdir(exist_ok=True)
    rd.write_recipe(recipe.to_yaml())


def _steps(rd: RunDirectory) -> int:
    """Total environment steps of the run (episodes.csv's last ``total_steps``)."""
    episodes = rd.read_episodes()
    return int(episodes[-1]["total_steps"]) if episodes else 0


def _row(spec: TrialSpec, rd: RunDirectory, outcome: Outcome | None, wall_s: float) -> dict:
    """The trial's row from its outcome (``None``: finished earlier, its summary stands)."""
    if outcome is None:
        return trial_row(spec, rd.read_summary(), _steps(rd), wall_s)
    failed = outcome.code != 0
    return trial_row(spec, outcome.summary or {}, _steps(rd), wall_s, outcome.message, failed)


def run_trial(spec: TrialSpec) -> dict[str, Any]:
    """Run one trial as ``labrl run`` would, in its own run directory; never raises.

    Loads the recipe with the trial's overrides and trains (Algorithm 1) through
    :func:`labrl.lifecycle.run_with_cleanup`. A directory left by a killed
    attempt with the same recipe resumes from its saved state.

    Returns:
        the trials.csv row: grid values, seed, status (completed, diverged,
        failed, interrupted), best_ma100, solved_at, mean_return, episodes,
        steps (total environment steps), wall_s (this attempt), run_dir, message.
    """
    t0 = time.perf_counter()
    try:
        from labrl.loop import train

        rec = load_recipe(spec.recipe, spec.overrides)
        rd, found = prepare_run_dir(rec, spec)
        outcome = None
        if found != DONE:

            def body(be: Any, run_dir: Any, progress: Any) -> dict:
                return train(rec, be, run_dir, on_episode=progress, resume=found == RESUME)

            outcome = run_with_cleanup(rec, rd.path.parent, body, run_dir=rd)
        return _row(spec, rd, outcome, time.perf_counter() - t0)
    except Exception as exc:  # recorded, never raised: one bad trial must not stop a sweep
        return failed_row(spec, f"{type(exc).__name__}: {exc}", time.perf_counter() - t0)


def run_trials_lockstep(specs: list[TrialSpec]) -> list[dict[str, Any]]:
    """Run several seeds of one grid point together, in lockstep (:func:`_train_group`).

    Each trial sees exactly what it would see alone (same episodes.csv but
    ``wall_s``); the reservoirs of all trials answer in one batched call per
    step. A trial that finished before the sweep was killed is not run again;
    the others are trained as one group, each resuming from its own saved
    state where it has one (``resume=True``) and starting afresh otherwise.

    Returns:
        one trials.csv row per spec (``wall_s``: the group's time, shared).
    """
    t0 = time.perf_counter()
    try:
        recipes = [load_recipe(s.recipe, s.overrides) for s in specs]
        prepared = [prepare_run_dir(r, s) for s, r in zip(specs, recipes, strict=True)]
        todo = [i for i, (_, found) in enumerate(prepared) if found != DONE]
        outcomes: dict[int, Outcome] = {}
        if todo:
            resume = any(prepared[i][1] == RESUME for i in todo)
            group = _train_group([recipes[i] for i in todo], [prepared[i][0] for i in todo], resume)
            outcomes = dict(zip(todo, group, strict=True))
        wall = time.perf_counter() - t0
        return [_row(s, prepared[i][0], outcomes.get(i), wall) for i, s in enumerate(specs)]
    except Exception as exc:  # recorded, never raised
        message = f"{type(exc).__name__}: {exc}"
        return [failed_row(s, message, time.perf_counter() - t0) for s in specs]


def _train_group(
    recipes: list[Recipe], run_dirs: list[RunDirectory], resume: bool
) -> list[Outcome]:
    """Train the trials ``recipes`` (seeds of one recipe) in lockstep, trial i in ``run_dirs[i]``.

    One backend for the group, through the run lifecycle
    (:func:`labrl.lifecycle.run_group`: locks, the backend closed on every
    path, each trial's summary.json and rewards.png). With ``resume``, a trial
    whose directory has a saved state continues from it; the others start at
    episode 0.
    """
    from labrl.loop import train_trials

    def body(backend: Any, dirs: list[RunDirectory], on_episode: Any) -> list[dict[str, Any]]:
        with update_threads(backend):
            return train_trials(recipes, backend, dirs, on_episode=on_episode, resume=resume)

    return run_group(recipes, run_dirs, body)


@contextlib.contextmanager
def update_threads(backend: Any) -> Iterator[int]:
    """numba's threads for a group's Eq. (4): one on a backend that drives instruments.

    An instrument step is a round trip, then the training loop, in turn (the
    next input needs the updated weights). Between parallel updates numba's
    OpenMP threads spin, that is through the round trip, on the cores the
    emulator or the instruments' software need: Eq. (4) of ten trials with a
    4 ms pause between updates took about 3x the CPU on two threads and was
    slower, not faster (docs/instrument_timing.md). Other backends keep the
    worker's share of the cores. Yields the number of threads in force;
    restores them after.
    """
    import numba

    before = numba.get_num_threads()
    if not backend.resources():
        yield before
        return
    numba.set_num_threads(1)
    try:
        yield 1
    finally:
        numba.set_num_threads(before)


__all__ = ["prepare_run_dir", "run_trial", "run_trials_lockstep", "update_threads"]
