"""The experiment's optical chain: MZM, photodetector, noise (Fig. 2b of the paper).

Shared by the ``sim`` extreme learning machine (which works in the model's
units: the MZM phase is ``(pi/4) u + phi0``) and the instrument emulator
(which works in volts: AWG -> amplifier -> MZM -> photodetector -> scope).

The functions are vectorised over the last axis, so a batch ``(B, n)`` runs
as B independent chains in one call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Quadrature bias of the MZM: cos^2(-pi/4) = 1/2 (Table 2's phi0).
QUADRATURE_RAD = -math.pi / 4


def mzm_transmission(phase_rad: np.ndarray) -> np.ndarray:
    """Power transmission of a Mach-Zehnder modulator, cos^2(phase), in [0, 1]."""
    return np.cos(phase_rad) ** 2


def model_phase(u: np.ndarray, phase_offset_rad: float = QUADRATURE_RAD) -> np.ndarray:
    """MZM phase of the numerical model, ``(pi/4) u + phi0`` (Eq. (5))."""
    return (math.pi / 4) * np.asarray(u) + phase_offset_rad


def drive_phase(
    volts: np.ndarray, v_pi: float, bias_phase_rad: float = QUADRATURE_RAD
) -> np.ndarray:
    """MZM phase for a drive voltage: ``pi V / (2 V_pi) + bias`` (V_pi: half-wave voltage, V)."""
    return (math.pi / (2 * v_pi)) * np.asarray(volts) + bias_phase_rad


def volts_for_model_drive(u: np.ndarray, v_pi: float) -> np.ndarray:
    """Drive voltage at the MZM that gives the model's phase ``(pi/4) u``: ``u V_pi / 2``."""
    return np.asarray(u) * (v_pi / 2)


def lowpass_coefficient(step_s: float, bandwidth_hz: float) -> float:
    """Pole ``a = exp(-2 pi f_c dt)`` of a first-order low-pass sampled every ``step_s``."""
    return math.exp(-2 * math.pi * bandwidth_hz * step_s)


def first_order_lowpass(
    x: np.ndarray, step_s: float, bandwidth_hz: float, initial: np.ndarray | float | None = None
) -> np.ndarray:
    """First-order low-pass (3 dB at ``bandwidth_hz``) of a sampled signal, along the last axis.

    Exact for an input held constant over each step (zero-order hold):
    ``y[k] = a y[k-1] + (1 - a) x[k]``. ``initial`` is the output before the
    first sample (default: the first sample, i.e. no start-up transient).
    """
    from scipy.signal import lfilter  # scipy.signal takes ~1 s to import: only when filtering

    x = np.asarray(x, dtype=np.float64)
    a = lowpass_coefficient(step_s, bandwidth_hz)
    y0 = x[..., :1] if initial is None else np.broadcast_to(initial, x.shape[:-1] + (1,))
    zi = a * np.asarray(y0, dtype=np.float64)
    y, _ = lfilter([1 - a], [1, -a], x, axis=-1, zi=zi)
    return y


def node_mean_lowpass(
    levels: np.ndarray, node_interval_s: float, bandwidth_hz: float
) -> np.ndarray:
    """Mean over each node interval of a first-order low-pass driven by node-wise constant levels.

    The detector's finite bandwidth lets each node leak into the next. For a
    level ``p_i`` held for theta, the filter state at the node's end is
    ``s_i = a s_{i-1} + (1 - a) p_i`` with ``a = exp(-theta / tau)``, and the
    exact mean over the interval is ``p_i + (s_{i-1} - p_i) (tau/theta) (1 - a)``.
    Starts from ``s_{-1} = p_0`` (the previous input's tail is not modelled).
    """
    p = np.asarray(levels, dtype=np.float64)
    tau = 1.0 / (2 * math.pi * bandwidth_hz)
    a = math.exp(-node_interval_s / tau)
    leak = (tau / node_interval_s) * (1 - a)
    s = first_order_lowpass(p, node_interval_s, bandwidth_hz)
    s_prev = np.concatenate([p[..., :1], s[..., :-1]], axis=-1)
    return p + (s_prev - p) * leak


def quantise(x: np.ndarray, bits: int, low: float, high: float) -> np.ndarray:
    """An ADC: clip to [low, high] and round to ``2**bits`` levels, returned in input units."""
    levels = (1 << bits) - 1
    scale = (high - low) / levels
    return np.round((np.clip(x, low, high) - low) / scale) * scale + low


@dataclass(frozen=True)
class OpticalChain:
    """The experiment's chain from AWG volts to detector volts (the paper's Fig. 2b).

    See docs/training.md for the experiment's settings.

    Attributes:
        amplifier_gain_db: electrical gain between AWG and MZM, dB (about 30).
        v_pi: MZM half-wave voltage, V (4 V).
        bias_phase_rad: MZM bias point; quadrature is -pi/4 (bias controller).
        detected_power_w: optical power at the PD with no modulation, W (0.280 mW).
        detector_gain_v_per_w: PD conversion gain into 50 ohm, V/W.
        detector_bandwidth_hz: PD 3 dB bandwidth, Hz (12 GHz).
        noise_v: additive white noise at the detector output, V rms per sample.
    """

    amplifier_gain_db: float = 30.0
    v_pi: float = 4.0
    bias_phase_rad: float = QUADRATURE_RAD
    detected_power_w: float = 0.280e-3
    detector_gain_v_per_w: float = 500.0
    detector_bandwidth_hz: float = 12e9
    noise_v: float = 0.004

    @property
    def amplifier_gain(self) -> float:
        """Voltage gain of the amplifier (x31.6 at 30 dB)."""
        return 10 ** (self.amplifier_gain_db / 20)

    @property
    def peak_power_w(self) -> float:
        """Optical power at full transmission: the unmodulated power over cos^2(bias)."""
        return self.detected_power_w / mzm_transmission(self.bias_phase_rad)

    @property
    def peak_volts(self) -> float:
        """Detector output at full transmission, V."""
        return self.peak_power_w * self.detector_gain_v_per_w

    def detector_levels(self, awg_volts: np.ndarray) -> np.ndarray:
        """Detector output volts for steady AWG output volts (amplifier, MZM; no bandwidth)."""
        phase = drive_phase(
            self.amplifier_gain * np.asarray(awg_volts), self.v_pi, self.bias_phase_rad
        )
        return self.peak_volts * mzm_transmission(phase)

    def detect(
        self, awg_volts: np.ndarray, sample_rate_hz: float, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        """Detector output volts for AWG output volts sampled at ``sample_rate_hz``."""
        phase = drive_phase(
            self.amplifier_gain * np.asarray(awg_volts), self.v_pi, self.bias_phase_rad
        )
        volts = self.peak_volts * mzm_transmission(phase)
        volts = first_order_lowpass(volts, 1.0 / sample_rate_hz, self.detector_bandwidth_hz)
        if rng is not None and self.noise_v > 0:
            volts = volts + rng.normal(0.0, self.noise_v, size=volts.shape)
        return volts


def zoh_lowpass_at(
    levels: np.ndarray,
    step_s: float,
    bandwidth_hz: float,
    times_s: np.ndarray,
    idle: float,
    periodic: bool = False,
) -> np.ndarray:
    """First-order low-pass of a zero-order-hold signal, evaluated exactly at arbitrary times.

    ``levels[k]`` is held over ``[k step, (k+1) step)``; before the first and
    after the last sample the input rests at ``idle`` (the filter starts in
    steady state at ``idle``). With ``periodic`` the levels repeat forever and
    the filter is in its periodic steady state. Within a step the response is
    ``p_k + (s_k - p_k) exp(-(t - k step) / tau)``, ``s_k`` the state at the
    step's start and ``tau = 1 / (2 pi f_c)``: exact, so the result can be
    sampled at any rate (e.g. 25 GS/s AWG samples seen by a 50 GS/s scope).
    """
    p = np.asarray(levels, dtype=np.float64)
    t = np.asarray(times_s, dtype=np.float64)
    n = p.shape[-1]
    tau = 1.0 / (2 * math.pi * bandwidth_hz)
    u = t / step_s
    k = np.floor(u).astype(np.int64)
    frac_s = (u - k) * step_s
    if periodic:
        two = first_order_lowpass(np.concatenate([p, p]), step_s, bandwidth_hz, initial=p.mean())
        starts = two[n - 1 : 2 * n - 1]
        kk = np.mod(k, n)
        return p[kk] + (starts[kk] - p[kk]) * np.exp(-frac_s / tau)
    ends = first_order_lowpass(p, step_s, bandwidth_hz, initial=idle)
    starts = np.concatenate([[idle], ends[:-1]])
    kk = np.clip(k, 0, n - 1)
    out = p[kk] + (starts[kk] - p[kk]) * np.exp(-frac_s / tau)
    after = k >= n
    if after.any():
        dt = t[after] - n * step_s
        out[after] = idle + (ends[-1] - idle) * np.exp(-dt / tau)
    out[k < 0] = idle
    return out
