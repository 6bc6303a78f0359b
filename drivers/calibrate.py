"""``labrl calibrate RECIPE``: measure the delay and the MZM transfer for ``awg-osc`` runs.

What it measures, with the recipe's ``backend.awg_osc`` instruments and settings:

1. the delay between the AWG's marker edge and the optical response in the
   scope record (where the Barker-13 preamble starts; whole-record
   correlation, median over repeats);
2. the modulator's transfer curve: a staircase of ``levels`` AWG levels from
   -1 to 1 in the data region, each held for ``data_len / levels`` samples,
   the central half of every stair averaged over ``repeats`` captures and
   fitted with ``D + A cos^2(k s + phi)``. Then
   ``V_pi = pi G Vpp / (4 k)`` (G the nominal amplifier gain; only V_pi / G
   is observable), the bias point is ``phi`` (quadrature: -pi/4), the peak
   is ``A`` and the dark level ``D``.

It writes the calibration file runs read (``backend.awg_osc.calibration_file``)
and beside it a figure of the transfer curve and its fit (same name, ``.png``),
warns when the bias has drifted from quadrature by more than
``--bias-tolerance`` rad, and checks the result by playing a random input and
comparing the node states with cos^2 of the intended phase.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import curve_fit

from drivers.awg_osc import AwgOscBackend
from drivers.calibration import QUADRATURE_RAD, Calibration, bias_drift_rad
from drivers.calibration_figure import plot_calibration
from drivers.waveform import find_preamble
from labrl.errors import InstrumentError
from labrl.readout import probe_report

log = logging.getLogger(__name__)


def _transfer_model(s: np.ndarray, dark: float, peak: float, k: float, phi: float) -> np.ndarray:
    return dark + peak * np.cos(k * s + phi) ** 2


def fit_transfer(
    levels: np.ndarray, volts: np.ndarray, k0: float
) -> tuple[float, float, float, float, float]:
    """Fit ``volts = D + A cos^2(k s + phi)``; return (D, A, k, phi, rms residual).

    ``k0`` is the nominal phase per AWG unit; several starting points guard
    against a local minimum. The result has ``A > 0``, ``k > 0`` and
    ``phi`` wrapped to [-pi/2, pi/2).
    """
    s = np.asarray(levels, dtype=np.float64)
    y = np.asarray(volts, dtype=np.float64)
    span = float(y.max() - y.min()) or 1e-3
    best: tuple[float, np.ndarray] | None = None
    for kf in (0.6, 1.0, 1.6):
        for phi0 in np.linspace(-math.pi / 2, math.pi / 2, 7, endpoint=False):
            p0 = [float(y.min()), span, k0 * kf, phi0]
            try:
                p, _ = curve_fit(
                    _transfer_model,
                    s,
                    y,
                    p0=p0,
                    bounds=([-10, 1e-6, 1e-3, -2 * math.pi], [10, 20, 50, 2 * math.pi]),
                    maxfev=4000,
                )
            except (RuntimeError, ValueError):
                continue
            rss = float(np.sum((_transfer_model(s, *p) - y) ** 2))
            if best is None or rss < best[0]:
                best = (rss, p)
    if best is None:
        raise InstrumentError("calibration: the cos^2 fit of the transfer curve did not converge")
    rss, (dark, peak, k, phi) = best
    phi = (phi + math.pi / 2) % math.pi - math.pi / 2
    return float(dark), float(peak), float(k), float(phi), math.sqrt(rss / s.size)


def measure_staircase(
    backend: AwgOscBackend, levels: int, repeats: int
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Play the staircase ``repeats`` times; return (levels, mean volts per level, starts)."""
    lay = backend.layout
    hold = lay.data_len // levels
    s_levels = np.linspace(-1.0, 1.0, levels)
    data = np.zeros(lay.data_len, dtype=np.float32)
    data[: hold * levels] = np.repeat(s_levels, hold)
    template = lay.preamble_template(None)
    seg = int(round(hold * lay.ratio))
    lo, hi = seg // 4, seg - seg // 4  # the central half of each stair
    sums = np.zeros(levels)
    starts: list[int] = []
    for _ in range(repeats):
        record = backend.play_and_capture(data)
        w0 = max(0, backend.delay_samples - lay.template_offset - 40)
        w1 = min(record.size, backend.delay_samples - lay.template_offset + template.size + 40)
        start, score = find_preamble(record[w0:w1], template, lay.template_offset)
        start += w0
        if abs(score) < 0.5:
            raise InstrumentError(f"calibration: preamble lost (correlation {score:.2f})")
        starts.append(start)
        d0 = start + lay.data_offset
        block = record[d0 : d0 + seg * levels]
        if block.size < seg * levels:
            raise InstrumentError("calibration: the record ends before the staircase does")
        sums += block.reshape(levels, seg)[:, lo:hi].mean(axis=1)
    return s_levels, sums / repeats, starts


def verify(backend: AwgOscBackend, rng: np.random.Generator, steps: int = 5) -> float:
    """RMS difference between node states and cos^2 of the intended phase for random inputs."""
    n = backend.n_nodes
    errs = []
    limit = 0.9 / backend.samples_per_u  # stay inside the AWG's range: no clipping
    for _ in range(steps):
        u = rng.uniform(-limit, limit, n)
        v = backend.respond(u)
        expected = np.cos((math.pi / 4) * u + backend.bias_phase_rad) ** 2
        errs.append(np.mean((v - expected) ** 2))
    return float(math.sqrt(np.mean(errs)))


def run_calibration(
    recipe: Any,
    out: Path,
    levels: int = 25,
    repeats: int = 8,
    bias_tolerance_rad: float = 0.1,
    echo: Callable[[str], None] = print,
) -> Calibration:
    """Measure, fit and write the calibration for ``recipe``'s awg-osc settings."""
    settings = recipe.backend_settings("awg-osc").model_copy(update={"calibration_file": None})
    backend = AwgOscBackend(recipe, settings, np.random.default_rng(recipe.run.seed))
    backend.warn_nominal = False  # nominal values are what calibration replaces
    backend.open()  # safety check, configuration, whole-record delay search
    try:
        echo(f"AWG:   {backend.awg.idn}")
        echo(f"scope: {backend.scope.idn}")
        s_levels, volts, starts = measure_staircase(backend, levels, repeats)
        k0 = math.pi / 4 / backend.samples_per_u
        dark, peak, k, phi, rms = fit_transfer(s_levels, volts, k0)
        gain = 10 ** (settings.amplifier_gain_db / 20)
        v_pi = math.pi * gain * settings.amplitude_vpp / (4 * k)
        cal = Calibration(
            v_pi_v=v_pi,
            amplifier_gain_db=settings.amplifier_gain_db,
            bias_phase_rad=phi,
            peak_volts=peak,
            dark_volts=dark,
            delay_samples=int(np.median(starts + [backend.delay_samples])),
            context=backend.delay_context(),
            fit_rms_v=rms,
            created_utc=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            awg_idn=backend.awg.idn,
            scope_idn=backend.scope.idn,
            levels=[float(x) for x in s_levels],
            measured_v=[float(x) for x in volts],
            amplitude_vpp=settings.amplitude_vpp,
        )
        # Check: the same instruments, now with this calibration.
        backend.calibration = cal
        backend.delay_samples = cal.delay_samples
        backend._template = backend.layout.preamble_template(backend.transfer)
        check = verify(backend, np.random.default_rng(1))
        center_line, _ = probe_report(backend, recipe)  # agent.readout: centered's c
    finally:
        backend.close()
    cal.save(out)
    figure = plot_calibration(cal, settings.amplitude_vpp, Path(out).with_suffix(".png"))
    drift = bias_drift_rad(phi)
    echo(
        f"delay:  preamble at scope sample {cal.delay_samples} (starts seen {sorted(set(starts))})"
    )
    echo(
        f"MZM:    V_pi {v_pi:.3f} V (gain {settings.amplifier_gain_db:g} dB assumed), "
        f"bias {phi:+.3f} rad (quadrature {QUADRATURE_RAD:+.3f}, off by {drift:+.3f})"
    )
    echo(f"PD:     peak {peak * 1e3:.1f} mV, dark {dark * 1e3:.2f} mV, fit rms {rms * 1e3:.2f} mV")
    echo(f"check:  node states vs cos^2 of the intended phase, rms {check:.4f}")
    echo(f"readout: centre c of the recipe's probes, {center_line}")
    if abs(drift) > bias_tolerance_rad:
        msg = (
            f"warning: the MZM bias is {drift:+.3f} rad from quadrature (tolerance "
            f"{bias_tolerance_rad:g} rad); check the bias controller before a run"
        )
        log.warning(msg)
        echo(msg)
    echo(f"wrote {out} and {figure}")
    return cal
