"""Training throughput figures shared by the ``sim`` and ``dde`` benchmarks.

:func:`training_throughput`: environment steps per second of full training
steps. :func:`lockstep_throughput`: the same for a group of seeds trained in
lockstep against one after another.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from labrl.bench import Figure, figure


def training_throughput(
    overrides: list[str], quick: bool = False, steps_per_repeat: int | None = None
) -> Figure:
    """Environment steps per second of full training steps (encode, respond, act, step,
    store, Eq. (4)), with the replay memory full, outside any run-directory I/O."""
    from labrl.agent import epsilon_at
    from labrl.loop import Seeds, make_backend, make_encoder, make_learner, play_episode
    from labrl.recipe import load_recipe
    from labrl.task import make_env

    recipe = load_recipe(None, overrides)
    seeds = Seeds(recipe.run.seed)
    env = make_env(recipe)
    backend = make_backend(recipe)
    backend.open()
    try:
        encoder = make_encoder(recipe, env)
        ag = recipe.agent
        agent, memory = make_learner(recipe, seeds, int(env.action_space.n), backend.n_nodes)
        episode = 0

        def play(min_steps: int) -> int:
            nonlocal episode
            done = 0
            while done < min_steps:
                eps = epsilon_at(episode, ag.epsilon_min, ag.epsilon_decay)
                steps, _ = play_episode(
                    env, encoder, backend, agent, eps, seeds.env_reset_seed(episode),
                    memory, ag,
                )  # fmt: skip
                done += steps
                episode += 1
            return done

        play(ag.memory + 200)  # warm-up: compile, fill the memory
        per = steps_per_repeat or (1000 if quick else 4000)
        rates = []
        for _ in range(2 if quick else 5):
            t0 = time.perf_counter()
            n = play(per)
            rates.append(n / (time.perf_counter() - t0))
        return figure(rates, "steps/s")
    finally:
        backend.close()
        env.close()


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
    """Aggregate steps/s of ``seeds`` trained together (:func:`labrl.lockstep.train_many`)."""
    from labrl.lockstep import train_many
    from labrl.runs import RunDirectory

    t0 = time.perf_counter()
    dirs = [RunDirectory.create(out, f"s{s}") for s in seeds]
    train_many(recipe, seeds, dirs)
    steps = sum(int(d.read_episodes()[-1]["total_steps"]) for d in dirs)
    return steps / (time.perf_counter() - t0)


def _alone_rate(recipe: Any, seeds: list[int], out: Any) -> float:
    """Aggregate steps/s of ``seeds`` trained one after another, each as ``labrl run`` does."""
    from labrl.lockstep import train_alone
    from labrl.runs import RunDirectory

    t0, steps = time.perf_counter(), 0
    for s in seeds:
        d = RunDirectory.create(out, f"s{s}")
        train_alone(recipe, s, d)
        steps += int(d.read_episodes()[-1]["total_steps"])
    return steps / (time.perf_counter() - t0)
