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

import shutil
import time
from pathlib import Path
from typing import Any

from labrl.lifecycle import Outcome, run_with_cleanup
from labrl.recipe import Recipe, load_recipe
from labrl.runs import RunDirectory
from labrl.sweep.ledger import failed_row, trial_row
from labrl.sweep.plan import TrialSpec

#: What :func:`prepare_run_dir` found in a trial's directory.
DONE, RESUME, START = "done", "resume", "start"
#: Exit codes of a trial by its summary status (docs/design.md, "Command line").
_CODES = {"completed": 0, "interrupted": 130}


def prepare_run_dir(recipe: Recipe, spec: TrialSpec) -> tuple[RunDirectory, str]:
    """The trial's run directory and what to do with it.

    ``DONE``: it holds this recipe and a completed summary of all its episodes
    (the trial finished before the sweep was killed); ``RESUME``: it holds this
    recipe and a saved state (a killed attempt); ``START``: anything else (no
    directory, another recipe, or the last attempt failed), made afresh.
    """
    rd = RunDirectory(Path(spec.run_dir))
    same = rd.recipe_path.is_file() and rd.recipe_path.read_text() == recipe.to_yaml()
    if same and not spec.fresh:
        summary = rd.read_summary()
        if summary.get("status") == "completed" and summary.get("episodes") == recipe.run.episodes:
            return rd, DONE
        if rd.load_state() is not None:
            return rd, RESUME
    _start_afresh(rd, recipe)
    return rd, START


def _start_afresh(rd: RunDirectory, recipe: Recipe) -> None:
    """An empty run directory holding only the trial's recipe.yaml."""
    if rd.path.exists():
        shutil.rmtree(rd.path)
    (rd.path / "checkpoints").mkdir(parents=True)
    (rd.path / "state").mkdir()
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

    Every directory holds its trial's recipe.yaml. With ``resume``, a trial whose
    directory has a saved state continues from it; the others start at episode 0.
    Returns one :class:`~labrl.lifecycle.Outcome` per trial (summary.json and
    rewards.png written, the reservoirs closed on every path).

    TODO(lead, at the merge of labrl.loop.train_trials and labrl.lifecycle.run_group):
    the body becomes::

        def body(backend, dirs, on_episode):
            return train_trials(recipes, backend, dirs, on_episode=on_episode, resume=resume)

        return run_group(recipes, run_dirs, body)

    Until then :func:`labrl.lockstep.train_many` cannot resume: every trial starts over.
    """
    from labrl.lifecycle import finish_run, sigterm_as_interrupt
    from labrl.lockstep import train_many

    for rec, rd in zip(recipes, run_dirs, strict=True):
        _start_afresh(rd, rec)  # train_many appends to what a directory holds
    message = None
    try:
        with sigterm_as_interrupt():
            summaries = train_many(recipes[0], [r.run.seed for r in recipes], run_dirs)
        statuses = [s["status"] for s in summaries]
    except KeyboardInterrupt:
        statuses, message = ["interrupted"] * len(recipes), "interrupted; the sweep can be resumed"
    except Exception as exc:  # every trial of the group failed with it
        statuses, message = ["failed"] * len(recipes), f"{type(exc).__name__}: {exc}"
    outcomes = []
    for rec, rd, status in zip(recipes, run_dirs, statuses, strict=True):
        summary = finish_run(rd, rec, status, lockstep_trials=len(recipes))
        why = "the readout weights became NaN/inf" if status == "diverged" else message
        outcomes.append(Outcome(_CODES.get(status, 1), status, why, rd, summary))
    return outcomes


__all__ = ["prepare_run_dir", "run_trial", "run_trials_lockstep"]
