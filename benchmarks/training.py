"""Training throughput figures shared by the ``sim`` and ``dde`` benchmarks.

:func:`training_throughput`: environment steps per second of full training
steps. :func:`lockstep_throughput`: the same for a group of seeds trained in
lockstep against one after another.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

import numpy as np

from labrl.bench import Figure, figure


class _Measured(Exception):
    """Ends the training run of :func:`training_throughput` once its repeats are timed."""


def training_throughput(
    overrides: list[str], quick: bool = False, steps_per_repeat: int | None = None
) -> Figure:
    """Environment steps per second of full training steps (encode, respond, act, step,
    store, Eq. (4)) through :func:`labrl.loop.train`, with the replay memory full.

    Each repeat is timed from one episode end to the first one at least
    ``steps_per_repeat`` steps later; the run records its episodes but saves
    no checkpoint and no state after its first episode.
    """
    import tempfile

    from labrl.loop import make_backend, train
    from labrl.recipe import load_recipe
    from labrl.runs import RunDirectory

    recipe = load_recipe(
        None,
        [*overrides, "run.episodes=10000000", "run.checkpoint_every=10000000",
         "run.state_interval_s=1e9"],
    )  # fmt: skip
    warmup = recipe.agent.memory + 200  # compile, fill the memory
    per = steps_per_repeat or (1000 if quick else 4000)
    repeats = 2 if quick else 5
    rates: list[float] = []
    mark: tuple[int, float] | None = None  # (total steps, time) where the timed repeat began

    def on_episode(row: dict[str, Any]) -> None:
        nonlocal mark
        steps, now = int(row["total_steps"]), time.perf_counter()
        if mark is None:
            if steps >= warmup:
                mark = (steps, now)
        elif steps - mark[0] >= per:
            rates.append((steps - mark[0]) / (now - mark[1]))
            mark = (steps, now)
            if len(rates) == repeats:
                raise _Measured

    with (
        tempfile.TemporaryDirectory() as tmp,
        make_backend(recipe) as backend,
        contextlib.suppress(_Measured),
    ):
        train(recipe, backend, RunDirectory.create(tmp, "bench"), on_episode)
    return figure(rates, "steps/s")


def lockstep_throughput(
    overrides: list[str],
    trials: int = 16,
    episodes: int = 8,
    quick: bool = False,
    repeats: int = 3,
) -> dict[str, Figure]:
    """Aggregate steps/s of ``trials`` seeds in lockstep and one after another, and the ratio.

    Both run the same recipes in this process with no state saves. Each repeat
    times both, in alternating order so that a drift of the machine's speed
    hits both alike; the ratio is taken per repeat. The warm-up touches as much
    memory as the lockstep group's replay memories once, so that the cost of a
    first touch of memory (high on a virtual machine, docs/benchmarks.md) is
    not charged to lockstep alone.
    """
    import tempfile
    from pathlib import Path

    from labrl.recipe import load_recipe

    if quick:
        trials, episodes, repeats = min(trials, 4), min(episodes, 2), 1
    recipe = load_recipe(
        None,
        [*overrides, f"run.episodes={episodes}", "run.state_interval_s=1e9",
         f"run.checkpoint_every={episodes}"],
    )  # fmt: skip
    seeds = list(range(trials))
    np.ones(2 * trials * recipe.agent.memory * recipe.reservoir.nodes, dtype=np.float32)
    lock, alone = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            order = (lockstep_rate, alone_rate) if k % 2 == 0 else (alone_rate, lockstep_rate)
            for fn in order:
                rate = fn(recipe, seeds, Path(tmp) / f"{fn.__name__}{k}")
                (lock if fn is lockstep_rate else alone).append(rate)
    return {
        "lockstep": figure(lock, "steps/s"),
        "sequential": figure(alone, "steps/s"),
        "ratio": figure(np.asarray(lock) / np.asarray(alone), "x"),
    }


def lockstep_rate(recipe: Any, seeds: list[int], out: Any) -> float:
    """Aggregate steps/s of ``seeds`` trained together (:func:`labrl.loop.train_trials`)."""
    from labrl.loop import make_backend, train_trials, trial_recipe
    from labrl.runs import RunDirectory

    t0 = time.perf_counter()
    dirs = [RunDirectory.create(out, f"s{s}") for s in seeds]
    with make_backend(recipe, trial_seeds=seeds) as backend:
        train_trials([trial_recipe(recipe, s) for s in seeds], backend, dirs)
    steps = sum(int(d.read_episodes()[-1]["total_steps"]) for d in dirs)
    return steps / (time.perf_counter() - t0)


def alone_rate(recipe: Any, seeds: list[int], out: Any) -> float:
    """Aggregate steps/s of ``seeds`` trained one after another, each as ``labrl run`` does."""
    from labrl.loop import make_backend, train, trial_recipe
    from labrl.runs import RunDirectory

    t0, steps = time.perf_counter(), 0
    for s in seeds:
        d = RunDirectory.create(out, f"s{s}")
        r = trial_recipe(recipe, s)
        with make_backend(r) as backend:
            train(r, backend, d)
        steps += int(d.read_episodes()[-1]["total_steps"])
    return steps / (time.perf_counter() - t0)
