"""Lockstep trials: several seeds of one recipe trained together in one process.

``train_many()`` advances T trials of the same recipe (different ``run.seed``)
step for step: each global step every unfinished trial takes one
environment step (or starts its next episode), the reservoirs of all trials
answer in one ``respond_rows`` call (a vectorised batch on the simulated
backends), and one compiled call applies Eq. (4) for every trial that
learns. Every trial sees exactly the random numbers, inputs and updates it
would see alone, so each trial's episodes.csv equals that of
``labrl run --seed S`` (tests/test_lockstep.py), except for ``wall_s``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numba
import numpy as np

from labrl.agent import LinearQAgent, epsilon_at, initial_weights
from labrl.backend import ReservoirBackend, get_backend
from labrl.errors import InputError
from labrl.loop import (
    Seeds,
    episode_row,
    make_backend,
    make_encoder,
    save_resume_state,
    stored_terminated,
    summary_of,
    train,
)
from labrl.recipe import Recipe, validate_recipe
from labrl.replay import ReplayBank
from labrl.runs import RunDirectory
from labrl.task import make_env, standard_score
from labrl.update_kernel import (
    all_finite,
    sequential_update_many,
    sequential_update_many_parallel,
)

TrialCallback = Callable[[int, dict[str, Any]], None]


def trial_recipe(recipe: Recipe, seed: int) -> Recipe:
    """``recipe`` with ``run.seed = seed``, validated."""
    data = recipe.model_dump(mode="json")
    data["run"]["seed"] = seed
    return validate_recipe(data, recipe.source)


def train_alone(recipe: Recipe, seed: int, run_dir: RunDirectory) -> ReservoirBackend:
    """Seed ``seed`` of ``recipe`` trained as a single run, what its lockstep trial must
    equal; returns the (closed) backend, whose state the lockstep trial's should match."""
    r = trial_recipe(recipe, seed)
    with make_backend(r) as backend:
        train(r, backend, run_dir)
    return backend


def train_many(
    recipe: Recipe,
    seeds: list[int],
    run_dirs: list[RunDirectory],
    on_episode: TrialCallback | None = None,
) -> list[dict[str, Any]]:
    """Train one trial per seed in lockstep; trial i records into ``run_dirs[i]``.

    Each run directory gets recipe.yaml, episodes.csv, checkpoints, the final
    resumable state and summary.json, as ``labrl run`` writes them. A trial
    whose weights diverge stops alone (status ``diverged``); the others go on.

    Returns:
        one summary per trial, in the order of ``seeds``.
    """
    if recipe.agent.update != "sequential":
        raise InputError("agent.update: lockstep trials support the sequential update only")
    if len(seeds) != len(run_dirs) or not seeds:
        raise InputError("train_many: give one run directory per seed")
    n_trials = len(seeds)
    recipes = [trial_recipe(recipe, s) for s in seeds]
    trial_seeds = [Seeds(s) for s in seeds]
    envs = [make_env(r) for r in recipes]
    try:
        return _train_many(recipe, recipes, trial_seeds, envs, run_dirs, n_trials, on_episode)
    finally:
        for env in envs:
            env.close()


def _train_many(
    recipe: Recipe,
    recipes: list[Recipe],
    trial_seeds: list[Seeds],
    envs: list,
    run_dirs: list[RunDirectory],
    n_trials: int,
    on_episode: TrialCallback | None,
) -> list[dict[str, Any]]:
    ag, run = recipe.agent, recipe.run
    # one encoder per trial: with reservoir.mask_seed null each seed has its own mask
    encoders = [make_encoder(r, env) for r, env in zip(recipes, envs, strict=True)]
    n_actions = int(envs[0].action_space.n)
    reservoirs = get_backend(recipe.backend.kind).lockstep(
        recipe, [s.backend() for s in trial_seeds]
    )
    n = reservoirs.n_nodes
    weights = np.stack(
        [initial_weights(s.weights(), n_actions, n, ag.weight_init) for s in trial_seeds]
    )
    agents = [
        LinearQAgent(weights[i], ag.alpha, ag.gamma, trial_seeds[i].agent())
        for i in range(n_trials)
    ]
    # each agent's weights are a view of the stack (LinearQAgent keeps a contiguous
    # float32 array as given), which the batch kernel updates in place
    bank = ReplayBank(n_trials, ag.memory, n)
    memories = bank.memories()
    index = np.zeros((n_trials, ag.batch), dtype=np.int64)
    score = standard_score(recipe.env.id)
    # numba's threads (NUMBA_NUM_THREADS; a sweep worker gets its share of the
    # cores) split the trials' updates; the result is the same either way
    update_many = (
        sequential_update_many_parallel if numba.get_num_threads() > 1 else sequential_update_many
    )

    episode = np.zeros(n_trials, dtype=np.int64)
    steps = np.zeros(n_trials, dtype=np.int64)
    total_steps = np.zeros(n_trials, dtype=np.int64)
    reward_sum = np.zeros(n_trials)
    epsilon = np.ones(n_trials)
    started = np.zeros(n_trials)
    needs_reset = np.ones(n_trials, dtype=bool)
    status = ["completed"] * n_trials
    active = list(range(n_trials))
    v = np.zeros((n_trials, n), dtype=np.float32)
    U = np.zeros((n_trials, n))
    actions = np.zeros(n_trials, dtype=np.int64)
    rewards = np.zeros(n_trials)
    terminated = np.zeros(n_trials, dtype=bool)
    ended = np.zeros(n_trials, dtype=bool)

    for r, rd in zip(recipes, run_dirs, strict=True):
        rd.write_recipe(r.to_yaml())
    reservoirs.open()
    try:
        while active:
            rows = np.asarray(active)
            resets = [i for i in active if needs_reset[i]]
            if resets:
                reservoirs.reset_rows(np.asarray(resets))
            for i in active:
                if needs_reset[i]:
                    obs, _ = envs[i].reset(seed=trial_seeds[i].env_reset_seed(int(episode[i])))
                    epsilon[i] = epsilon_at(int(episode[i]), ag.epsilon_min, ag.epsilon_decay)
                    steps[i], reward_sum[i], started[i] = 0, 0.0, time.perf_counter()
                else:
                    actions[i] = agents[i].act(v[i], epsilon[i])
                    obs, rewards[i], term, truncated, _ = envs[i].step(int(actions[i]))
                    ended[i] = term or truncated
                    terminated[i] = stored_terminated(term, truncated, ag.bootstrap_truncated)
                U[i] = encoders[i].encode(obs)
            v_next = reservoirs.respond_rows(U[rows], rows)

            learners = []
            for j, i in enumerate(active):
                if needs_reset[i]:
                    needs_reset[i] = False
                    v[i] = v_next[j]
                    continue
                mem = memories[i]
                mem.add(v[i], int(actions[i]), rewards[i], v_next[j], bool(terminated[i]))
                steps[i] += 1
                reward_sum[i] += rewards[i]
                v[i] = v_next[j]
                if mem.size >= ag.learning_starts:
                    index[i] = mem.sample_indices(agents[i].rng, ag.batch)
                    learners.append(i)
            if learners:
                update_many(
                    weights, bank.v, bank.action, bank.reward, bank.v_next, bank.terminated,
                    index, np.asarray(learners, dtype=np.int64), ag.alpha, ag.gamma,
                )  # fmt: skip

            finished = []
            for i in active:
                if needs_reset[i] or not ended[i]:
                    continue
                if i in learners and not all_finite(weights[i]):
                    status[i] = "diverged"
                    finished.append(i)
                    continue
                ended[i] = False
                total_steps[i] += steps[i]
                row = episode_row(
                    int(episode[i]), score(int(steps[i]), reward_sum[i]), int(steps[i]),
                    epsilon[i], reward_sum[i], time.perf_counter() - started[i],
                    int(total_steps[i]), {},
                )  # fmt: skip
                run_dirs[i].append_episode(row)
                episode[i] += 1
                last = episode[i] == run.episodes
                if episode[i] % run.checkpoint_every == 0 or last:
                    run_dirs[i].save_checkpoint(int(episode[i]), weights[i])
                if on_episode is not None:
                    on_episode(i, row)
                if last:
                    save_resume_state(
                        run_dirs[i], int(episode[i]), int(total_steps[i]), agents[i],
                        memories[i], reservoirs.member_state(i), encoders[i],
                    )  # fmt: skip
                    finished.append(i)
                else:
                    needs_reset[i] = True
            if finished:
                active = [i for i in active if i not in finished]
    finally:
        reservoirs.close()

    summaries = []
    for i, (r, rd) in enumerate(zip(recipes, run_dirs, strict=True)):
        summary = summary_of(r, rd, status=status[i], lockstep_trials=n_trials)
        rd.write_summary(summary)
        summaries.append(summary)
    return summaries


__all__ = ["train_many", "trial_recipe"]
