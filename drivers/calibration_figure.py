"""The figure ``labrl calibrate`` writes beside the calibration file: the MZM transfer curve.

The measured staircase (mean detector volts per AWG level) with its fit
``D + A cos^2(k s + phi)``, ``k = pi G Vpp / (4 V_pi)`` (:mod:`drivers.calibrate`),
the operating point at zero drive, and the fit's residuals below. Matplotlib's
object API only (no pyplot state), so it works in any process.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from drivers.calibration import QUADRATURE_RAD, Calibration, bias_drift_rad


def phase_per_awg_unit(cal: Calibration, amplitude_vpp: float) -> float:
    """``k = pi G Vpp / (4 V_pi)``: MZM phase per AWG unit at ``amplitude_vpp``, rad."""
    gain = 10 ** (cal.amplifier_gain_db / 20)
    return math.pi * gain * amplitude_vpp / (4 * cal.v_pi_v)


def transfer_v(cal: Calibration, k: float, s: np.ndarray) -> np.ndarray:
    """The fitted detector volts at AWG units ``s``."""
    return cal.dark_volts + cal.peak_volts * np.cos(k * np.asarray(s) + cal.bias_phase_rad) ** 2


def plot_calibration(cal: Calibration, amplitude_vpp: float, out: str | Path) -> Path:
    """Draw the measured transfer curve, its fit and the residuals; write ``out`` (PNG, SVG)."""
    out = Path(out)
    k = phase_per_awg_unit(cal, amplitude_vpp)
    s = np.asarray(cal.levels, dtype=np.float64)
    v = np.asarray(cal.measured_v, dtype=np.float64)
    dense = np.linspace(-1.0, 1.0, 400)

    fig = Figure(figsize=(7.0, 5.2), dpi=110, layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=[3, 1])
    top.plot(dense, transfer_v(cal, k, dense) * 1e3, color="C0", lw=1.6, label="fit")
    top.plot(s, v * 1e3, "o", color="C1", ms=5, label="measured (mean of each stair)")
    top.plot([0.0], [transfer_v(cal, k, 0.0) * 1e3], "D", color="C3", ms=7,
             label="operating point (zero drive)")  # fmt: skip
    drift = bias_drift_rad(cal.bias_phase_rad)
    # Where the phase is at quadrature (-pi/4 modulo pi): the operating point a lab aims for.
    s_quad = -drift / k
    if -1.0 <= s_quad <= 1.0:
        top.axvline(s_quad, color="0.4", ls=":", lw=1.0, label="quadrature")
    top.set_ylabel("detector, mV")
    top.grid(alpha=0.3)
    top.legend(loc="best", fontsize=8)
    delay = "not measured" if cal.delay_samples is None else f"scope sample {cal.delay_samples}"
    fig.suptitle(f"MZM transfer curve, {cal.created_utc or 'calibration'}", fontsize=10)
    top.set_title(
        f"V$_\\pi$ {cal.v_pi_v:.3f} V (gain {cal.amplifier_gain_db:g} dB assumed) at "
        f"{amplitude_vpp:g} Vpp;  peak {cal.peak_volts * 1e3:.1f} mV, dark "
        f"{cal.dark_volts * 1e3:.2f} mV, fit rms {(cal.fit_rms_v or 0.0) * 1e3:.2f} mV\n"
        f"bias {cal.bias_phase_rad:+.3f} rad (quadrature {QUADRATURE_RAD:+.3f}, off by "
        f"{drift:+.3f});  preamble delay: {delay}",
        loc="left",
        fontsize=8,
    )
    bottom.axhline(0.0, color="0.5", lw=0.8)
    bottom.plot(s, (v - transfer_v(cal, k, s)) * 1e3, "o-", color="C1", ms=3, lw=0.8)
    bottom.set_xlabel("AWG level s (full scale 1 = Vpp / 2 at the AWG output)")
    bottom.set_ylabel("residual, mV")
    bottom.grid(alpha=0.3)
    fig.savefig(out)
    return out
