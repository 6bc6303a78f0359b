"""Algorithm 1 of the paper: online Q-learning with a reservoir as the Q-function.

One step loop, :func:`_play`, runs B >= 1 trials of one recipe in lockstep
(trials differ only in ``run.seed``): :func:`train` is B = 1 (``labrl run``),
:func:`train_trials` B trials (``labrl sweep --lockstep``), :func:`evaluate`
plays frozen weights (the paper's Fig. 4c). Each pass, every running trial
takes one step::

    a_n  = argmax_a w_a . v_n, or random w.p. eps   Eq. (3)
    s_{n+1}, r_{n+1} = env.step(a_n)                (env.reset at an episode start)
    v_{n+1} = reservoir(encode(s_{n+1}))            Eq. (1)-(2), all trials in one call
    memory <- (v_n, a_n, r_{n+1}, v_{n+1}, terminated)
    Eq. (4) over a minibatch of 256 from memory, sample by sample, all trials in one call

Eq. (4) of a trial whose minibatch does not hold the newest transition runs
while the reservoir answers (``start_batch`` .. ``finish_batch``: on the
instruments, while they play and acquire); the result is the same.

gymnasium >= 1.0: ``terminated`` does not bootstrap; ``truncated`` (the time
limit) does unless ``agent.bootstrap_truncated`` is false. Every trial draws
only from its own generators (:class:`Seeds`), so trial i of a group plays
exactly the episodes of ``labrl run --seed S_i``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from labrl.agent import LinearQAgent, Readouts, epsilon_at, initial_weights
from labrl.backend import ReservoirBackend, too_many_trials
from labrl.errors import DivergenceError, InputError
from labrl.readout import (
    NodeCenter,
    save_center,
)
from labrl.recipe import Recipe
from labrl.replay import stored_levels
from labrl.runs import RunDirectory, summarise
from labrl.signals import raise_if_interrupted
from labrl.task import make_env, reward_threshold, standard_score
from labrl.trial import (
    UPDATE_RULE,
    Seeds,
    Trial,
    episode_row,
    learner_options,
    make_backend,
    make_encoder,
    make_learner,
    n_features,
    readout_centers,
    trial_recipe,
)

EpisodeCallback = Callable[[dict[str, Any]], None]
TrialCallback = Callable[[int, dict[str, Any]], None]


# -- the step loop -------------------------------------------------------------------
def _play(
    trials: list[Trial],
    backend: ReservoirBackend,
    readouts: Readouts | None,
    on_episode: Callable[[Trial, dict[str, Any]], None] | None,
    epsilon: float | None = None,
) -> None:
    """Step every trial until it has played its episodes (or its weights diverged).

    ``readouts`` None plays frozen weights: nothing stored, no Eq. (4), no
    checkpoints or state. ``epsilon`` None follows the recipe's schedule.
    """
    recipe = trials[0].recipe
    ag, run = recipe.agent, recipe.run
    score = standard_score(recipe.env.id)
    learn_start, bootstrap_truncated = ag.learning_starts, ag.bootstrap_truncated
    n_trials, n_nodes = backend.n_trials, backend.n_nodes
    U = np.zeros((n_trials, n_nodes))  # each trial's masked input, Eq. (1)
    V = np.zeros((n_trials, n_nodes), dtype=np.float32)
    running = [t for t in trials if t.status == "running"]
    # the trials the backend steps (None: all); finished trials are left out
    active = None if len(running) == n_trials else [t.index for t in running]

    while running:
        raise_if_interrupted()  # a Ctrl-C, SIGTERM or SIGHUP whose exception Python dropped
        # -- one step per trial: an episode start, or act (Eq. (3)) and env.step
        stepped = []  # (trial, a_n, r_{n+1}, terminal for Eq. (4), the episode is over)
        for t in running:
            i = t.index
            if t.starting:
                obs, _ = t.env.reset(seed=t.seeds.env_reset_seed(t.episode))
                backend.reset([i])
                t.starting = False
                t.epsilon = (
                    epsilon_at(t.episode, ag.epsilon_min, ag.epsilon_decay)
                    if epsilon is None
                    else epsilon
                )
                if epsilon is None and ag.greedy_when_stopped and t.agent.stopped:
                    t.epsilon = 0.0  # a readout that no longer learns has nothing to explore for
                t.steps, t.reward_sum, t.started_s = 0, 0.0, time.perf_counter()
            else:
                action = t.agent.act(V[i], t.epsilon)
                obs, reward, terminated, truncated, _ = t.env.step(action)
                t.steps += 1
                t.reward_sum += reward
                # gymnasium >= 1.0: a time limit bootstraps unless the recipe says not to
                terminal = terminated or (truncated and not bootstrap_truncated)
                stepped.append((t, action, reward, terminal, terminated or truncated))
            U[i] = t.encoder.encode(obs)
        # -- store the transitions but v_{n+1}; begin the reservoir's answer for every
        # trial, Eq. (1)-(2); while the instruments work, Eq. (4) for each trial whose
        # minibatch does not need the answer (the same draws and results as after it)
        learners, diverged, deferred = [], [], []
        if readouts is not None:
            for t, action, reward, terminal, _ in stepped:
                t.memory.add_pending(V[t.index], action, reward, terminal)
                if t.memory.size >= learn_start:
                    learners.append(t.index)
        pending = backend.start_batch(U, active)
        if learners:
            diverged, deferred = readouts.learn_ahead(learners)
        # float32 from here on (the replay memory's and the readout's type)
        V_next = np.asarray(backend.finish_batch(pending), dtype=np.float32)
        if readouts is not None:
            for t, *_ in stepped:
                t.memory.complete(V_next[t.index])
            if deferred:
                diverged += readouts.learn_deferred(deferred)
        stopped = False
        for i in sorted(diverged):
            t, stopped = trials[i], True
            t.status = "diverged"
            t.message = (
                f"the readout weights became NaN/inf at step {t.steps}; "
                "lower agent.alpha or check the node scale"
            )
        V = V_next
        # -- episode end: record, then checkpoint, then state (rows past the saved
        # state are dropped on resume and re-played, bit for bit on a simulated backend)
        for t, _, _, _, over in stepped:
            if not over or t.status != "running":
                continue
            t.total_steps += t.steps
            row = episode_row(
                t.episode, score(t.steps, t.reward_sum), t.steps, t.epsilon, t.reward_sum,
                time.perf_counter() - t.started_s, t.total_steps, backend.episode_stats(),
            )  # fmt: skip
            t.run_dir.append_episode(row)
            if readouts is not None:
                t.agent.episode_end(t.reward_sum)  # before the state is saved
            t.episode += 1
            last = t.episode == t.episodes
            if readouts is not None:
                if t.episode % run.checkpoint_every == 0 or last:
                    t.run_dir.save_checkpoint(t.episode, t.agent.weights)
                now = time.monotonic()
                if t.saved_s is None or now - t.saved_s >= run.state_interval_s or last:
                    t.run_dir.save_state(t.state(backend))
                    t.saved_s = now
            if last:
                t.status, stopped = "completed", True
            else:
                t.starting = True
            if on_episode is not None:
                on_episode(t, row)
        if stopped:
            running = [t for t in running if t.status == "running"]
            active = [t.index for t in running]


# -- training and evaluation -----------------------------------------------------------
def train_trials(
    recipes: list[Recipe],
    backend: ReservoirBackend,
    run_dirs: list[RunDirectory],
    on_episode: TrialCallback | None = None,
    resume: bool = False,
) -> list[dict[str, Any]]:
    """Algorithm 1 for B trials of one recipe in lockstep; trial i records into ``run_dirs[i]``.

    The recipes differ only in ``run.seed``; ``backend`` is open, built for
    B trials (``make_backend(recipe, seeds)``), and closed by the caller.
    Each trial appends its episodes to episodes.csv, checkpoints its weights
    and saves its resumable state (after its first episode, then every
    ``run.state_interval_s`` and at its last episode) in its own directory,
    as ``labrl run`` does; recipe.yaml, meta.json and summary.json are the
    caller's. With ``resume`` every trial continues from its own state (a
    finished one only reports). A trial whose weights diverge stops alone.

    Returns:
        one summary per trial (status ``completed`` or ``diverged``), in order.

    Raises:
        InputError: recipes that differ in more than ``run.seed``, or a group
            on a backend that runs one trial at a time.
    """
    trials = _train(recipes, backend, run_dirs, on_episode, resume)
    extra = {"lockstep_trials": len(trials)} if len(trials) > 1 else {}
    return [summary_of(t.recipe, t.run_dir, t.status, **extra) for t in trials]


def train(
    recipe: Recipe,
    backend: ReservoirBackend,
    run_dir: RunDirectory,
    on_episode: EpisodeCallback | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Algorithm 1: train the readout for ``recipe.run.episodes`` episodes (one trial).

    Each finished episode is appended to episodes.csv, its weights are
    checkpointed, and the full state is saved for ``--resume``. The backend
    must be open; closing it is the caller's job (it owns the instruments).

    Returns:
        the summary (solved_at, best_ma100, ...) of the episodes so far.

    Raises:
        DivergenceError: the weights became non-finite.
    """
    each = None if on_episode is None else (lambda i, row: on_episode(row))
    (trial,) = _train([recipe], backend, [run_dir], each, resume)
    if trial.status == "diverged":
        raise DivergenceError(trial.message)
    return summary_of(recipe, run_dir, status="completed")


def _train(
    recipes: list[Recipe],
    backend: ReservoirBackend,
    run_dirs: list[RunDirectory],
    on_episode: TrialCallback | None,
    resume: bool,
) -> list[Trial]:
    """Set up the trials of ``recipes`` (restored with ``resume``), play them, return them."""
    _check_group(recipes, backend, run_dirs)
    ag = recipes[0].agent
    seeds = [Seeds(r.run.seed) for r in recipes]
    envs = [make_env(r) for r in recipes]
    try:
        n_actions = int(envs[0].action_space.n)
        n = n_features(recipes[0], backend.n_nodes)
        weights = np.stack([initial_weights(s.weights(), n_actions, n, ag.weight_init)
                            for s in seeds])  # fmt: skip
        encoders = [make_encoder(r, env) for r, env in zip(recipes, envs, strict=True)]
        states = [rd.load_state() if resume else None for rd in run_dirs]
        # before any trial is restored: the probe leaves each trial's backend state as found
        centers = readout_centers(recipes, backend, encoders, run_dirs, states)
        features = None if centers[0] is None else [c.features() for c in centers]
        levels = stored_levels(ag.replay_storage, backend.node_levels)
        readouts = Readouts(weights, [s.agent() for s in seeds], ag.alpha, ag.gamma,
                            UPDATE_RULE[ag.update], ag.memory, ag.batch, features,
                            **learner_options(recipes[0]), node_levels=levels)  # fmt: skip
        trials = []
        for i, (r, env, rd) in enumerate(zip(recipes, envs, run_dirs, strict=True)):
            t = Trial(i, r, seeds[i], env, encoders[i], readouts.agents[i],
                      readouts.memories[i], rd, r.run.episodes, center=centers[i])  # fmt: skip
            if (state := states[i]) is not None:
                t.restore(state, backend)
            rd.truncate_episodes(t.episode)
            if t.episode >= t.episodes:
                t.status = "completed"
            trials.append(t)
        report = None if on_episode is None else (lambda t, row: on_episode(t.index, row))
        _play(trials, backend, readouts, report)
    finally:
        for env in envs:
            env.close()
    return trials


def _check_group(
    recipes: list[Recipe], backend: ReservoirBackend, run_dirs: list[RunDirectory]
) -> None:
    """One run directory per recipe, a backend for as many trials, recipes alike but the seed."""
    n = len(recipes)
    if n == 0 or len(run_dirs) != n:
        raise InputError(
            f"train_trials: {n} recipes need as many run directories, got {len(run_dirs)}"
        )
    if backend.n_trials != n:
        if backend.max_trials is not None and n > backend.max_trials:
            raise InputError(too_many_trials(recipes[0].backend.kind, backend.max_trials, n))
        raise InputError(
            f"train_trials: the backend was built for {backend.n_trials} trials, got {n} recipes"
        )
    first = recipes[0].model_dump(mode="json") if n > 1 else {}
    for r in recipes[1:]:
        other = r.model_dump(mode="json")
        other["run"]["seed"] = first["run"]["seed"]
        if other != first:
            raise InputError("train_trials: the trials' recipes must differ only in run.seed")


def evaluate(
    recipe: Recipe,
    backend: ReservoirBackend,
    weights: np.ndarray,
    run_dir: RunDirectory,
    episodes: int,
    epsilon: float | None = None,
    on_episode: EpisodeCallback | None = None,
    center: NodeCenter | None = None,
) -> dict[str, Any]:
    """Play ``episodes`` episodes with frozen ``weights`` (no updates; Fig. 4c).

    ``center``: the trained run's readout centre (its ``readout.npz``), needed
    unless the recipe's readout is ``paper``; it is copied into ``run_dir``.
    """
    readout = recipe.agent.readout
    if (readout == "paper") != (center is None) or (center and center.readout != readout):
        have = "none" if center is None else repr(center.readout)
        raise InputError(
            f"evaluate: the recipe's agent.readout is {readout!r}, the run's readout centre is "
            f"{have} (readout.npz in the run directory)"
        )
    env = make_env(recipe)
    try:
        seeds = Seeds(recipe.run.seed)
        expected = (int(env.action_space.n), n_features(recipe, backend.n_nodes))
        if weights.shape != expected:
            raise InputError(
                f"checkpoint weights have shape {weights.shape}, the task and reservoir need "
                f"{expected}"
            )
        if center is not None and center.center.size != backend.n_nodes:
            raise InputError(
                f"the run's readout centre has {center.center.size} nodes, the reservoir "
                f"{backend.n_nodes}"
            )
        if center is not None:
            save_center(run_dir.path, center)
        features = None if center is None else center.features()
        agent = LinearQAgent(weights.copy(), recipe.agent.alpha, recipe.agent.gamma, seeds.agent(),
                             features=features)  # fmt: skip
        trial = Trial(0, recipe, seeds, env, make_encoder(recipe, env), agent, None, run_dir,
                      episodes, center=center)  # fmt: skip
        eps = recipe.agent.eval_epsilon if epsilon is None else epsilon
        report = None if on_episode is None else (lambda t, row: on_episode(row))
        _play([trial], backend, None, report, epsilon=eps)
    finally:
        env.close()
    return summary_of(recipe, run_dir, status="completed")


# -- records ----------------------------------------------------------------------
def summary_of(recipe: Recipe, run_dir: RunDirectory, status: str, **extra: Any) -> dict[str, Any]:
    """summary.json content from the episodes recorded so far."""
    returns = run_dir.returns()
    return summarise(
        returns,
        reward_threshold(recipe.env.id),
        env_id=recipe.env.id,
        backend=recipe.backend.kind,
        seed=recipe.run.seed,
        status=status,
        **extra,
    )


__all__ = [
    "Seeds",
    "evaluate",
    "make_backend",
    "make_encoder",
    "make_learner",
    "n_features",
    "readout_centers",
    "summary_of",
    "train",
    "train_trials",
    "trial_recipe",
]
