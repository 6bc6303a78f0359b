"""One pass from the AWG's samples to the scope's 8-bit codes of the detector channel.

The same physics as :meth:`.optical_bench.OpticalBench.detector_volts_uniform`
followed by the scope's noise and ADC (:meth:`.scope.ScopeInstrument.codes`),
fused into one numba loop so that a record of B input segments costs a few
nanoseconds per sample instead of a dozen numpy passes over it:

1. detector level of each AWG sample, ``peak cos^2(pi G V / (2 V_pi) + bias)``
   (computed once per run of equal samples: a node holds its level for all
   its AWG samples);
2. the detector's first-order low-pass at the end of each AWG sample,
   ``s_k = (1 - a) p_k + a s_{k-1}`` from the idle level (as
   :func:`sim_backend.optics.first_order_lowpass`);
3. at a scope sample ``R`` per AWG sample, phase ``q``: ``p_k + (s_{k-1} - p_k)
   decay_q`` inside the play, the relaxation to idle after it, idle before it;
4. plus ``sigma`` times the scope sample's standard normal draw (float32, the
   caller's generator), then ``rint(volts * gain + offset)`` clipped to -128..127.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def detector_codes(
    awg_volts: np.ndarray,
    amplifier_gain: float,
    phase_per_volt: float,
    bias_rad: float,
    peak_v: float,
    idle_v: float,
    pole: float,
    ratio: int,
    first_awg: np.ndarray,
    decay: np.ndarray,
    t_first_s: np.ndarray,
    step_s: float,
    tau_s: float,
    noise: np.ndarray,
    sigma_v: float,
    gain: float,
    offset: float,
    out: np.ndarray,
) -> None:
    """Fill ``out`` (int16, n scope samples) with the detector channel's ADC codes.

    ``first_awg[q]``, ``decay[q]`` and ``t_first_s[q]`` describe scope phase
    ``q < ratio``: the AWG sample its first scope sample falls in, the
    low-pass decay over its offset within that sample, and its time (play
    time, s). ``noise`` has one draw per scope sample (or is empty: none).
    The operations are ordered as numpy's in the unfused path.
    """
    n_awg = awg_volts.shape[0]
    n = out.shape[0]
    levels = np.empty(n_awg)
    starts = np.empty(n_awg)  # filter state at each AWG sample's start
    state = idle_v
    b0 = 1.0 - pole
    last_v = math.nan
    level = 0.0
    for k in range(n_awg):
        v = awg_volts[k]
        if v != last_v:  # a node holds one level for all its AWG samples
            c = math.cos(phase_per_volt * (amplifier_gain * v) + bias_rad)
            level = peak_v * (c * c)
            last_v = v
        levels[k] = level
        starts[k] = state
        state = b0 * level + pole * state
    end_state = state
    play_s = n_awg * step_s
    sigma32 = np.float32(sigma_v)
    with_noise = noise.shape[0] == n
    for j in range((n + ratio - 1) // ratio):  # scope samples j * ratio + q
        for q in range(ratio):
            i = j * ratio + q
            if i >= n:
                break
            k = first_awg[q] + j
            if k < 0:
                volts = idle_v
            elif k < n_awg:
                p = levels[k]
                volts = p + (starts[k] - p) * decay[q]
            else:
                t_after = t_first_s[q] + j * step_s - play_s
                volts = idle_v + (end_state - idle_v) * math.exp(-t_after / tau_s)
            if with_noise:
                volts += sigma32 * noise[i]
            x = np.rint(volts * gain + offset)
            out[i] = -128 if x < -128 else (127 if x > 127 else int(x))


def warm_up() -> None:
    """Compile (or load from numba's cache) :func:`detector_codes` now, not at the first CURVe?.

    Called when the emulator starts, so that the first record of a session
    answers within a driver's timeout.
    """
    one = np.ones(1)
    detector_codes(
        np.zeros(4), 1.0, 1.0, 0.0, 1.0, 0.5, 0.5, 2, np.zeros(2, dtype=np.int64), one.repeat(2),
        one.repeat(2), 1.0, 1.0, np.zeros(0, dtype=np.float32), 0.0, 1.0, 0.0,
        np.empty(8, dtype=np.int16),
    )  # fmt: skip
