"""Compiled kernels of the delay model, Eq. (5)-(6) (used by :mod:`sim_backend.dde`).

One call advances B independent reservoirs by one input (N nodes x
``samples_per_node`` steps) in lockstep: the outer loop runs over time, the
inner loop over the B reservoirs, so B > 1 vectorises across reservoirs.

Per step of length dt the band-pass (x, y) is advanced exactly for a forcing
that is linear in time over the step (first-order hold between the forcing at
the step's start and end)::

    z[n+1] = Phi z[n] + G0 F0 + G1 (F1 - F0) + w[n],   z = (x, y)

with ``F = beta cos^2(kappa x(t - tau) + phase)`` at both ends of the step.
Both ends use the *delayed* x, which is already in the history because the
delay is at least one step; the input phase is constant over the step because
a node interval is a whole number of steps. ``w[n]`` is the exact integral of
the white noise over the step, Gaussian with covariance ``L L^T``.

The history of x is a ring buffer of ``di + 3`` samples per reservoir, where
``di = floor(delay / dt)``; x at a non-integer delay is interpolated linearly
between its two neighbouring samples.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# cos(r) for |r| <= pi/2 by its Taylor series to r^22: the next term is below
# 2e-17, so cos^2 is as accurate as libm's; the polynomial has no calls and no
# branches, so the loop over reservoirs vectorises (no SVML here).
_COS_COEFFS = tuple((-1.0) ** k / math.factorial(2 * k) for k in range(12))
(_C0, _C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9, _C10, _C11) = _COS_COEFFS
_INV_PI = 1.0 / math.pi
# pi split in two so that a - k pi is exact for the small k met here (Cody-Waite).
_PI_A = 3.141592653589793116
_PI_B = 1.2246467991473532e-16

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
    "l00",
    "l10",
    "l11",
    "kappa",
    "beta",
    "frac",
)


@njit(cache=True, inline="always")
def cos2(a: float) -> float:
    """cos^2(a), the MZM transmission of Eq. (5), for any real a (period pi)."""
    k = math.floor(a * _INV_PI + 0.5)
    r = (a - k * _PI_A) - k * _PI_B
    # Estrin's scheme: a shallow dependency tree (the steps' cos^2 overlap in the CPU).
    r2 = r * r
    r4 = r2 * r2
    r8 = r4 * r4
    lo = (_C0 + _C1 * r2) + r4 * (_C2 + _C3 * r2)
    mid = (_C4 + _C5 * r2) + r4 * (_C6 + _C7 * r2)
    hi = (_C8 + _C9 * r2) + r4 * (_C10 + _C11 * r2)
    c = lo + r8 * (mid + r8 * hi)
    return c * c


@njit(cache=True)
def cos2_array(a: np.ndarray) -> np.ndarray:
    """Element-wise :func:`cos2` (for tests against ``np.cos``)."""
    out = np.empty_like(a)
    for i in range(a.size):
        out.flat[i] = cos2(a.flat[i])
    return out


@njit(cache=True)
def advance(
    hist: np.ndarray,
    pos: int,
    y: np.ndarray,
    phase: np.ndarray,
    spn: int,
    di: int,
    coef: np.ndarray,
    noise: np.ndarray,
    mean: bool,
    out: np.ndarray,
) -> int:
    """Advance B reservoirs by one input; write node states to ``out``.

    Args:
        hist: ring buffer of x, shape ``(H, B)`` with ``H >= di + 3``;
            ``hist[pos]`` is x now. Updated in place.
        pos: ring index of x now.
        y: high-pass state of Eq. (6), shape ``(B,)``; updated in place.
        phase: MZM input phase ``(pi/4) u + phi0`` per node, shape ``(N, B)``.
        spn: integration steps per node interval.
        di: whole steps in the delay, ``floor(tau / dt) >= 1``.
        coef: step coefficients, laid out as :data:`COEF_NAMES`.
        noise: standard normals, shape ``(N * spn, 2, B)``, or ``(0, 2, B)``
            for no noise.
        mean: node state = mean of x over the node (trapezoid over its
            steps) if True, else x at the node's end.
        out: node states, shape ``(N, B)``; written.

    Returns:
        The ring index of x after the input.
    """
    p00, p01, p10, p11 = coef[0], coef[1], coef[2], coef[3]
    g0x, g0y, g1x, g1y = coef[4], coef[5], coef[6], coef[7]
    l00, l10, l11 = coef[8], coef[9], coef[10]
    kappa, beta, frac = coef[11], coef[12], coef[13]
    w_near = 1.0 - frac
    n_nodes, n_res = phase.shape
    size = hist.shape[0]
    noisy = noise.shape[0] > 0
    inv_spn = 1.0 / spn

    f_start = np.empty(n_res)
    acc = np.empty(n_res)
    # Ring indices of x now, of x(now - tau) (near and far neighbour), and of
    # x(now + dt - tau), advanced by one per step.
    i_now = pos
    i_near = (pos - di) % size
    i_far = (pos - di - 1) % size
    step = 0
    for node in range(n_nodes):
        for b in range(n_res):
            xd = w_near * hist[i_near, b] + frac * hist[i_far, b]
            f_start[b] = beta * cos2(kappa * xd + phase[node, b])
            acc[b] = 0.5 * hist[i_now, b]
        for _ in range(spn):
            i_next = i_now + 1
            if i_next == size:
                i_next = 0
            i_near_next = i_near + 1
            if i_near_next == size:
                i_near_next = 0
            for b in range(n_res):
                # Delayed x at the step's end: i_near_next <= i_now as di >= 1.
                xd = w_near * hist[i_near_next, b] + frac * hist[i_near, b]
                f1 = beta * cos2(kappa * xd + phase[node, b])
                f0 = f_start[b]
                x = hist[i_now, b]
                yy = y[b]
                df = f1 - f0
                # Terms that do not depend on x or y first: short dependency chain.
                xn = p00 * x + (p01 * yy + (g0x * f0 + g1x * df))
                yn = p11 * yy + (p10 * x + (g0y * f0 + g1y * df))
                if noisy:
                    e0 = noise[step, 0, b]
                    xn += l00 * e0
                    yn += l10 * e0 + l11 * noise[step, 1, b]
                hist[i_next, b] = xn
                y[b] = yn
                f_start[b] = f1
                acc[b] += xn
            i_far = i_near
            i_near = i_near_next
            i_now = i_next
            step += 1
        if mean:
            for b in range(n_res):
                out[node, b] = (acc[b] - 0.5 * hist[i_now, b]) * inv_spn
        else:
            for b in range(n_res):
                out[node, b] = hist[i_now, b]
    return i_now


@njit(cache=True)
def advance1(
    hist: np.ndarray,
    pos: int,
    y: np.ndarray,
    phase: np.ndarray,
    spn: int,
    di: int,
    coef: np.ndarray,
    noise: np.ndarray,
    mean: bool,
    out: np.ndarray,
) -> int:
    """:func:`advance` for B = 1, with the state in registers (same arithmetic, same bits).

    Arrays have the shapes of :func:`advance` with B = 1.
    """
    p00, p01, p10, p11 = coef[0], coef[1], coef[2], coef[3]
    g0x, g0y, g1x, g1y = coef[4], coef[5], coef[6], coef[7]
    l00, l10, l11 = coef[8], coef[9], coef[10]
    kappa, beta, frac = coef[11], coef[12], coef[13]
    w_near = 1.0 - frac
    n_nodes = phase.shape[0]
    size = hist.shape[0]
    noisy = noise.shape[0] > 0
    inv_spn = 1.0 / spn

    i_now = pos
    i_near = (pos - di) % size
    i_far = (pos - di - 1) % size
    x = hist[i_now, 0]
    yy = y[0]
    step = 0
    for node in range(n_nodes):
        ph = phase[node, 0]
        xd = w_near * hist[i_near, 0] + frac * hist[i_far, 0]
        f0 = beta * cos2(kappa * xd + ph)
        acc = 0.5 * x
        for _ in range(spn):
            i_next = i_now + 1
            if i_next == size:
                i_next = 0
            i_near_next = i_near + 1
            if i_near_next == size:
                i_near_next = 0
            xd = w_near * hist[i_near_next, 0] + frac * hist[i_near, 0]
            f1 = beta * cos2(kappa * xd + ph)
            df = f1 - f0
            xn = p00 * x + (p01 * yy + (g0x * f0 + g1x * df))
            yn = p11 * yy + (p10 * x + (g0y * f0 + g1y * df))
            if noisy:
                e0 = noise[step, 0, 0]
                xn += l00 * e0
                yn += l10 * e0 + l11 * noise[step, 1, 0]
            x = xn
            yy = yn
            hist[i_next, 0] = x
            f0 = f1
            acc += x
            i_far = i_near
            i_near = i_near_next
            i_now = i_next
            step += 1
        out[node, 0] = (acc - 0.5 * x) * inv_spn if mean else x
    y[0] = yy
    return i_now
