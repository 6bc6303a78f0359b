"""The pieces of one trial of Algorithm 1 and the record of its progress.

A trial is one seed of one recipe: its generators (:class:`Seeds`), the
input encoder of Eq. (1), the reservoir backend (shared by a lockstep
group), the readout and replay memory of Eq. (3)-(4), the readout centre of
``agent.readout: centered`` and its run directory. :mod:`labrl.loop` builds
trials from these and steps them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from labrl.agent import LinearQAgent, initial_weights
from labrl.backend import ReservoirBackend, get_backend
from labrl.encoding import InputEncoder, make_mask, observation_bounds
from labrl.errors import InputError
from labrl.least_squares import LeastSquaresSettings
from labrl.readout import (
    PROBE_STREAM,
    NodeCenter,
    load_center,
    measure_centers,
    probe_inputs,
    save_center,
)
from labrl.recipe import Recipe, validate_recipe
from labrl.recipe_steps import ReturnStop
from labrl.replay import ReplayMemory
from labrl.runs import EPISODE_COLUMNS, RunDirectory


# -- seeds and the pieces of a trial ---------------------------------------------------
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

    def probes(self) -> np.random.Generator:
        """The random states whose responses give the readout's centre (labrl.readout)."""
        return self.generator(PROBE_STREAM)

    def mask_seed(self) -> int:
        """Seed of the input mask when ``reservoir.mask_seed`` is null (a mask per run seed)."""
        return int(np.random.SeedSequence(self.seed, spawn_key=(4,)).generate_state(1)[0])

    def env_reset_seed(self, episode: int) -> int:
        """Seed of ``env.reset`` for episode ``episode``, so any episode can be replayed."""
        ss = np.random.SeedSequence(self.seed, spawn_key=(3, episode))
        return int(ss.generate_state(1)[0])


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


def make_backend(recipe: Recipe, trial_seeds: list[int] | None = None) -> ReservoirBackend:
    """The recipe's reservoir (not yet opened), seeded from ``run.seed``, or for a group of
    trials, one per seed of ``trial_seeds`` (trial i's noise from ``Seeds(trial_seeds[i])``).

    Raises:
        InputError: a group on a backend that runs one trial at a time.
    """
    cls = get_backend(recipe.backend.kind)
    if trial_seeds is None:
        return cls.from_recipe(recipe, Seeds(recipe.run.seed).backend())
    return cls.from_recipe(recipe, [Seeds(s).backend() for s in trial_seeds])


def trial_recipe(recipe: Recipe, seed: int) -> Recipe:
    """``recipe`` with ``run.seed = seed``, validated."""
    data = recipe.model_dump(mode="json")
    data["run"]["seed"] = seed
    return validate_recipe(data, recipe.source)


#: agent.update -> the kernel's update rule and where Eq. (4)'s max term takes its weights
UPDATE_RULE = {"sequential": "sequential", "mean": "mean", "target": "sequential",
               "double": "sequential", "lstdq": "least_squares",
               "fqi": "least_squares"}  # fmt: skip
MAX_TERM = {"sequential": "live", "mean": "live", "target": "target", "double": "double",
            "lstdq": "live", "fqi": "live"}  # fmt: skip


def n_features(recipe: Recipe, n_nodes: int) -> int:
    """Length of what the readout sees: N node states, plus the constant 1 unless ``paper``."""
    return n_nodes if recipe.agent.readout == "paper" else n_nodes + 1


def make_learner(
    recipe: Recipe, seeds: Seeds, n_actions: int, n_nodes: int, center: NodeCenter | None = None
) -> tuple[LinearQAgent, ReplayMemory]:
    """The readout (initial weights from the seeds) and an empty replay memory for a trial.

    ``n_nodes`` is N; the memory holds node states v (N,), the readout
    ``n_features(recipe, N)`` weights per action over x(v) (``center``'s features).
    """
    ag = recipe.agent
    n = n_features(recipe, n_nodes)
    weights = initial_weights(seeds.weights(), n_actions, n, ag.weight_init)
    features = None if center is None else center.features()
    agent = LinearQAgent(weights, ag.alpha, ag.gamma, seeds.agent(), UPDATE_RULE[ag.update],
                         features,
                         **learner_options(recipe))  # fmt: skip
    return agent, ReplayMemory(ag.memory, n_nodes)


def learner_options(recipe: Recipe) -> dict[str, Any]:
    """The Eq. (4) variant of ``agent.update`` and ``agent.nlms`` (or the least-squares
    learner of ``lstdq``/``fqi``) as the agent's keywords."""
    ag = recipe.agent
    least_squares = None
    if UPDATE_RULE[ag.update] == "least_squares":
        least_squares = LeastSquaresSettings(ag.update, ag.solve_every, ag.ridge, ag.solve_rounds)
    return {
        "target": MAX_TERM[ag.update],
        "target_every": ag.target_every,
        "nlms": ag.nlms,
        "nlms_eps": ag.nlms_eps,
        "least_squares": least_squares,
        "alpha_decay": ag.alpha_decay,
        "alpha_zero_at": ag.alpha_zero_at,
        "alpha_shape": ag.alpha_shape,
        "alpha_hold": ag.alpha_hold,
        "return_stop": ReturnStop.of(ag),
    }


def readout_centers(
    recipes: list[Recipe],
    backend: ReservoirBackend,
    encoders: list[InputEncoder],
    run_dirs: list[RunDirectory],
    states: list[dict[str, Any] | None],
) -> list[NodeCenter | None]:
    """Each trial's readout centre c: from its resumable state, else its run directory's
    ``readout.npz``, else measured now (``labrl.readout``) and written there.

    A run keeps the c it started with: it is measured once per run directory, never again.
    """
    readout = recipes[0].agent.readout
    if readout == "paper":
        return [None] * len(recipes)
    found: list[NodeCenter | None] = []
    for rd, state in zip(run_dirs, states, strict=True):
        if state is not None and "readout" in state:
            found.append(NodeCenter.from_state(state["readout"], str(rd.state_path)))
        else:
            found.append(load_center(rd.path))
    for rd, c in zip(run_dirs, found, strict=True):
        if c is not None and c.readout != readout:
            raise InputError(
                f"{rd.path}: the run's readout centre is {c.readout!r}, the recipe asks {readout!r}"
            )
    if any(c is None for c in found):
        res = recipes[0].reservoir
        inputs = [
            probe_inputs(e.mask, res.input_scale, res.input_bias, Seeds(r.run.seed).probes(),
                         r.agent.readout_probes)
            for r, e in zip(recipes, encoders, strict=True)
        ]  # fmt: skip
        measured = measure_centers(backend, inputs, readout, recipes[0].agent.readout_bias)
        for i, rd in enumerate(run_dirs):
            if found[i] is None:
                found[i] = measured[i]
                save_center(rd.path, measured[i])
    return found


@dataclass(eq=False)
class Trial:
    """One trial of the loop: its task, readout and records, and the episode in progress."""

    index: int  # row in the backend's batch
    recipe: Recipe
    seeds: Seeds
    env: gym.Env
    encoder: InputEncoder
    agent: LinearQAgent
    memory: ReplayMemory | None  # None: frozen weights
    run_dir: RunDirectory
    episodes: int  # the trial ends after this many episodes
    center: NodeCenter | None = None  # None: the paper's readout on raw node states
    episode: int = 0  # episodes done
    total_steps: int = 0
    status: str = "running"  # then "completed" or "diverged"
    message: str = ""
    saved_s: float | None = None  # time.monotonic() of the last state save in this process
    # the episode in progress
    starting: bool = True  # the next step is an episode start
    epsilon: float = 1.0
    steps: int = 0
    reward_sum: float = 0.0
    started_s: float = 0.0

    def state(self, backend: ReservoirBackend) -> dict[str, Any]:
        """Everything ``--resume`` needs to continue this trial bit for bit."""
        return {
            "episode": self.episode,
            "total_steps": self.total_steps,
            "weights": self.agent.weights,
            "agent_rng": self.agent.rng.bit_generator.state,
            "memory": self.memory.state(),
            "learner": self.agent.learner_state(),
            "backend": backend.get_state(self.index),
            "mask": self.encoder.mask,
            **({} if self.center is None else {"readout": self.center.state()}),
        }

    def restore(self, state: dict[str, Any], backend: ReservoirBackend) -> None:
        """Continue from a saved :meth:`state` (also one saved by a run of this seed alone)."""
        if not np.array_equal(state["mask"], self.encoder.mask):
            raise InputError(f"{self.run_dir.path}: the recipe's input mask differs from the run's")
        self.episode, self.total_steps = int(state["episode"]), int(state["total_steps"])
        self.agent.weights[:] = state["weights"]
        self.agent.rng.bit_generator.state = state["agent_rng"]
        self.agent.load_learner_state(state.get("learner"))
        self.memory.load_state(state["memory"])
        backend.set_state(state["backend"], self.index)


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
