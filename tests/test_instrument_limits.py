"""One table of instrument limits: the recipe, the awg-osc backend and the driver agree.

``labrl validate`` refuses exactly what ``labrl run`` would refuse at open
(the backend's safety check) and what the AWG70002A driver refuses before
sending: amplitudes outside the instrument's range or above
``safety.max_awg_vpp``, sample rates outside the instrument's range.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.awg70002a import AWG70002A, AwgChannel
from drivers.awg_osc import AwgOscBackend
from drivers.awg_osc_settings import AwgOscSettings
from labrl.errors import RecipeError, SafetyError
from labrl.instrument_limits import AWG_LIMITS, AWG_MODEL
from labrl.recipe import validate_recipe
from tests.conftest import LAB_CONFIGS, emulator_addresses, run_labrl

RECIPE = str(LAB_CONFIGS / "cartpole_awg_osc.yaml")
LIMITS = AWG_LIMITS[AWG_MODEL]


def recipe_with(vpp: float, max_vpp: float, **awg) -> dict:
    return {
        "backend": {"kind": "awg-osc", "awg_osc": {"amplitude_vpp": vpp, "awg": awg}},
        "safety": {"max_awg_vpp": max_vpp},
    }


def validate_accepts(vpp: float, max_vpp: float) -> bool:
    try:
        validate_recipe(recipe_with(vpp, max_vpp), "<test>")
    except RecipeError as exc:
        assert exc.key == "backend.awg_osc.amplitude_vpp" and "refused" in exc.message
        return False
    return True


def open_accepts(vpp: float, max_vpp: float) -> bool:
    """The backend's check at open(), on settings that skipped the recipe's validation."""
    recipe = validate_recipe(recipe_with(0.25, max_vpp), "<test>")
    backend = AwgOscBackend.from_recipe(recipe, np.random.default_rng(0))
    backend.settings = backend.settings.model_copy(update={"amplitude_vpp": vpp})
    try:
        backend.check_safety()
    except SafetyError:
        return False
    return True


def driver_accepts(vpp: float, max_vpp: float) -> bool:
    awg = AWG70002A("TCPIP0::127.0.0.1::1::SOCKET", max_vpp=max_vpp)  # never opened
    try:
        awg.check_amplitude(vpp)
    except SafetyError:
        return False
    return True


@pytest.mark.parametrize("max_vpp", [LIMITS.amplitude_vpp[0], 0.4, LIMITS.amplitude_vpp[1]])
def test_validate_open_and_driver_refuse_the_same_amplitudes(max_vpp):
    low, high = LIMITS.amplitude_vpp
    for vpp in (0.0, low - 1e-3, low, 0.3, 0.4, 0.4001, 0.45, high, high + 1e-3, 0.6, 5.0):
        expected = low <= vpp <= min(high, max_vpp)
        checks = (validate_accepts, open_accepts, driver_accepts)
        got = tuple(check(vpp, max_vpp) for check in checks)
        assert got == (expected,) * 3, (vpp, max_vpp, got)


def test_the_table_bounds_the_settings_and_the_driver():
    low, high = LIMITS.sample_rate_hz
    for rate, ok in ((low, True), (high, True), (high * 1.01, False), (low * 0.99, False)):
        try:
            AwgOscSettings.model_validate({"awg": {"sample_rate_hz": rate}})
            accepted = True
        except ValueError:
            accepted = False
        assert accepted is ok, rate
    rate_range = AWG70002A.sample_rate_hz.validator
    assert (rate_range.low, rate_range.high) == LIMITS.sample_rate_hz
    amplitude_range = AwgChannel.amplitude_vpp.validator
    assert (amplitude_range.low, amplitude_range.high) == LIMITS.amplitude_vpp


@pytest.mark.parametrize(
    "sets, key",
    [
        (["backend.awg_osc.amplitude_vpp=0.6"], "backend.awg_osc.amplitude_vpp"),
        (["backend.awg_osc.amplitude_vpp=0.45", "safety.max_awg_vpp=0.4"], "amplitude_vpp"),
        (["backend.awg_osc.awg.sample_rate_hz=3.0e10"], "backend.awg_osc.awg.sample_rate_hz"),
    ],
)
def test_validate_and_run_refuse_before_anything_is_created_or_sent(emu, tmp_path, sets, key):
    args = [a for s in sets for a in ("--set", s)]
    r = run_labrl("validate", RECIPE, *args, timeout=120)
    assert r.returncode == 2 and r.stdout == "", r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0], lines
    out = tmp_path / "runs"
    r2 = run_labrl("run", RECIPE, *emulator_addresses(emu), *args, "--out", str(out), timeout=120)
    assert r2.returncode == 2 and r2.stderr.strip().splitlines() == lines
    assert not out.exists()
    assert emu.awg.command_log == [] and emu.scope.command_log == []
