"""Compiled Eq. (4) over a minibatch: the training hot path.

Eq. (4), applied to each sampled transition in turn with the weights as
they stand (not averaged over the minibatch: PAPER_NOTES.md measured that
the averaged step does not learn):

    w_a += alpha [r + gamma max_b w_b . v' - w_a . v] v,   a = a_j

Terminated transitions do not bootstrap (the max term is dropped). The
kernels work on float32 rows gathered by index straight from the replay
memory, with contiguous inner loops that numba vectorises; they allocate
nothing per call.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, nogil=True)
def all_finite(weights: np.ndarray) -> bool:
    """True if no weight is NaN or inf.

    Called from Python, never from inside a fastmath kernel: there LLVM may
    assume finite results and fold the check away.
    """
    for b in range(weights.shape[0]):
        for i in range(weights.shape[1]):
            if not np.isfinite(weights[b, i]):
                return False
    return True


@njit(cache=True, fastmath=True, nogil=True)
def _dot(w: np.ndarray, v: np.ndarray) -> np.float32:
    acc = np.float32(0.0)
    for i in range(v.shape[0]):
        acc += w[i] * v[i]
    return acc


@njit(cache=True, fastmath=True, nogil=True)
def _td_target(
    weights: np.ndarray, reward: np.float32, terminated: bool, v_next: np.ndarray, gamma: np.float32
) -> np.float32:
    """r + gamma max_b w_b . v' (r alone for a terminated transition), any number of actions."""
    if terminated:
        return reward
    best = _dot(weights[0], v_next)
    for b in range(1, weights.shape[0]):
        q = _dot(weights[b], v_next)
        if q > best:
            best = q
    return reward + gamma * best


@njit(cache=True, fastmath=True, nogil=True)
def sequential_update(
    weights: np.ndarray,
    v: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    v_next: np.ndarray,
    terminated: np.ndarray,
    index: np.ndarray,
    alpha: float,
    gamma: float,
) -> None:
    """Eq. (4) for transitions ``index[0], index[1], ...`` in order; in place.

    Check the weights with :func:`all_finite` afterwards.
    """
    n = weights.shape[1]
    alpha32 = np.float32(alpha)
    gamma32 = np.float32(gamma)
    for j in range(index.shape[0]):
        k = index[j]
        vk = v[k]
        target = _td_target(weights, reward[k], terminated[k], v_next[k], gamma32)
        a = action[k]
        wa = weights[a]
        step = alpha32 * (target - _dot(wa, vk))
        for i in range(n):
            wa[i] += step * vk[i]


@njit(cache=True, fastmath=True, nogil=True)
def sequential_update_2(
    weights: np.ndarray,
    v: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    v_next: np.ndarray,
    terminated: np.ndarray,
    index: np.ndarray,
    alpha: float,
    gamma: float,
) -> None:
    """``sequential_update`` for two actions (CartPole): the three dot products of a
    sample in one pass over the nodes, then the rank-1 step."""
    n = weights.shape[1]
    w0 = weights[0]
    w1 = weights[1]
    alpha32 = np.float32(alpha)
    gamma32 = np.float32(gamma)
    for j in range(index.shape[0]):
        k = index[j]
        vk = v[k]
        vn = v_next[k]
        wa = weights[action[k]]
        d0 = np.float32(0.0)
        d1 = np.float32(0.0)
        q = np.float32(0.0)
        for i in range(n):
            x = vn[i]
            d0 += w0[i] * x
            d1 += w1[i] * x
            q += wa[i] * vk[i]
        target = reward[k]
        if not terminated[k]:
            target += gamma32 * max(d0, d1)
        step = alpha32 * (target - q)
        for i in range(n):
            wa[i] += step * vk[i]


@njit(cache=True, fastmath=True, nogil=True)
def sequential_update_3(
    weights: np.ndarray,
    v: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    v_next: np.ndarray,
    terminated: np.ndarray,
    index: np.ndarray,
    alpha: float,
    gamma: float,
) -> None:
    """``sequential_update`` for three actions (MountainCar, Acrobot), fused as for two."""
    n = weights.shape[1]
    w0 = weights[0]
    w1 = weights[1]
    w2 = weights[2]
    alpha32 = np.float32(alpha)
    gamma32 = np.float32(gamma)
    for j in range(index.shape[0]):
        k = index[j]
        vk = v[k]
        vn = v_next[k]
        wa = weights[action[k]]
        d0 = np.float32(0.0)
        d1 = np.float32(0.0)
        d2 = np.float32(0.0)
        q = np.float32(0.0)
        for i in range(n):
            x = vn[i]
            d0 += w0[i] * x
            d1 += w1[i] * x
            d2 += w2[i] * x
            q += wa[i] * vk[i]
        target = reward[k]
        if not terminated[k]:
            target += gamma32 * max(d0, max(d1, d2))
        step = alpha32 * (target - q)
        for i in range(n):
            wa[i] += step * vk[i]


@njit(cache=True, fastmath=True, nogil=True)
def mean_update(
    weights: np.ndarray,
    v: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    v_next: np.ndarray,
    terminated: np.ndarray,
    index: np.ndarray,
    alpha: float,
    gamma: float,
    scratch: np.ndarray,
) -> None:
    """Eq. (4) averaged over the minibatch: every error from the same weights, one step.

    ``scratch`` is a float32 array shaped like ``weights``. Kept for the
    ablation in PAPER_NOTES.md; the paper's procedure is ``sequential_update``.
    """
    n_actions = weights.shape[0]
    n = weights.shape[1]
    scratch[:] = 0.0
    for j in range(index.shape[0]):
        k = index[j]
        vk = v[k]
        target = _td_target(weights, reward[k], terminated[k], v_next[k], np.float32(gamma))
        a = action[k]
        err = target - _dot(weights[a], vk)
        for i in range(n):
            scratch[a, i] += err * vk[i]
    scale = np.float32(alpha / index.shape[0])
    for b in range(n_actions):
        for i in range(n):
            weights[b, i] += scale * scratch[b, i]


def reference_sequential_update(
    weights: np.ndarray,
    v: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    v_next: np.ndarray,
    terminated: np.ndarray,
    index: np.ndarray,
    alpha: float,
    gamma: float,
) -> np.ndarray:
    """Plain float64 numpy version of ``sequential_update`` (for tests), returns new weights."""
    w = weights.astype(np.float64)
    for k in index:
        target = float(reward[k])
        if not terminated[k]:
            target += gamma * float(np.max(w @ v_next[k].astype(np.float64)))
        a = int(action[k])
        w[a] += alpha * (target - w[a] @ v[k].astype(np.float64)) * v[k]
    return w


@njit(cache=True, nogil=True)
def _update_trial(
    weights: np.ndarray,
    v: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    v_next: np.ndarray,
    terminated: np.ndarray,
    index: np.ndarray,
    t: int,
    alpha: float,
    gamma: float,
) -> None:
    """Eq. (4) over trial ``t``'s minibatch with the kernel for its number of actions."""
    n_actions = weights.shape[1]
    if n_actions == 2:
        sequential_update_2(
            weights[t], v[t], action[t], reward[t], v_next[t], terminated[t], index[t],
            alpha, gamma,
        )  # fmt: skip
    elif n_actions == 3:
        sequential_update_3(
            weights[t], v[t], action[t], reward[t], v_next[t], terminated[t], index[t],
            alpha, gamma,
        )  # fmt: skip
    else:
        sequential_update(
            weights[t], v[t], action[t], reward[t], v_next[t], terminated[t], index[t],
            alpha, gamma,
        )  # fmt: skip


@njit(cache=True, nogil=True)
def sequential_update_many(
    weights: np.ndarray,
    v: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    v_next: np.ndarray,
    terminated: np.ndarray,
    index: np.ndarray,
    learners: np.ndarray,
    alpha: float,
    gamma: float,
) -> None:
    """Eq. (4) for several trials in one call (lockstep trials, ``labrl.agent.Readouts``).

    ``weights`` (T, A, N), memories (T, M, N) / (T, M), ``index`` (T, batch);
    only the trials listed in ``learners`` update. Each trial runs the same
    compiled kernel as a single trial does, so results are identical.
    """
    for j in range(learners.shape[0]):
        _update_trial(weights, v, action, reward, v_next, terminated, index, learners[j],
                      alpha, gamma)  # fmt: skip


@njit(cache=True, nogil=True, parallel=True)
def sequential_update_many_parallel(
    weights: np.ndarray,
    v: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    v_next: np.ndarray,
    terminated: np.ndarray,
    index: np.ndarray,
    learners: np.ndarray,
    alpha: float,
    gamma: float,
) -> None:
    """``sequential_update_many`` with the trials spread over numba's threads.

    Trials are independent and each runs whole on one thread with the same
    kernel, so the result is bit for bit that of the serial call. Worth it
    when the trials' memories do not fit in cache: each core then brings its
    own share of memory bandwidth (benchmarks/update_memory.py).
    """
    for j in prange(learners.shape[0]):
        _update_trial(weights, v, action, reward, v_next, terminated, index, learners[j],
                      alpha, gamma)  # fmt: skip
