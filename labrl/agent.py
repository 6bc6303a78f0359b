"""The linear Q readout, Eq. (3)-(4), and the epsilon-greedy schedule (Methods).

Only the readout is trained: ``Q(s_n, a) = w_a . v_n`` with one weight
vector of N elements per action over the reservoir's node states v_n.
:class:`Readouts` trains the readouts of B lockstep trials in one compiled
call per step; :class:`LinearQAgent` is one readout.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numba
import numpy as np

from labrl.replay import ReplayBank, ReplayMemory
from labrl.update_kernel import (
    all_finite,
    mean_update,
    sequential_update_many,
    sequential_update_many_parallel,
)


def epsilon_at(episode: int, epsilon_min: float, decay: float) -> float:
    """eps = eps0 + (1 - eps0) exp(-k n_ep), with ``episode`` n_ep counted from 0."""
    return epsilon_min + (1.0 - epsilon_min) * math.exp(-decay * episode)


def initial_weights(
    rng: np.random.Generator, n_actions: int, n_nodes: int, scale: float = 0.1
) -> np.ndarray:
    """Readout weights uniform in [-scale, scale] (Methods: [-0.1, 0.1]), float32 (A, N)."""
    return rng.uniform(-scale, scale, size=(n_actions, n_nodes)).astype(np.float32)


class LinearQAgent:
    """Linear readout over node states, trained by Eq. (4) with experience replay.

    Args:
        weights: (A, N) readout, one row w_a per action; updated in place.
        alpha, gamma: Eq. (4)'s step size and discount.
        rng: generator for exploration and minibatch sampling.
        update: "sequential" (Eq. (4) per sample, the paper's) or "mean".
    """

    def __init__(
        self,
        weights: np.ndarray,
        alpha: float,
        gamma: float,
        rng: np.random.Generator,
        update: str = "sequential",
    ):
        self.weights = np.ascontiguousarray(weights, dtype=np.float32)
        self.n_actions, self.n_nodes = self.weights.shape
        self.alpha, self.gamma = alpha, gamma
        self.rng = rng
        self.update_rule = update
        self._scratch = np.zeros_like(self.weights)
        self._one = np.zeros(1, dtype=np.int64)

    def q_values(self, v: np.ndarray) -> np.ndarray:
        """Eq. (3): Q(s, a) = w_a . v for every action."""
        return self.weights @ v

    def act(self, v: np.ndarray, epsilon: float) -> int:
        """Epsilon-greedy action: random with probability epsilon, else argmax_a Q."""
        if epsilon > 0.0 and self.rng.random() < epsilon:
            return int(self.rng.integers(self.n_actions))
        return int(np.argmax(self.weights @ v))

    def learn(self, memory: ReplayMemory, batch: int) -> bool:
        """One minibatch of Eq. (4) from ``memory``; False if the weights diverged."""
        index = memory.sample_indices(self.rng, batch)
        if self.update_rule == "sequential":
            # the compiled call Readouts makes for B trials, with one trial
            sequential_update_many(
                self.weights[None], memory.v[None], memory.action[None], memory.reward[None],
                memory.v_next[None], memory.terminated[None], index[None], self._one,
                self.alpha, self.gamma,
            )  # fmt: skip
        else:
            mean_update(
                self.weights, memory.v, memory.action, memory.reward, memory.v_next,
                memory.terminated, index, self.alpha, self.gamma, self._scratch,
            )  # fmt: skip
        return all_finite(self.weights)


class Readouts:
    """The readouts and replay memories of B trials, trained together by Eq. (4).

    ``agents[i]`` acts for trial i; its weights are row i of ``weights``
    (B, A, N) and its memory ``memories[i]`` is row i of one
    :class:`~labrl.replay.ReplayBank`, so one compiled call updates every
    trial that learns. Trial i samples its minibatch from its own agent's
    generator and runs the same kernel as a single readout, so it learns
    exactly as it would alone.

    Args:
        weights: (B, A, N) float32 initial readouts; updated in place.
        rngs: one generator per trial (exploration and minibatch sampling).
        alpha, gamma: Eq. (4)'s step size and discount.
        update: "sequential" (Eq. (4) per sample, the paper's) or "mean".
        capacity: replay memory per trial, transitions.
        batch: minibatch per step.
    """

    def __init__(
        self,
        weights: np.ndarray,
        rngs: Sequence[np.random.Generator],
        alpha: float,
        gamma: float,
        update: str,
        capacity: int,
        batch: int,
    ):
        self.weights = np.ascontiguousarray(weights, dtype=np.float32)
        n_trials, _, n_nodes = self.weights.shape
        self.alpha, self.gamma, self.update_rule, self.batch = alpha, gamma, update, batch
        self.agents = [
            LinearQAgent(self.weights[i], alpha, gamma, rngs[i], update) for i in range(n_trials)
        ]
        self.bank = ReplayBank(n_trials, capacity, n_nodes)
        self.memories = self.bank.memories()
        self._index = np.zeros((n_trials, batch), dtype=np.int64)
        self._all = np.arange(n_trials, dtype=np.int64)
        self._scratch = np.zeros_like(self.weights[0])
        self._threads = 0  # numba's threads, asked when two trials first learn together

    def learn(self, trials: list[int]) -> list[int]:
        """One minibatch of Eq. (4) for each of ``trials`` (ascending); returns those whose
        weights became non-finite."""
        index, bank, w = self._index, self.bank, self.weights
        for i in trials:
            index[i] = self.memories[i].sample_indices(self.agents[i].rng, self.batch)
        if self.update_rule == "sequential":
            learners = self._all if len(trials) == len(self._all) else np.asarray(trials, np.int64)
            update = sequential_update_many
            if len(trials) > 1:
                # numba's threads (NUMBA_NUM_THREADS; a sweep worker gets its share of
                # the cores) split the trials' updates; the result is the same either way
                self._threads = self._threads or numba.get_num_threads()
                if self._threads > 1:
                    update = sequential_update_many_parallel
            update(w, bank.v, bank.action, bank.reward, bank.v_next, bank.terminated, index,
                   learners, self.alpha, self.gamma)  # fmt: skip
        else:
            for i in trials:
                mean_update(
                    w[i], bank.v[i], bank.action[i], bank.reward[i], bank.v_next[i],
                    bank.terminated[i], index[i], self.alpha, self.gamma,
                    self._scratch,
                )  # fmt: skip
        return [i for i in trials if not all_finite(w[i])]
