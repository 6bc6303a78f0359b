"""Replay memory: a ring buffer of node-vector transitions (Methods, experience replay).

It stores the node states v_n and v_{n+1}, not the environment states: on
hardware a state cannot be re-measured for free, and the reservoir's answer
is what the readout learns from. Storage is contiguous float32, so a
minibatch is gathered by index inside the compiled update.
"""

from __future__ import annotations

import numpy as np


class ReplayMemory:
    """Fixed-capacity ring buffer of (v, a, r, v_next, terminated).

    Args:
        capacity: number of transitions kept (the paper's 4,000).
        n_nodes: length of a node vector, N.
    """

    def __init__(self, capacity: int, n_nodes: int, bank: ReplayBank | None = None, row: int = 0):
        self.capacity = capacity
        if bank is None:
            bank = ReplayBank(1, capacity, n_nodes)
        self.v = bank.v[row]
        self.v_next = bank.v_next[row]
        self.action = bank.action[row]
        self.reward = bank.reward[row]
        self.terminated = bank.terminated[row]
        self.size = 0
        self.cursor = 0

    def __len__(self) -> int:
        return self.size

    def add(
        self, v: np.ndarray, action: int, reward: float, v_next: np.ndarray, terminated: bool
    ) -> None:
        """Store one transition, overwriting the oldest when full."""
        i = self.cursor
        self.v[i] = v
        self.v_next[i] = v_next
        self.action[i] = action
        self.reward[i] = reward
        self.terminated[i] = terminated
        self.cursor = (i + 1) % self.capacity
        if self.size < self.capacity:
            self.size += 1

    def sample_indices(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """``batch`` indices drawn uniformly with replacement from what is stored."""
        return rng.integers(0, self.size, size=batch)

    def state(self) -> dict[str, np.ndarray | int]:
        """The filled part of the memory, for a resumable checkpoint."""
        n = self.size  # views: the caller serialises them at once
        return {
            "v": self.v[:n],
            "v_next": self.v_next[:n],
            "action": self.action[:n],
            "reward": self.reward[:n],
            "terminated": self.terminated[:n],
            "size": n,
            "cursor": self.cursor,
        }

    def load_state(self, state: dict) -> None:
        """Restore what ``state`` returned."""
        n = int(state["size"])
        for key in ("v", "v_next", "action", "reward", "terminated"):
            getattr(self, key)[:n] = state[key]
        self.size, self.cursor = n, int(state["cursor"])


class ReplayBank:
    """Stacked storage for the memories of several lockstep trials: (T, capacity, N).

    ``ReplayMemory(capacity, n, bank, row)`` is trial ``row``'s view, so one
    compiled call can update every trial from its own memory.
    """

    def __init__(self, n_trials: int, capacity: int, n_nodes: int):
        shape = (n_trials, capacity)
        self.v = np.zeros((*shape, n_nodes), dtype=np.float32)
        self.v_next = np.zeros((*shape, n_nodes), dtype=np.float32)
        self.action = np.zeros(shape, dtype=np.int64)
        self.reward = np.zeros(shape, dtype=np.float32)
        self.terminated = np.zeros(shape, dtype=np.bool_)

    def memories(self) -> list[ReplayMemory]:
        """One ReplayMemory view per trial."""
        n_trials, capacity, n_nodes = self.v.shape
        return [ReplayMemory(capacity, n_nodes, self, i) for i in range(n_trials)]
