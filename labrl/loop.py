"""Algorithm 1 of the paper: online Q-learning with a reservoir as the Q-function.

``train()`` runs the episodes of a recipe on an open backend and records
them in a run directory; ``evaluate()`` plays frozen weights (the paper's
Fig. 4c). Both share ``play_episode()``, the one function that knows how an
episode starts and ends (gymnasium >= 1.0: ``terminated`` does not
bootstrap, ``truncated`` at the time limit does).

Per step (Algorithm 1)::

    v_n  = reservoir(encode(s_n))                 Eq. (1)-(2), node states
    a_n  = argmax_a w_a . v_n, or random w.p. eps Eq. (3)
    s_{n+1}, r_{n+1} = env.step(a_n)
    v_{n+1} = reservoir(encode(s_{n+1}))
    memory <- (v_n, a_n, r_{n+1}, v_{n+1}, terminated)
    Eq. (4) over a minibatch of 256 from memory, sample by sample
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from labrl.agent import LinearQAgent, epsilon_at, initial_weights
from labrl.backend import ReservoirBackend
from labrl.encoding import InputEncoder, make_mask, observation_bounds
from labrl.errors import DivergenceError, InputError
from labrl.recipe import AgentSection, Recipe
from labrl.replay import ReplayMemory
from labrl.runs import EPISODE_COLUMNS, RunDirectory, summarise
from labrl.task import make_env, reward_threshold, standard_score

EpisodeCallback = Callable[[dict[str, Any]], None]


# -- the task's input ---------------------------------------------------------------
def make_encoder(recipe: Recipe, env: gym.Env) -> InputEncoder:
    """Eq. (1) for this task: bounds from the recipe or the task, mask from ``mask_seed``
    (null: from ``run.seed``, so every seed of a sweep has its own mask)."""
    space = env.observation_space
    low, high = observation_bounds(
        recipe.env.id, space.low, space.high, recipe.env.obs_low, recipe.env.obs_high
    )
    res = recipe.reservoir
    mask_seed = res.mask_seed if res.mask_seed is not None else Seeds(recipe.run.seed).mask_seed()
    mask = make_mask(low.size, res.nodes, mask_seed)
    return InputEncoder(mask, res.input_scale, res.input_bias, low, high)


@dataclass
class Seeds:
    """The one seeding block: every generator of a run derives from ``run.seed``."""

    seed: int

    def generator(self, stream: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(stream,)))

    def weights(self) -> np.random.Generator:
        return self.generator(0)

    def agent(self) -> np.random.Generator:
        return self.generator(1)

    def backend(self) -> np.random.Generator:
        return self.generator(2)

    def mask_seed(self) -> int:
        """Seed of the input mask when ``reservoir.mask_seed`` is null (a mask per run seed)."""
        return int(np.random.SeedSequence(self.seed, spawn_key=(4,)).generate_state(1)[0])

    def env_reset_seed(self, episode: int) -> int:
        """Seed of ``env.reset`` for episode ``episode``, so any episode can be replayed."""
        ss = np.random.SeedSequence(self.seed, spawn_key=(3, episode))
        return int(ss.generate_state(1)[0])


def make_backend(recipe: Recipe) -> ReservoirBackend:
    """The recipe's reservoir (not yet opened), seeded from ``run.seed``."""
    from labrl.backend import get_backend

    return get_backend(recipe.backend.kind).from_recipe(recipe, Seeds(recipe.run.seed).backend())


def make_learner(
    recipe: Recipe, seeds: Seeds, n_actions: int, n_nodes: int
) -> tuple[LinearQAgent, ReplayMemory]:
    """The readout (initial weights from the seeds) and an empty replay memory for a trial."""
    ag = recipe.agent
    weights = initial_weights(seeds.weights(), n_actions, n_nodes, ag.weight_init)
    agent = LinearQAgent(weights, ag.alpha, ag.gamma, seeds.agent(), ag.update)
    return agent, ReplayMemory(ag.memory, n_nodes)


# -- one episode ---------------------------------------------------------------
def stored_terminated(terminated: bool, truncated: bool, bootstrap_truncated: bool) -> bool:
    """The replay memory's ``terminated`` flag of a step (no max term in Eq. (4) if True).

    A time limit bootstraps unless ``agent.bootstrap_truncated`` is false.
    """
    return terminated or (truncated and not bootstrap_truncated)


def play_episode(
    env: gym.Env,
    encoder: InputEncoder,
    backend: ReservoirBackend,
    agent: LinearQAgent,
    epsilon: float,
    reset_seed: int,
    memory: ReplayMemory | None = None,
    rules: AgentSection | None = None,
) -> tuple[int, float]:
    """Play one episode; learn from ``memory`` when it is given, by ``rules`` (the
    recipe's ``agent`` section, then required: minibatch, learning start, time-limit
    bootstrap). Returns (steps, reward sum).

    Raises:
        DivergenceError: the weights became non-finite.
    """
    obs, _ = env.reset(seed=reset_seed)
    backend.reset()
    encode, respond, act, step = encoder.encode, backend.respond, agent.act, env.step
    # Node states are float32 from here on (the replay memory's and the readout's
    # type) whatever the backend returns, so a trial acts alike alone and in lockstep.
    f32 = np.float32
    if memory is not None:
        if rules is None:
            raise ValueError("play_episode: a replay memory needs the agent rules")
        batch, learn_start, bootstrap = (
            rules.batch,
            rules.learning_starts,
            rules.bootstrap_truncated,
        )
    v = np.asarray(respond(encode(obs)), dtype=f32)
    steps, reward_sum = 0, 0.0
    while True:
        action = act(v, epsilon)
        obs, reward, terminated, truncated, _ = step(action)
        v_next = np.asarray(respond(encode(obs)), dtype=f32)
        steps += 1
        reward_sum += reward
        if memory is not None:
            memory.add(
                v, action, reward, v_next, stored_terminated(terminated, truncated, bootstrap)
            )
            if memory.size >= learn_start and not agent.learn(memory, batch):
                raise DivergenceError(
                    f"the readout weights became NaN/inf at step {steps}; "
                    "lower agent.alpha or check the node scale"
                )
        if terminated or truncated:
            return steps, reward_sum
        v = v_next


# -- records ----------------------------------------------------------------------
def episode_row(
    episode: int,
    score: float,
    steps: int,
    epsilon: float,
    train_return: float,
    wall_s: float,
    total_steps: int,
    extra: dict[str, Any],
) -> dict[str, Any]:
    """One episodes.csv row; ``episode`` counted from 0 here, written from 1."""
    values = [episode + 1, score, steps, round(epsilon, 6), train_return, round(wall_s, 6),
              total_steps]  # fmt: skip
    return {**dict(zip(EPISODE_COLUMNS, values, strict=True)), **extra}


def save_resume_state(
    run_dir: RunDirectory,
    episodes_done: int,
    total_steps: int,
    agent: LinearQAgent,
    memory: ReplayMemory,
    backend_state: dict[str, Any],
    encoder: InputEncoder,
) -> None:
    """Everything ``--resume`` needs, written atomically (state/latest.npz)."""
    run_dir.save_state(
        {
            "episode": episodes_done,
            "total_steps": total_steps,
            "weights": agent.weights,
            "agent_rng": agent.rng.bit_generator.state,
            "memory": memory.state(),
            "backend": backend_state,
            "mask": encoder.mask,
        }
    )


# -- training ---------------------------------------------------------------------
def train(
    recipe: Recipe,
    backend: ReservoirBackend,
    run_dir: RunDirectory,
    on_episode: EpisodeCallback | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Algorithm 1: train the readout for ``recipe.run.episodes`` episodes.

    Each finished episode is appended to episodes.csv, its weights are
    checkpointed, and the full state is saved for ``--resume``. The backend
    must be open; closing it is the caller's job (it owns the instruments).

    Returns:
        the summary (solved_at, best_ma100, ...) of the episodes so far.
    """
    env = make_env(recipe)
    try:
        encoder = make_encoder(recipe, env)
        seeds = Seeds(recipe.run.seed)
        ag, run = recipe.agent, recipe.run
        agent, memory = make_learner(recipe, seeds, int(env.action_space.n), backend.n_nodes)
        score = standard_score(recipe.env.id)
        first, total_steps = 0, 0

        if resume and (state := run_dir.load_state()) is not None:
            first, total_steps = state["episode"], state["total_steps"]
            agent.weights[:] = state["weights"]
            agent.rng.bit_generator.state = state["agent_rng"]
            memory.load_state(state["memory"])
            backend.set_state(state["backend"])
            if not np.array_equal(state["mask"], encoder.mask):
                raise InputError(f"{run_dir.path}: the recipe's input mask differs from the run's")
        run_dir.truncate_episodes(first)
        last_save = time.monotonic()

        for episode in range(first, run.episodes):
            epsilon = epsilon_at(episode, ag.epsilon_min, ag.epsilon_decay)
            t0 = time.perf_counter()
            steps, reward_sum = play_episode(
                env,
                encoder,
                backend,
                agent,
                epsilon,
                seeds.env_reset_seed(episode),
                memory,
                ag,
            )
            total_steps += steps
            row = episode_row(
                episode, score(steps, reward_sum), steps, epsilon, reward_sum,
                time.perf_counter() - t0, total_steps, backend.episode_stats(),
            )  # fmt: skip
            # Record, then checkpoint, then state: rows past the saved state are
            # dropped on resume and re-played, bit for bit on a simulated backend.
            run_dir.append_episode(row)
            if (episode + 1) % run.checkpoint_every == 0 or episode + 1 == run.episodes:
                run_dir.save_checkpoint(episode + 1, agent.weights)
            now = time.monotonic()
            # the first episode of every attempt saves too: a run stopped early (a full
            # disk, a kill) is resumable whatever run.state_interval_s says
            if (
                episode == first
                or now - last_save >= run.state_interval_s
                or episode + 1 == run.episodes
            ):
                save_resume_state(
                    run_dir, episode + 1, total_steps, agent, memory, backend.get_state(), encoder
                )
                last_save = now
            if on_episode is not None:
                on_episode(row)
    finally:
        env.close()
    return summary_of(recipe, run_dir, status="completed")


def evaluate(
    recipe: Recipe,
    backend: ReservoirBackend,
    weights: np.ndarray,
    run_dir: RunDirectory,
    episodes: int,
    epsilon: float | None = None,
    on_episode: EpisodeCallback | None = None,
) -> dict[str, Any]:
    """Play ``episodes`` episodes with frozen ``weights`` (no updates; Fig. 4c)."""
    env = make_env(recipe)
    try:
        encoder = make_encoder(recipe, env)
        seeds = Seeds(recipe.run.seed)
        eps = recipe.agent.eval_epsilon if epsilon is None else epsilon
        expected = (int(env.action_space.n), backend.n_nodes)
        if weights.shape != expected:
            raise InputError(
                f"checkpoint weights have shape {weights.shape}, the task and reservoir need "
                f"{expected}"
            )
        agent = LinearQAgent(weights.copy(), recipe.agent.alpha, recipe.agent.gamma, seeds.agent())
        score = standard_score(recipe.env.id)
        total_steps = 0
        for episode in range(episodes):
            t0 = time.perf_counter()
            steps, reward_sum = play_episode(
                env, encoder, backend, agent, eps, seeds.env_reset_seed(episode)
            )
            total_steps += steps
            row = episode_row(
                episode, score(steps, reward_sum), steps, eps, reward_sum,
                time.perf_counter() - t0, total_steps, backend.episode_stats(),
            )  # fmt: skip
            run_dir.append_episode(row)
            if on_episode is not None:
                on_episode(row)
    finally:
        env.close()
    return summary_of(recipe, run_dir, status="completed")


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


def ma100_last(returns: list[float]) -> float:
    """Mean of the last (up to) 100 returns, for progress displays."""
    tail = returns[-100:]
    return float(np.mean(tail)) if tail else float("nan")


__all__ = [
    "Seeds",
    "evaluate",
    "make_backend",
    "make_encoder",
    "make_learner",
    "play_episode",
    "summary_of",
    "train",
]
