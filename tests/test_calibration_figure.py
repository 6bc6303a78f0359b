"""`labrl calibrate` writes a figure of the measured MZM transfer curve and its fit."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import LAB_CONFIGS, emulator_addresses, run_labrl

from drivers.calibration import Calibration
from drivers.calibration_figure import phase_per_awg_unit, transfer_v
from sim_backend.emulator import EmulatorConfig, OpticalChain, running_emulator

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def drifted_calibration(tmp_path: Path) -> Path:
    """`labrl calibrate` against an emulated MZM with V_pi 4.4 V, 0.3 rad off quadrature."""
    chain = OpticalChain(v_pi=4.4, bias_phase_rad=-math.pi / 4 + 0.3)
    out = tmp_path / "cal.json"
    with running_emulator(EmulatorConfig(seed=2, chain=chain)) as emu:
        r = run_labrl(
            "calibrate", str(LAB_CONFIGS / "cartpole_awg_osc.yaml"), *emulator_addresses(emu),
            "--out", str(out), "--repeats", "3",
        )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert f"wrote {out} and {out.with_suffix('.png')}" in r.stdout
    return out


def test_calibrate_writes_the_figure_beside_the_file(drifted_calibration: Path):
    figure = drifted_calibration.with_suffix(".png")
    data = figure.read_bytes()
    assert data[:8] == PNG_MAGIC
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (width, height) == (770, 572)  # 7 x 5.2 in at 110 dpi


def test_the_figures_fit_runs_through_the_measured_points(drifted_calibration: Path):
    cal = Calibration.load(drifted_calibration)
    assert json.loads(drifted_calibration.read_text())["amplitude_vpp"] == 0.30
    k = phase_per_awg_unit(cal, cal.amplitude_vpp)
    residual = np.asarray(cal.measured_v) - transfer_v(cal, k, np.asarray(cal.levels))
    assert np.sqrt(np.mean(residual**2)) == pytest.approx(cal.fit_rms_v, rel=1e-6)
    assert cal.fit_rms_v < 0.02 * cal.peak_volts
    # the fit of a wrong amplitude misses the points: the stored amplitude matters
    wrong = np.asarray(cal.measured_v) - transfer_v(cal, k * 0.25 / 0.30, np.asarray(cal.levels))
    assert np.sqrt(np.mean(wrong**2)) > 5 * cal.fit_rms_v


def test_figure_uses_no_pyplot_state(drifted_calibration: Path, tmp_path: Path):
    code = (
        "import sys\n"
        "from drivers.calibration import Calibration\n"
        "from drivers.calibration_figure import plot_calibration\n"
        f"cal = Calibration.load({str(drifted_calibration)!r})\n"
        f"plot_calibration(cal, 0.30, {str(tmp_path / 'again.svg')!r})\n"
        "print('matplotlib.pyplot' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
    assert (tmp_path / "again.svg").read_text().lstrip().startswith("<?xml")
