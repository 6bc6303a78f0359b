"""The ``awg-osc`` parts of a run page: the newest captured trace and the calibration.

A trace (:mod:`labrl.traces`) becomes the scope record with the preamble and
node windows as index ranges, and the node states; a calibration file
(``labrl calibrate``, named by the run's meta.json or recipe) becomes its
measured staircase and the fitted transfer curve on one x grid. Read as plain
files: the core never imports the drivers.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from labrl.serve.files import clean, finite, read_json, read_yaml

_CALIBRATION_KEYS = (
    "v_pi_v", "amplifier_gain_db", "bias_phase_rad", "peak_volts", "dark_volts",
    "delay_samples", "fit_rms_v", "created_utc", "awg_idn", "scope_idn",
)  # fmt: skip


def _find_file(name: str, bases: list[Path]) -> Path | None:
    p = Path(name)
    candidates = [p] if p.is_absolute() else [b / p for b in bases]
    return next((c for c in candidates if c.is_file() and c.suffix == ".json"), None)


def _transfer_curve(cal: dict[str, Any], amplitude_vpp: float) -> dict[str, Any]:
    """Measured staircase and the fit ``D + A cos^2(k s + phi)`` on one x grid (drivers/calibrate).

    ``k = pi G Vpp / (4 V_pi)``, the phase per AWG unit the fit found.
    """
    levels = np.asarray(cal.get("levels") or [], dtype=np.float64)
    measured = np.asarray(cal.get("measured_v") or [], dtype=np.float64)
    gain = 10 ** (float(cal.get("amplifier_gain_db") or 0.0) / 20)
    k = math.pi * gain * amplitude_vpp / (4 * float(cal["v_pi_v"]))
    s = np.union1d(np.linspace(-1.0, 1.0, 201), levels)
    fit = (
        float(cal.get("dark_volts") or 0.0)
        + float(cal.get("peak_volts") or 0.0)
        * np.cos(k * s + float(cal.get("bias_phase_rad") or 0.0)) ** 2
    )
    at = dict(zip(levels.tolist(), measured.tolist(), strict=False))
    return {
        "curve_s": finite(s, 6),
        "curve_fit_v": finite(fit, 6),
        "curve_measured_v": [at.get(x) for x in s.tolist()],
    }


def trace_payload(t: dict[str, np.ndarray], count: int) -> dict[str, Any]:
    def scalar(key: str) -> float | None:
        v = t.get(key)
        return None if v is None or v.size != 1 else clean(float(v))

    windows = np.asarray(t.get("node_windows", np.zeros((0, 2))), dtype=np.int64).reshape(-1, 2)
    return {
        "step": int(scalar("step") or 0),
        "episode": scalar("episode"),
        "step_in_episode": scalar("step_in_episode"),
        "count": count,
        "sample_rate_hz": scalar("sample_rate_hz"),
        "record": finite(t.get("record", []), 5),
        "preamble": [int(x) for x in np.asarray(t.get("preamble", [])).ravel()[:2]],
        "node_windows": windows.tolist(),
        "nodes": finite(t.get("nodes", []), 5),
        "u": finite(t.get("u", []), 5),
        "dark_volts": scalar("dark_volts"),
        "peak_volts": scalar("peak_volts"),
        "clipped_samples": scalar("clipped_samples"),
    }


def run_calibration(path: Path, bases: list[Path]) -> dict[str, Any] | None:
    """The calibration the run at ``path`` names (meta.json, else its recipe), with its curve.

    A relative file name is looked for under each of ``bases``. None if the run
    names none; ``found: false`` if the file is missing or not a calibration.
    """
    meta = read_json(path / "meta.json")
    described = meta.get("backend") if isinstance(meta.get("backend"), dict) else {}
    recipe = read_yaml(path / "recipe.yaml")
    backend = recipe.get("backend") if isinstance(recipe.get("backend"), dict) else {}
    settings = backend.get("awg_osc") if isinstance(backend.get("awg_osc"), dict) else {}
    named = None
    if isinstance(described.get("calibration"), dict):
        named = described["calibration"].get("file")
    named = named or settings.get("calibration_file")
    if not named:
        return None
    file = _find_file(str(named), bases)
    cal = read_json(file) if file is not None else {}
    if not isinstance(cal.get("v_pi_v"), (int, float)) or not cal.get("levels"):
        return {"file": str(named), "found": False}
    vpp = cal.get("amplitude_vpp") or settings.get("amplitude_vpp") or 0.30
    return clean(
        {
            "file": str(file),
            "found": True,
            **{k: cal.get(k) for k in _CALIBRATION_KEYS},
            "amplitude_vpp": vpp,
            "run_delay_samples": described.get("delay_samples"),
            **_transfer_curve(cal, float(vpp)),
        }
    )
