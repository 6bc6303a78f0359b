"""Compiled Eq. (4) over a minibatch: the training hot path.

Eq. (4), applied to each sampled transition in turn with the weights as
they stand (not averaged over the minibatch: PAPER_NOTES.md measured that
the averaged step does not learn):

    w_a += alpha [r + gamma max_b w_b . v' - w_a . v] v,   a = a_j

Terminated transitions do not bootstrap (the max term is dropped).
:func:`general_update` adds node features, a target or Double-Q max term
and a normalised step (NLMS). The kernels read a replay memory as
:mod:`labrl.replay` stores it, the tuple ``memory = (nodes, levels,
v_index, next_index, action, reward, terminated)``: transition k's v is
row ``v_index[k]`` of ``nodes`` and v' row ``next_index[k]``, float32 rows
read in place or codes decoded exactly: one multiply-add per value where
the levels are affine in float32, inside the loops of the 2- and 3-action
kernels (:func:`node_value`) or into a scratch row (:func:`node_row`),
else through the table ``levels`` into a scratch row; so both storages give
the same float32 operands and the same results bit for bit. The inner loops are contiguous
float32 loops that numba vectorises; nothing is allocated per call.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange, types
from numba.extending import overload

from labrl.features import apply_features

#: ``max_from`` codes: where the max term of Eq. (4) takes its weights.
MAX_FROM = {"live": 0, "target": 1, "double": 2}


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


def node_row(nodes: np.ndarray, levels: np.ndarray, slot: int, out: np.ndarray) -> np.ndarray:
    """Row ``slot`` of ``nodes`` (S, N) as float32: the row itself, or its codes decoded
    into ``out[:N]``, exactly: ``levels`` (1, 2) ``[[low, step]]`` gives code c as
    float32(c) * step + low (exact for those levels, :func:`labrl.replay.affine_levels`),
    ``levels`` (L,) is the table of values."""
    if nodes.dtype == np.float32:
        return nodes[slot]
    n = nodes.shape[1]
    if levels.ndim == 2:
        out[:n] = nodes[slot].astype(np.float32) * levels[0, 1] + levels[0, 0]
    else:
        out[:n] = levels[nodes[slot]]
    return out[:n]


@overload(node_row, jit_options={"nogil": True})
def _node_row_compiled(nodes, levels, slot, out):  # noqa: ANN001, ANN202 - numba types
    if nodes.dtype == types.float32:
        return lambda nodes, levels, slot, out: nodes[slot]

    if levels.ndim == 2:

        def decode_affine(nodes, levels, slot, out):  # noqa: ANN001, ANN202
            row = nodes[slot]
            n = row.shape[0]
            low = levels[0, 0]
            step = levels[0, 1]
            for i in range(n):
                out[i] = np.float32(row[i]) * step + low
            return out[:n]

        return decode_affine

    def decode(nodes, levels, slot, out):  # noqa: ANN001, ANN202
        row = nodes[slot]
        n = row.shape[0]
        for i in range(n):
            out[i] = levels[row[i]]
        return out[:n]

    return decode


def node_value(row: np.ndarray, levels: np.ndarray, i: int) -> np.float32:
    """Value ``i`` of a stored node row as float32, decoded as :func:`node_row` does."""
    if row.dtype == np.float32:
        return row[i]
    if levels.ndim == 2:
        return np.float32(row[i]) * levels[0, 1] + levels[0, 0]
    return levels[row[i]]


@overload(node_value, jit_options={"nogil": True}, inline="always")
def _node_value_compiled(row, levels, i):  # noqa: ANN001, ANN202 - numba types
    if row.dtype == types.float32:
        return lambda row, levels, i: row[i]
    if levels.ndim == 2:
        return lambda row, levels, i: np.float32(row[i]) * levels[0, 1] + levels[0, 0]
    return lambda row, levels, i: levels[row[i]]


def loop_row(nodes: np.ndarray, levels: np.ndarray, slot: int, out: np.ndarray) -> np.ndarray:
    """Row ``slot`` for :func:`node_value` in a loop: as stored if float32 or codes with
    affine ``levels`` (decoded in the loop), else decoded by :func:`node_row` into ``out``."""
    if nodes.dtype == np.float32 or levels.ndim == 2:
        return nodes[slot]
    return node_row(nodes, levels, slot, out)


@overload(loop_row, jit_options={"nogil": True}, inline="always")
def _loop_row_compiled(nodes, levels, slot, out):  # noqa: ANN001, ANN202 - numba types
    if nodes.dtype == types.float32 or levels.ndim == 2:
        return lambda nodes, levels, slot, out: nodes[slot]
    return lambda nodes, levels, slot, out: node_row(nodes, levels, slot, out)


@njit(cache=True, fastmath=True, nogil=True)
def _dot(w: np.ndarray, v: np.ndarray) -> np.float32:
    acc = np.float32(0.0)
    for i in range(v.shape[0]):
        acc += w[i] * v[i]
    return acc


@njit(cache=True, fastmath=True, nogil=True)
def _td_target_row(
    weights: np.ndarray, memory: tuple, k: int, gamma32: np.float32, row: np.ndarray
) -> np.float32:
    """r + gamma max_b w_b . v' of stored transition ``k`` (r alone if it terminated), any
    number of actions; ``row`` is scratch for the decoded v'."""
    nodes, levels, _, next_index, _, reward, terminated = memory
    if terminated[k]:
        return reward[k]
    vn = node_row(nodes, levels, next_index[k], row)
    best = _dot(weights[0], vn)
    for b in range(1, weights.shape[0]):
        q = _dot(weights[b], vn)
        if q > best:
            best = q
    return reward[k] + gamma32 * best


@njit(cache=True, fastmath=True, nogil=True)
def sequential_update(
    weights: np.ndarray, memory: tuple, index: np.ndarray, alpha: float, gamma: float,
    scratch: np.ndarray,
) -> None:  # fmt: skip
    """Eq. (4) for transitions ``index[0], index[1], ...`` in order, any number of
    actions; in place. ``scratch`` (2, N) float32 (decoded rows).

    Check the weights with :func:`all_finite` afterwards.
    """
    nodes, levels, v_index, _, action, _, _ = memory
    n = weights.shape[1]
    alpha32 = np.float32(alpha)
    gamma32 = np.float32(gamma)
    for j in range(index.shape[0]):
        k = index[j]
        target = _td_target_row(weights, memory, k, gamma32, scratch[1])
        vk = node_row(nodes, levels, v_index[k], scratch[0])
        a = action[k]
        wa = weights[a]
        step = alpha32 * (target - _dot(wa, vk))
        for i in range(n):
            wa[i] += step * vk[i]


@njit(cache=True, fastmath=True, nogil=True)
def sequential_update_2(
    weights: np.ndarray, memory: tuple, index: np.ndarray, alpha: float, gamma: float,
    scratch: np.ndarray,
) -> None:  # fmt: skip
    """``sequential_update`` for two actions (CartPole): the three dot products of a
    sample in one pass over the nodes, then the rank-1 step; codes with affine
    levels are decoded in those loops (:func:`node_value`), others into
    ``scratch`` (2, N)."""
    nodes, levels, v_index, next_index, action, reward, terminated = memory
    n = weights.shape[1]
    w0 = weights[0]
    w1 = weights[1]
    alpha32 = np.float32(alpha)
    gamma32 = np.float32(gamma)
    for j in range(index.shape[0]):
        k = index[j]
        vk = loop_row(nodes, levels, v_index[k], scratch[0])
        vn = loop_row(nodes, levels, next_index[k], scratch[1])
        wa = weights[action[k]]
        d0 = np.float32(0.0)
        d1 = np.float32(0.0)
        q = np.float32(0.0)
        for i in range(n):
            x = node_value(vn, levels, i)
            d0 += w0[i] * x
            d1 += w1[i] * x
            q += wa[i] * node_value(vk, levels, i)
        target = reward[k]
        if not terminated[k]:
            target += gamma32 * max(d0, d1)
        step = alpha32 * (target - q)
        for i in range(n):
            wa[i] += step * node_value(vk, levels, i)


@njit(cache=True, fastmath=True, nogil=True)
def sequential_update_3(
    weights: np.ndarray, memory: tuple, index: np.ndarray, alpha: float, gamma: float,
    scratch: np.ndarray,
) -> None:  # fmt: skip
    """``sequential_update`` for three actions (MountainCar, Acrobot), fused and decoding
    as for two."""
    nodes, levels, v_index, next_index, action, reward, terminated = memory
    n = weights.shape[1]
    w0 = weights[0]
    w1 = weights[1]
    w2 = weights[2]
    alpha32 = np.float32(alpha)
    gamma32 = np.float32(gamma)
    for j in range(index.shape[0]):
        k = index[j]
        vk = loop_row(nodes, levels, v_index[k], scratch[0])
        vn = loop_row(nodes, levels, next_index[k], scratch[1])
        wa = weights[action[k]]
        d0 = np.float32(0.0)
        d1 = np.float32(0.0)
        d2 = np.float32(0.0)
        q = np.float32(0.0)
        for i in range(n):
            x = node_value(vn, levels, i)
            d0 += w0[i] * x
            d1 += w1[i] * x
            d2 += w2[i] * x
            q += wa[i] * node_value(vk, levels, i)
        target = reward[k]
        if not terminated[k]:
            target += gamma32 * max(d0, max(d1, d2))
        step = alpha32 * (target - q)
        for i in range(n):
            wa[i] += step * node_value(vk, levels, i)


@njit(cache=True, fastmath=True, nogil=True)
def mean_update(
    weights: np.ndarray, memory: tuple, index: np.ndarray, alpha: float, gamma: float,
    scratch: np.ndarray, accum: np.ndarray,
) -> None:  # fmt: skip
    """Eq. (4) averaged over the minibatch: every error from the same weights, one step.

    ``accum`` is a float32 array shaped like ``weights``. Kept for the
    ablation in PAPER_NOTES.md; the paper's procedure is ``sequential_update``.
    """
    nodes, levels, v_index, _, action, _, _ = memory
    n_actions = weights.shape[0]
    n = weights.shape[1]
    gamma32 = np.float32(gamma)
    accum[:] = 0.0
    for j in range(index.shape[0]):
        k = index[j]
        target = _td_target_row(weights, memory, k, gamma32, scratch[1])
        vk = node_row(nodes, levels, v_index[k], scratch[0])
        a = action[k]
        err = target - _dot(weights[a], vk)
        for i in range(n):
            accum[a, i] += err * vk[i]
    scale = np.float32(alpha / index.shape[0])
    for b in range(n_actions):
        for i in range(n):
            weights[b, i] += scale * accum[b, i]


@njit(cache=True, fastmath=True, nogil=True)
def general_update(
    weights: np.ndarray, target_weights: np.ndarray, memory: tuple, index: np.ndarray,
    alpha: float, gamma: float, center: np.ndarray, scale: np.ndarray, bias: bool,
    max_from: int, nlms: bool, nlms_eps: float, x: np.ndarray, x_next: np.ndarray,
) -> None:  # fmt: skip
    """Eq. (4) with features, a target readout or Double Q, and an optional NLMS step; in place.

    With x = (v - c) * s (+ a constant 1 with ``bias``, :mod:`labrl.features`),
    for each sampled transition in turn::

        delta = r + gamma M(x') - w_a . x
        w_a  += alpha_eff delta x

    ``max_from`` 0 (live): M = max_b w_b . x' (Eq. (4)); 1 (target):
    M = max_b w~_b . x' with the target weights w~; 2 (double):
    M = w~_{b*} . x', b* = argmax_b w_b . x' (Double Q). alpha_eff = alpha,
    or with ``nlms`` alpha / (nlms_eps + ||x||^2). Terminated transitions do
    not bootstrap. ``x``, ``x_next``: (F,) float32 scratch, F = N + bias.
    """
    nodes, levels, v_index, next_index, action, reward, terminated = memory
    n_actions = weights.shape[0]
    n_feat = weights.shape[1]
    alpha32 = np.float32(alpha)
    gamma32 = np.float32(gamma)
    eps32 = np.float32(nlms_eps)
    for j in range(index.shape[0]):
        k = index[j]
        target = reward[k]
        if not terminated[k]:
            apply_features(node_row(nodes, levels, next_index[k], x_next), center, scale, bias,
                           x_next)  # fmt: skip
            best_b = 0
            best = _dot(weights[0], x_next)
            for b in range(1, n_actions):
                q = _dot(weights[b], x_next)
                if q > best:
                    best, best_b = q, b
            if max_from == 1:
                best = _dot(target_weights[0], x_next)
                for b in range(1, n_actions):
                    q = _dot(target_weights[b], x_next)
                    if q > best:
                        best = q
            elif max_from == 2:
                best = _dot(target_weights[best_b], x_next)
            target += gamma32 * best
        apply_features(node_row(nodes, levels, v_index[k], x), center, scale, bias, x)
        wa = weights[action[k]]
        step = alpha32 * (target - _dot(wa, x))
        if nlms:
            step = step / (eps32 + _dot(x, x))
        for i in range(n_feat):
            wa[i] += step * x[i]


@njit(cache=True, nogil=True)
def _trial_memory(memory: tuple, t: int) -> tuple:
    """Trial ``t``'s rows of a bank's stacked memory (``levels`` is shared)."""
    nodes, levels, v_index, next_index, action, reward, terminated = memory
    return (nodes[t], levels, v_index[t], next_index[t], action[t], reward[t], terminated[t])


@njit(cache=True, nogil=True)
def touch_minibatch(memory: tuple, index: np.ndarray) -> np.float32:
    """Load one value of each 64-byte line of the minibatch's rows, v and v' of every
    sampled transition, and return their sum (so the loads are kept).

    Eq. (4) is sequential: the kernel reaches sample j+1's rows only after sample
    j's step, so rows that are not in the caches (lockstep trials' memories, tens
    of MB) arrive one at a time, each a main-memory latency. These loads are
    independent of each other, so the CPU has many of them in flight; the kernel
    then finds the rows in L2 (a minibatch: 0.3 MB of uint8 codes, 0.6 MB of
    uint16). The weights do not depend on it.
    """
    nodes, _, v_index, next_index, _, _, _ = memory
    n = nodes.shape[1]
    line = max(1, 64 // nodes.itemsize)
    acc = np.float32(0.0)
    for j in range(index.shape[0]):
        k = index[j]
        for row in (nodes[v_index[k]], nodes[next_index[k]]):
            for i in range(0, n, line):
                acc += np.float32(row[i])
            acc += np.float32(row[n - 1])
    return acc


@njit(cache=True, nogil=True)
def _update_trial(
    weights: np.ndarray, memory: tuple, index: np.ndarray, t: int, alpha: float, gamma: float,
    opts: tuple, touch: bool,
) -> np.float32:  # fmt: skip
    """Trial ``t``'s minibatch: Eq. (4) with the fused kernel for its number of actions
    (``plain``), or with the options of :func:`options` through :func:`general_update`;
    after :func:`touch_minibatch` if ``touch`` (returns its sum, else 0)."""
    (plain, target_weights, updates, target_every, center, scale, bias, max_from, nlms,
     nlms_eps, scratch) = opts  # fmt: skip
    if max_from != 0 and updates[t] % target_every == 0:
        target_weights[t][:] = weights[t]  # refresh w~ before minibatches 0, K, 2K, ...
    updates[t] += 1
    if alpha == 0.0:  # a step schedule that has stopped: the weights cannot move
        return np.float32(0.0)
    mem = _trial_memory(memory, t)
    touched = touch_minibatch(mem, index[t]) if touch else np.float32(0.0)
    if not plain:
        general_update(weights[t], target_weights[t], mem, index[t], alpha, gamma, center[t],
                       scale[t], bias, max_from, nlms, nlms_eps, scratch[t, 0],
                       scratch[t, 1])  # fmt: skip
        return touched
    n_actions = weights.shape[1]
    if n_actions == 2:
        sequential_update_2(weights[t], mem, index[t], alpha, gamma, scratch[t])
    elif n_actions == 3:
        sequential_update_3(weights[t], mem, index[t], alpha, gamma, scratch[t])
    else:
        sequential_update(weights[t], mem, index[t], alpha, gamma, scratch[t])
    return touched


@njit(cache=True, nogil=True)
def sequential_update_many(
    weights: np.ndarray, memory: tuple, index: np.ndarray, learners: np.ndarray, alpha: float,
    gamma: float, opts: tuple, touch: bool = False,
) -> np.float32:  # fmt: skip
    """Eq. (4) for several trials in one call (lockstep trials, ``labrl.agent.Readouts``).

    ``weights`` (T, A, F); ``memory`` a :class:`~labrl.replay.ReplayBank`'s
    stacked arrays (``nodes`` (T, S, N), indices and fields (T, M), ``levels``
    shared); ``index`` (T, batch); only the trials listed in ``learners``
    update. ``opts`` (:func:`options`) holds the per-trial target weights
    (T, A, F), minibatch counters (T,), feature arrays (T, N) and scratch,
    and the learner's settings. With the paper's settings (``plain``) each
    trial runs the fused Eq. (4) kernel for its number of actions; otherwise
    :func:`general_update`. Each trial runs the kernel a single trial runs,
    so results are identical. ``touch``: each trial's rows are first loaded
    by :func:`touch_minibatch` (the same weights; faster where the memories
    are out of cache, ``labrl.update_choice.FasterUpdate`` measures it); returns the
    touched sum.
    """
    touched = np.float32(0.0)
    for j in range(learners.shape[0]):
        touched += _update_trial(weights, memory, index, learners[j], alpha, gamma, opts, touch)
    return touched


@njit(cache=True, nogil=True, parallel=True)
def sequential_update_many_parallel(
    weights: np.ndarray, memory: tuple, index: np.ndarray, learners: np.ndarray, alpha: float,
    gamma: float, opts: tuple, touch: bool = False,
) -> np.float32:  # fmt: skip
    """``sequential_update_many`` with the trials spread over numba's threads.

    Trials are independent and each runs whole on one thread with the same
    kernel, so the result is bit for bit that of the serial call. Worth it
    when the trials' memories do not fit in cache: each core then brings its
    own share of memory bandwidth (benchmarks/update_memory.py).
    """
    touched = np.float32(0.0)
    for j in prange(learners.shape[0]):
        touched += _update_trial(weights, memory, index, learners[j], alpha, gamma, opts, touch)
    return touched


def options(
    weights: np.ndarray,
    target_weights: np.ndarray | None = None,
    updates: np.ndarray | None = None,
    target_every: int = 1,
    center: np.ndarray | None = None,
    scale: np.ndarray | None = None,
    bias: bool = False,
    max_from: str = "live",
    nlms: bool = False,
    nlms_eps: float = 1.0,
) -> tuple:
    """The ``opts`` tuple of :func:`sequential_update_many` for weights (T, A, F).

    ``plain`` (the fused Eq. (4) kernels) when c, s are None, no bias, the
    live max and no NLMS; a caller passing c = 0 and s = 1 for the paper's
    readout may set it in the tuple's first place (the same result).

    ``center``/``scale`` (T, N) float32 (None: 0 and 1); ``target_weights``
    (T, A, F) float32 and ``updates`` (T,) int64 are updated in place (None:
    allocated here, fine for the live max).
    """
    n_trials, _, n_feat = weights.shape
    n_nodes = n_feat - int(bias)
    plain = center is None and scale is None and not bias and max_from == "live" and not nlms
    if max_from not in MAX_FROM:
        raise ValueError(f"max_from must be one of {sorted(MAX_FROM)}, got {max_from!r}")
    if target_weights is None:
        target_weights = np.zeros(weights.shape if max_from != "live" else (n_trials, 1, 1),
                                  np.float32)  # fmt: skip
    if updates is None:
        updates = np.zeros(n_trials, np.int64)
    if center is None:
        center = np.zeros((n_trials, n_nodes), np.float32)
    if scale is None:
        scale = np.ones((n_trials, n_nodes), np.float32)
    if target_every < 1:
        raise ValueError(f"target_every must be >= 1, got {target_every}")
    scratch = np.zeros((n_trials, 2, n_feat), np.float32)  # decoded rows, features
    return (plain, target_weights, updates, int(target_every), center, scale, bool(bias),
            MAX_FROM[max_from], bool(nlms), float(nlms_eps), scratch)  # fmt: skip
