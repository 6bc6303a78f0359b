"""``labrl bench``: timing figures, each a median over repeats after a warm-up.

Figures come from the core (agent update) and from every package that
declares a function in the entry-point group ``labrl.benchmarks``::

    def figures(backend: str | None, quick: bool) -> dict[str, Figure]

A figure is ``{"median": x, "min": x, "max": x, "unit": "..."}`` (DESIGN.md,
"Benchmarks"). Functions return only the figures they can measure here.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

import numpy as np

BENCH_GROUP = "labrl.benchmarks"

Figure = dict[str, Any]


def figure(values: list[float] | np.ndarray, unit: str) -> Figure:
    """Summarise repeated measurements as median, min and max."""
    v = np.asarray(values, dtype=np.float64)
    return {
        "median": float(np.median(v)),
        "min": float(v.min()),
        "max": float(v.max()),
        "unit": unit,
    }


def time_per_call(
    fn: Callable[[], object],
    *,
    calls: int,
    repeats: int = 7,
    warmup: int = 1,
    scale: float = 1e6,
    unit: str = "us",
) -> Figure:
    """Time ``fn`` ``calls`` times per repeat; report the per-call time (default in us)."""
    for _ in range(warmup):
        for _ in range(calls):
            fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - t0) / calls * scale)
    return figure(samples, unit)


def collect(backend: str | None = None, quick: bool = False) -> dict[str, Figure]:
    """Run every registered benchmark function (optionally only one backend's)."""
    results: dict[str, Figure] = dict(core_figures(backend, quick))
    for ep in sorted(entry_points(group=BENCH_GROUP), key=lambda e: e.name):
        try:
            fn = ep.load()
        except Exception:  # a package that is not there yet contributes nothing
            continue
        results.update(fn(backend, quick))
    return dict(sorted(results.items()))


def agent_update_figure(quick: bool = False, n_actions: int = 2, n_nodes: int = 600) -> Figure:
    """``agent.update_us``: Eq. (4) over one 256-transition minibatch, full 4,000 memory."""
    from labrl.agent import LinearQAgent, initial_weights
    from labrl.replay import ReplayMemory

    rng = np.random.default_rng(0)
    memory = ReplayMemory(4000, n_nodes)
    memory.v[:] = rng.random(memory.v.shape, dtype=np.float32)
    memory.v_next[:] = rng.random(memory.v.shape, dtype=np.float32)
    memory.action[:] = rng.integers(0, n_actions, memory.capacity)
    memory.terminated[:] = rng.random(memory.capacity) < 0.05
    memory.reward[:] = -memory.terminated.astype(np.float32)
    memory.size = memory.capacity
    agent = LinearQAgent(initial_weights(rng, n_actions, n_nodes), 4e-4, 0.995, rng)
    return time_per_call(
        lambda: agent.learn(memory, 256), calls=200 if quick else 2000, repeats=3 if quick else 7
    )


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


def core_figures(backend: str | None, quick: bool) -> dict[str, Figure]:
    """The core's own figures (not tied to a backend)."""
    if backend is not None:
        return {}
    return {"agent.update_us": agent_update_figure(quick)}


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
    memory as the lockstep group's replay memories once: on a virtual machine
    the first touch of memory can cost ten times a later one (measured here:
    3.6 s against 0.4 s per GiB), which would be charged to lockstep alone.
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
            order = (_lockstep_rate, _alone_rate) if k % 2 == 0 else (_alone_rate, _lockstep_rate)
            for fn in order:
                rate = fn(recipe, seeds, Path(tmp) / f"{fn.__name__}{k}")
                (lock if fn is _lockstep_rate else alone).append(rate)
    return {
        "lockstep": figure(lock, "steps/s"),
        "sequential": figure(alone, "steps/s"),
        "ratio": figure(np.asarray(lock) / np.asarray(alone), "x"),
    }


def _lockstep_rate(recipe: Any, seeds: list[int], out: Any) -> float:
    """Aggregate steps/s of ``seeds`` trained together (:func:`labrl.loop.train_trials`)."""
    from labrl.loop import make_backend, train_trials, trial_recipe
    from labrl.runs import RunDirectory

    t0 = time.perf_counter()
    dirs = [RunDirectory.create(out, f"s{s}") for s in seeds]
    with make_backend(recipe, trial_seeds=seeds) as backend:
        train_trials([trial_recipe(recipe, s) for s in seeds], backend, dirs)
    steps = sum(int(d.read_episodes()[-1]["total_steps"]) for d in dirs)
    return steps / (time.perf_counter() - t0)


def _alone_rate(recipe: Any, seeds: list[int], out: Any) -> float:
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
