"""The linear Q readout, Eq. (3)-(4), and the epsilon-greedy schedule (Methods).

Only the readout is trained: ``Q(s_n, a) = w_a . v_n`` with one weight
vector of N elements per action over the reservoir's node states v_n.
"""

from __future__ import annotations

import math

import numpy as np

from labrl.replay import ReplayMemory
from labrl.update_kernel import all_finite, mean_update, sequential_update_many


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
            # the same compiled call as lockstep trials (labrl.lockstep) use, with
            # one trial, so a trial learns bit for bit alike alone or in lockstep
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
