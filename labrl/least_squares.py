"""Least-squares readouts on the replay memory: LSTD-Q and fitted Q iteration with ridge.

Beyond Eq. (4): instead of a stochastic step per sampled transition, the
readout W (A, F) is solved from everything in the replay memory every
``every`` stored transitions, and the agent acts greedily on it (with the
recipe's epsilon) until the next solve. With x = x(v) the readout's
features (:mod:`labrl.features`), transition j = (x_j, a_j, r_j, x'_j,
t_j) and d_j = 0 if it terminated, else 1:

``lstdq`` (LSTD-Q, Lagoudakis & Parr 2003), for the greedy policy
pi(x') = argmax_b w_b . x' of the current weights, solves

    (A + lambda I) w = b,   A = sum_j phi_j (phi_j - gamma d_j phi'_j)^T,   b = sum_j r_j phi_j

with phi_j = e_{a_j} (x) x_j and phi'_j = e_{pi(x'_j)} (x) x'_j, so w is W's
rows stacked. Per action block: A_aa = G_a - gamma C_aa and A_ab = -gamma C_ab,
G_a = sum_{a_j = a} x_j x_j^T, C_ab = sum_{a_j = a, pi_j = b} d_j x_j x'_j^T,
b_a = sum_{a_j = a} r_j x_j. ``rounds`` solves in a row, each with pi of the
previous one (policy iteration, LSPI).

``fqi`` (fitted Q iteration with ridge) repeats ``rounds`` times

    w_a = (G_a + lambda I)^-1 sum_{a_j = a} y_j x_j,   y_j = r_j + gamma d_j max_b w_b . x'_j

The memory is read in chunks of :data:`CHUNK` transitions and every sum is
a float64 matrix product over a chunk (BLAS), so nothing loops per sample
in Python and the float64 temporaries stay a few MB whatever the memory holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from labrl.replay import ReplayMemory

#: transitions decoded and turned into float64 features at a time
CHUNK = 4096

METHODS = ("lstdq", "fqi")


@dataclass(frozen=True)
class LeastSquaresSettings:
    """What a least-squares learner solves, and how often.

    Args:
        method: "lstdq" or "fqi" (module docstring).
        every: stored transitions (environment steps) between solves.
        ridge: lambda, in the units of sum_j x_j x_j^T.
        rounds: LSPI rounds (lstdq) or fitted iterations (fqi) per solve.
    """

    method: str = "lstdq"
    every: int = 2000
    ridge: float = 10.0
    rounds: int = 3

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.every < 1 or self.rounds < 1 or not self.ridge > 0:
            raise ValueError("every and rounds must be >= 1 and ridge > 0")


@dataclass
class Transitions:
    """One chunk of the memory as float64 features: x (m, F), a (m,), r (m,), x' (m, F),
    d (m,) (1 where the transition bootstraps)."""

    x: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    x_next: np.ndarray
    bootstrap: np.ndarray


def features64(v: np.ndarray, center: np.ndarray, scale: np.ndarray, bias: bool) -> np.ndarray:
    """x = ((v - c) * s, 1 if ``bias``) for rows v (m, N), float64 (m, N + bias).

    The float32 products first, as :func:`labrl.features.apply_features` rounds
    them, so the solve sees the features acting sees.
    """
    x32 = (np.asarray(v, np.float32) - center) * scale
    if not bias:
        return x32.astype(np.float64)
    out = np.ones((x32.shape[0], x32.shape[1] + 1))
    out[:, :-1] = x32
    return out


def memory_chunks(
    memory: ReplayMemory, center: np.ndarray, scale: np.ndarray, bias: bool, chunk: int = CHUNK
) -> list[Transitions]:
    """The stored transitions of ``memory`` in chunks (:class:`Transitions`)."""
    n = memory.size
    bank, row = memory.bank, memory.row
    out = []
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        out.append(
            Transitions(
                features64(bank.decoded(row, memory.v_index[lo:hi]), center, scale, bias),
                memory.action[lo:hi].astype(np.int64),
                memory.reward[lo:hi].astype(np.float64),
                features64(bank.decoded(row, memory.next_index[lo:hi]), center, scale, bias),
                (~memory.terminated[lo:hi]).astype(np.float64),
            )
        )
    return out


def gram(chunks: list[Transitions], n_actions: int) -> tuple[np.ndarray, np.ndarray]:
    """G_a = sum_{a_j = a} x_j x_j^T (A, F, F) and b_a = sum_{a_j = a} r_j x_j (A, F)."""
    f = chunks[0].x.shape[1]
    g = np.zeros((n_actions, f, f))
    b = np.zeros((n_actions, f))
    for c in chunks:
        for a in range(n_actions):
            xa = c.x[c.action == a]
            g[a] += xa.T @ xa
            b[a] += c.reward[c.action == a] @ xa
    return g, b


def greedy(x_next: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """pi(x') = argmax_b w_b . x' per row (ties: the lowest action, as ``np.argmax``)."""
    return np.argmax(x_next @ weights.T, axis=1)


def lstdq_solve(
    chunks: list[Transitions],
    g: np.ndarray,
    b: np.ndarray,
    weights: np.ndarray,
    gamma: float,
    ridge: float,
) -> np.ndarray:
    """One LSTD-Q solve (A + lambda I) w = b for the greedy policy of ``weights`` (A, F)."""
    n_actions, f = weights.shape
    cross = np.zeros((n_actions, n_actions, f, f))
    for c in chunks:
        pi = greedy(c.x_next, weights)
        for a in range(n_actions):
            taken = c.action == a
            for p in range(n_actions):
                sel = taken & (pi == p)
                cross[a, p] += c.x[sel].T @ (c.x_next[sel] * c.bootstrap[sel, None])
    big = -gamma * cross.transpose(0, 2, 1, 3).reshape(n_actions * f, n_actions * f)
    for a in range(n_actions):
        big[a * f : (a + 1) * f, a * f : (a + 1) * f] += g[a]
    big[np.diag_indices_from(big)] += ridge
    w = scipy.linalg.solve(big, b.reshape(-1), check_finite=False)
    return w.reshape(n_actions, f)


def fqi_solve(
    chunks: list[Transitions],
    g: np.ndarray,
    weights: np.ndarray,
    gamma: float,
    ridge: float,
    rounds: int,
) -> np.ndarray:
    """``rounds`` fitted Q iterations from ``weights`` (A, F), each a ridge fit per action."""
    n_actions, f = weights.shape
    factors = [scipy.linalg.cho_factor(g[a] + ridge * np.eye(f)) for a in range(n_actions)]
    w = np.array(weights, dtype=np.float64)
    for _ in range(rounds):
        rhs = np.zeros((n_actions, f))
        for c in chunks:
            y = c.reward + gamma * c.bootstrap * np.max(c.x_next @ w.T, axis=1)
            for a in range(n_actions):
                taken = c.action == a
                rhs[a] += y[taken] @ c.x[taken]
        w = np.stack([scipy.linalg.cho_solve(factors[a], rhs[a]) for a in range(n_actions)])
    return w


def solve(
    memory: ReplayMemory,
    weights: np.ndarray,
    settings: LeastSquaresSettings,
    gamma: float,
    center: np.ndarray,
    scale: np.ndarray,
    bias: bool,
) -> np.ndarray:
    """The readout (A, F) float64 that ``settings`` solves from ``memory``, from ``weights``."""
    chunks = memory_chunks(memory, center, scale, bias)
    n_actions = weights.shape[0]
    g, b = gram(chunks, n_actions)
    w = np.array(weights, dtype=np.float64)
    if settings.method == "fqi":
        return fqi_solve(chunks, g, w, gamma, settings.ridge, settings.rounds)
    for _ in range(settings.rounds):
        w = lstdq_solve(chunks, g, b, w, gamma, settings.ridge)
    return w


class LeastSquaresLearner:
    """One trial's least-squares readout: solves every ``settings.every`` stored transitions.

    Its state is the transition count of the next solve and the solves so far
    (the weights themselves are the trial's).
    """

    def __init__(self, settings: LeastSquaresSettings):
        self.settings = settings
        self.next_at = settings.every
        self.solves = 0

    def learn(
        self,
        memory: ReplayMemory,
        weights: np.ndarray,
        gamma: float,
        center: np.ndarray,
        scale: np.ndarray,
        bias: bool,
    ) -> bool:
        """Solve into ``weights`` (A, F) float32, in place, once ``memory`` has stored
        ``next_at`` transitions; True if it solved."""
        if memory.count < self.next_at:
            return False
        w = solve(memory, weights, self.settings, gamma, center, scale, bias)
        weights[:] = w  # float32, as Eq. (3) reads it; non-finite is the caller's check
        self.solves += 1
        self.next_at = memory.count + self.settings.every
        return True

    def state(self) -> dict[str, Any]:
        """Plain ints for ``labrl.state_file``."""
        return {"next_at": int(self.next_at), "solves": int(self.solves)}

    def load_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state` returned."""
        self.next_at, self.solves = int(state["next_at"]), int(state["solves"])
