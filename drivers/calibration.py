"""The ``labrl calibrate`` result file: delay and MZM transfer curve, read by ``awg-osc`` runs."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from labrl.errors import InputError

#: Model phase offset at the operating point (Table 2's phi0, quadrature).
QUADRATURE_RAD = -math.pi / 4
CALIBRATION_VERSION = 1


@dataclass
class Calibration:
    """What ``labrl calibrate`` measured; stored as JSON and read by runs.

    Attributes:
        v_pi_v: MZM half-wave voltage, V (with ``amplifier_gain_db`` as assumed).
        amplifier_gain_db: amplifier gain assumed in the fit, dB.
        bias_phase_rad: MZM phase at zero drive; quadrature is -pi/4.
        peak_volts: detector output at full transmission minus ``dark_volts``, V.
        dark_volts: detector output at zero transmission, V.
        delay_samples: scope-record index where the preamble starts, or None.
        context: settings the delay depends on (rates, record, layout).
        fit_rms_v: rms residual of the cos^2 fit, V.
        created_utc, awg_idn, scope_idn: provenance.
        levels, measured_v: the staircase (AWG units) and its mean response (V).
        amplitude_vpp: AWG amplitude of the staircase, Vpp (the fit's phase per AWG unit
            is ``pi G Vpp / (4 V_pi)``), or None where the file does not give it.
    """

    v_pi_v: float
    amplifier_gain_db: float
    bias_phase_rad: float
    peak_volts: float
    dark_volts: float
    delay_samples: int | None = None
    context: dict[str, Any] = field(default_factory=dict)
    fit_rms_v: float | None = None
    created_utc: str = ""
    awg_idn: str = ""
    scope_idn: str = ""
    levels: list[float] = field(default_factory=list)
    measured_v: list[float] = field(default_factory=list)
    amplitude_vpp: float | None = None

    def save(self, path: str | Path) -> Path:
        """Write as JSON (atomically: temp file, then rename)."""
        path = Path(path)
        data = {"version": CALIBRATION_VERSION, **asdict(self)}
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a calibration file; errors name the file."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(
                f"{path}: calibration file not found; run `labrl calibrate RECIPE --out {path}` "
                "or set backend.awg_osc.calibration_file: null for nominal values"
            ) from None
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"{path}: unreadable calibration file: {exc}") from None
        if not isinstance(data, dict) or data.get("version") != CALIBRATION_VERSION:
            raise InputError(f"{path}: not a version-{CALIBRATION_VERSION} labrl calibration file")
        data.pop("version")
        try:
            cal = cls(**data)
        except TypeError as exc:
            raise InputError(f"{path}: malformed calibration file: {exc}") from None
        if not (cal.v_pi_v > 0 and cal.peak_volts > 0):
            raise InputError(f"{path}: calibration has non-positive v_pi_v or peak_volts")
        return cal


def bias_drift_rad(bias_phase_rad: float) -> float:
    """Signed distance of a bias phase from quadrature (-pi/4), wrapped to [-pi/2, pi/2)."""
    return (bias_phase_rad - QUADRATURE_RAD + math.pi / 2) % math.pi - math.pi / 2
