"""Compiled kernels of the delay model, Eq. (5)-(6) (used by :mod:`sim_backend.dde`).

One call advances B independent reservoirs by one input (N nodes x
``samples_per_node`` steps) in lockstep.

Per step of length dt the band-pass (x, y) is advanced exactly for a forcing
that is linear in time over the step (first-order hold between the forcing at
the step's start and end)::

    z[n+1] = Phi z[n] + G0 F0 + G1 (F1 - F0) + w[n],   z = (x, y)
    mean of x over the step = q . (x, y, F0, F1 - F0) + w_q[n]

with ``F = beta cos^2(kappa x(t - tau) + phase)`` at both ends of the step.
Both ends use the *delayed* x, which is already in the history because the
delay is at least one step; the input phase is constant over the step because
a node interval is a whole number of steps. ``(w, w_q)`` is the exact
integral of the white noise over the step, Gaussian with covariance
``L L^T`` (L lower triangular, 3x3).

Because the delay is at least one chunk of steps long, the forcing of a whole
chunk is known before the chunk starts: it is computed in one vectorised pass
(over the steps for B = 1, over the reservoirs for B > 1), then the
recurrence runs over the chunk.

The history of x is a ring buffer of ``di + 3`` samples per reservoir, where
``di = floor(delay / dt)``; x at a non-integer delay is interpolated linearly
between its two neighbouring samples.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# cos(r) for |r| <= pi/2 as a polynomial in r^2 of degree 8 (least squares on
# Chebyshev nodes, constant term fixed at 1): max error 9e-16 against libm, so
# cos^2 is as accurate as np.cos(r)**2. No calls and no branches, so the
# loops vectorise (numba has no SVML here).
_C0, _C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8 = (
    1.0,
    -0.5000000000000007,
    0.04166666666667264,
    -0.0013888888889208497,
    2.4801587362860144e-05,
    -2.755732445971328e-07,
    2.087696033177871e-09,
    -1.1472896969520652e-11,
    4.710075779937336e-14,
)
_INV_PI = 1.0 / math.pi
_QUARTER_PI = math.pi / 4
# pi split in two (Cody-Waite): _PI_A has 33 significant bits, so k * _PI_A is
# exact for |k| < 2**20 and a - k pi keeps full precision for any |a| < 3e6.
_PI_A = 3.1415926534682512
_PI_B = 1.2154201013012384e-10

# Fused multiply-add only: no reassociation, so the range reduction and the
# order of the step's sums stay as written (and B = 1 and B > 1 agree bit for bit).
_FASTMATH = {"contract", "nnan", "ninf", "nsz"}

#: Layout of the ``coef`` vector passed to :func:`advance`.
COEF_NAMES = (
    "phi00",
    "phi01",
    "phi10",
    "phi11",
    "g0x",
    "g0y",
    "g1x",
    "g1y",
    "q_x",
    "q_y",
    "q_f",
    "q_g",
    "l00",
    "l10",
    "l11",
    "l20",
    "l21",
    "l22",
    "kappa",
    "beta",
    "frac",
    "phi0",
)


@njit(cache=True, inline="always")
def cos2(a: float) -> float:
    """cos^2(a), the MZM transmission of Eq. (5), for any real a (period pi)."""
    k = np.floor(a * _INV_PI + 0.5)
    r = (a - k * _PI_A) - k * _PI_B
    # Estrin's scheme: a shallow dependency tree (the steps' cos^2 overlap in the CPU).
    r2 = r * r
    r4 = r2 * r2
    r8 = r4 * r4
    lo = (_C0 + _C1 * r2) + r4 * (_C2 + _C3 * r2)
    hi = (_C4 + _C5 * r2) + r4 * (_C6 + _C7 * r2)
    c = lo + r8 * (hi + r8 * _C8)
    return c * c


@njit(cache=True)
def cos2_array(a: np.ndarray) -> np.ndarray:
    """Element-wise :func:`cos2` (for tests against ``np.cos``)."""
    out = np.empty_like(a)
    for i in range(a.size):
        out.flat[i] = cos2(a.flat[i])
    return out


@njit(cache=True, fastmath=_FASTMATH)
def advance(
    hist: np.ndarray,
    pos: int,
    y: np.ndarray,
    u: np.ndarray,
    spn: int,
    di: int,
    coef: np.ndarray,
    noise: np.ndarray,
    mean: bool,
    out: np.ndarray,
) -> int:
    """Advance B reservoirs by one input; write node states to ``out``.

    The input's steps are taken in chunks of at most ``di`` steps: over such a
    chunk every delayed x is already in the history, so the forcing of the
    whole chunk is computed first (pass 1, vectorised), then the band-pass
    recurrence runs over it (pass 2).

    Args:
        hist: ring buffer of x, shape ``(H, B)`` with ``H >= di + 3``;
            ``hist[pos]`` is x now. Updated in place.
        pos: ring index of x now.
        y: high-pass state of Eq. (6), shape ``(B,)``; updated in place.
        u: masked input per node (Eq. 1-2, held for theta), shape ``(N, B)``;
            the MZM phase is ``(pi/4) u + phi0``.
        spn: integration steps per node interval.
        di: whole steps in the delay, ``floor(tau / dt) >= 1``.
        coef: step coefficients, laid out as :data:`COEF_NAMES`.
        noise: standard normals, shape ``(N * spn, 3, B)``, or shape ``(0, ...)``
            for no noise.
        mean: node state = mean of x over the node (exact for the step's
            forcing) if True, else x at the node's end.
        out: node states, shape ``(N, B)``; written.

    Returns:
        The ring index of x after the input.
    """
    kappa, beta, frac, phi0 = coef[18], coef[19], coef[20], coef[21]
    w_near = 1.0 - frac
    n_nodes, n_res = u.shape
    phase = np.empty((n_nodes, n_res))
    for i in range(n_nodes):
        for b in range(n_res):
            phase[i, b] = _QUARTER_PI * u[i, b] + phi0
    n_steps = n_nodes * spn
    size = hist.shape[0]
    # Chunks of at most di steps (the delayed x is known), and short enough
    # that the chunk's buffers stay in cache for large B.
    chunk = min(di, n_steps, max(16, 4096 // n_res))
    xd_buf = np.empty((chunk + 2, n_res))  # x one delay (+1 step) back, oldest first
    f_end = np.empty((chunk, n_res))  # forcing at each step's end
    p_step = np.empty(chunk if n_res == 1 else 0)  # input phase per step (B = 1)
    # Per-reservoir state in one array (x, y, F at the step's start, node sum),
    # so that pass 2's loop over reservoirs needs few alias checks to vectorise.
    st = np.empty((4, n_res))
    for b in range(n_res):
        st[0, b] = hist[pos, b]
        st[1, b] = y[b]

    done = 0
    node = 0  # node of the next step
    j = 0  # step within that node
    while done < n_steps:
        c = min(chunk, n_steps - done)
        # Delayed x for this chunk: ring indices pos - di - 1 ... pos - di + c.
        start = (pos - di - 1) % size
        first = min(c + 2, size - start)
        xd_buf[:first] = hist[start : start + first]
        if first < c + 2:
            xd_buf[first : c + 2] = hist[: c + 2 - first]
        # Pass 1: F at each step's end, vectorised over the steps (B = 1)
        # or over the reservoirs (B > 1).
        if n_res == 1:
            i, s = node, j
            for k in range(c):
                p_step[k] = phase[i, 0]
                s += 1
                if s == spn:
                    s = 0
                    i += 1
            _forcing1(xd_buf[:, 0], f_end[:, 0], p_step, c, w_near, frac, kappa, beta)
        else:
            _forcing(xd_buf, f_end, phase, c, node, j, spn, w_near, frac, kappa, beta)
        # Pass 2: the exact band-pass step.
        if n_res == 1:
            pos, node, j = _recur1(
                hist, pos, st, xd_buf, f_end, phase, c, done, node, j, spn, coef, noise, mean, out
            )
        else:
            pos, node, j = _recur(
                hist, pos, st, xd_buf, f_end, phase, c, done, node, j, spn, coef, noise, mean, out
            )
        done += c
    for b in range(n_res):
        y[b] = st[1, b]
    return pos


@njit(cache=True, fastmath=_FASTMATH, inline="always")
def _forcing1(xd, f_end, p_step, c, w_near, frac, kappa, beta):
    """Pass 1 for B = 1: F at each step's end, vectorised over the steps."""
    for k in range(c):
        f_end[k] = beta * cos2(kappa * (w_near * xd[k + 2] + frac * xd[k + 1]) + p_step[k])


@njit(cache=True, fastmath=_FASTMATH, inline="always")
def _forcing(xd, f_end, phase, c, node, j, spn, w_near, frac, kappa, beta):
    """Pass 1 for B > 1: F at each step's end, vectorised over the reservoirs."""
    n_res = phase.shape[1]
    for k in range(c):
        for b in range(n_res):
            f_end[k, b] = beta * cos2(
                kappa * (w_near * xd[k + 2, b] + frac * xd[k + 1, b]) + phase[node, b]
            )
        j += 1
        if j == spn:
            j = 0
            node += 1


@njit(cache=True, fastmath=_FASTMATH, inline="always")
def _recur(hist, pos, st, xd_buf, f_end, phase, c, done, node, j, spn, coef, noise, mean, out):
    """Pass 2 over one chunk of ``c`` steps, B reservoirs (vectorised over them)."""
    p00, p01, p10, p11 = coef[0], coef[1], coef[2], coef[3]
    g0x, g0y, g1x, g1y = coef[4], coef[5], coef[6], coef[7]
    qx, qy, qf, qg = coef[8], coef[9], coef[10], coef[11]
    l00, l10, l11, l20, l21, l22 = coef[12], coef[13], coef[14], coef[15], coef[16], coef[17]
    kappa, beta, frac = coef[18], coef[19], coef[20]
    w_near = 1.0 - frac
    n_res = st.shape[1]
    size = hist.shape[0]
    noisy = noise.shape[0] > 0
    inv_spn = 1.0 / spn
    for k in range(c):
        if j == 0:  # a node starts: F at its start uses the new phase
            for b in range(n_res):
                xd = w_near * xd_buf[k + 1, b] + frac * xd_buf[k, b]
                st[2, b] = beta * cos2(kappa * xd + phase[node, b])
                st[3, b] = 0.0
        pos_next = pos + 1
        if pos_next == size:
            pos_next = 0
        if noisy:
            step = done + k
            for b in range(n_res):
                f0 = st[2, b]
                df = f_end[k, b] - f0
                x = st[0, b]
                yy = st[1, b]
                e0 = noise[step, 0, b]
                e1 = noise[step, 1, b]
                # Terms that do not depend on x or y first: short dependency chain.
                xn = p00 * x + (p01 * yy + ((g0x * f0 + g1x * df) + l00 * e0))
                yn = p11 * yy + (p10 * x + ((g0y * f0 + g1y * df) + (l10 * e0 + l11 * e1)))
                xm = qx * x + (qy * yy + ((qf * f0 + qg * df) + (l20 * e0 + l21 * e1)))
                hist[pos_next, b] = xn
                st[0, b] = xn
                st[1, b] = yn
                st[2, b] = f_end[k, b]
                st[3, b] += xm + l22 * noise[step, 2, b]
        else:
            for b in range(n_res):
                f0 = st[2, b]
                df = f_end[k, b] - f0
                x = st[0, b]
                yy = st[1, b]
                xn = p00 * x + (p01 * yy + (g0x * f0 + g1x * df))
                yn = p11 * yy + (p10 * x + (g0y * f0 + g1y * df))
                xm = qx * x + (qy * yy + (qf * f0 + qg * df))
                hist[pos_next, b] = xn
                st[0, b] = xn
                st[1, b] = yn
                st[2, b] = f_end[k, b]
                st[3, b] += xm
        pos = pos_next
        j += 1
        if j == spn:  # the node ends: its state
            if mean:
                for b in range(n_res):
                    out[node, b] = st[3, b] * inv_spn
            else:
                for b in range(n_res):
                    out[node, b] = st[0, b]
            j = 0
            node += 1
    return pos, node, j


@njit(cache=True, fastmath=_FASTMATH, inline="always")
def _recur1(hist, pos, st, xd_buf, f_end, phase, c, done, node, j, spn, coef, noise, mean, out):
    """:func:`_recur` for B = 1, with the state in registers (same arithmetic, same bits)."""
    p00, p01, p10, p11 = coef[0], coef[1], coef[2], coef[3]
    g0x, g0y, g1x, g1y = coef[4], coef[5], coef[6], coef[7]
    qx, qy, qf, qg = coef[8], coef[9], coef[10], coef[11]
    l00, l10, l11, l20, l21, l22 = coef[12], coef[13], coef[14], coef[15], coef[16], coef[17]
    kappa, beta, frac = coef[18], coef[19], coef[20]
    w_near = 1.0 - frac
    size = hist.shape[0]
    noisy = noise.shape[0] > 0
    inv_spn = 1.0 / spn
    x, yy, f0, a = st[0, 0], st[1, 0], st[2, 0], st[3, 0]
    for k in range(c):
        if j == 0:
            xd = w_near * xd_buf[k + 1, 0] + frac * xd_buf[k, 0]
            f0 = beta * cos2(kappa * xd + phase[node, 0])
            a = 0.0
        pos_next = pos + 1
        if pos_next == size:
            pos_next = 0
        df = f_end[k, 0] - f0
        if noisy:
            step = done + k
            e0 = noise[step, 0, 0]
            e1 = noise[step, 1, 0]
            xn = p00 * x + (p01 * yy + ((g0x * f0 + g1x * df) + l00 * e0))
            yn = p11 * yy + (p10 * x + ((g0y * f0 + g1y * df) + (l10 * e0 + l11 * e1)))
            xm = qx * x + (qy * yy + ((qf * f0 + qg * df) + (l20 * e0 + l21 * e1)))
            a += xm + l22 * noise[step, 2, 0]
        else:
            xn = p00 * x + (p01 * yy + (g0x * f0 + g1x * df))
            yn = p11 * yy + (p10 * x + (g0y * f0 + g1y * df))
            a += qx * x + (qy * yy + (qf * f0 + qg * df))
        x = xn
        yy = yn
        hist[pos_next, 0] = x
        f0 = f_end[k, 0]
        pos = pos_next
        j += 1
        if j == spn:
            out[node, 0] = a * inv_spn if mean else x
            j = 0
            node += 1
    st[0, 0], st[1, 0], st[2, 0], st[3, 0] = x, yy, f0, a
    return pos, node, j
