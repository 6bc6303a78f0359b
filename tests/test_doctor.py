"""``labrl doctor``: passes on a healthy emulated bench, names the failing check for each fault.

The emulator runs in this process (its servers are threads) and the doctor
reaches it through pyvisa-py over loopback TCP; one test runs both as a lab
would, ``labrl emulate --fault ...`` and ``labrl doctor`` as subprocesses.
"""

from __future__ import annotations

import re

import pytest
from typer.testing import CliRunner

from labrl.cli import app
from sim_backend.emulator import BenchFaults, EmulatorConfig, running_emulator
from tests.conftest import LAB_CONFIGS, emulator_addresses, run_labrl, shutdown_messages
from tests.test_awg_osc_backend import SHUTDOWN
from tests.test_emulator_fault_cli import emulate

RECIPE = LAB_CONFIGS / "cartpole_awg_osc.yaml"


def doctor(emu, *extra: str):
    args = ["doctor", str(RECIPE), *emulator_addresses(emu)]
    args += ["--set", "backend.awg_osc.max_trials=8", *extra]
    return CliRunner().invoke(app, args)


def status(output: str) -> dict[str, str]:
    """Check name -> PASS / FAIL / SKIP from the report's lines."""
    found = re.findall(r"^(PASS|FAIL|SKIP)  (.+?)\s{2,}", output, flags=re.M)
    return {name.strip(): st for st, name in found}


def assert_output_off(emu) -> None:
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0
    assert shutdown_messages(emu.awg) == SHUTDOWN


def test_a_healthy_bench_passes_every_check(emu):
    result = doctor(emu)
    assert result.exit_code == 0, result.output
    checks = status(result.output)
    assert set(checks.values()) == {"PASS"}
    for name in (
        "AWG identity",
        "scope identity",
        "instrument limits",
        "trigger on the marker",
        "preamble and delay",
        "waveform updates",
        "step response",
        "segment independence B=8",
        "operation times",
        "readout centre",
        "AWG output off",
    ):
        assert checks.get(name) == "PASS", (name, result.output)
    assert re.search(r"B=8: upload [\d.]+, arm [\d.]+.*ms per trial", result.output)
    assert re.search(r"256 probes in 32 round trips: c 0\.\d+ mean over nodes", result.output)
    assert "all 11 checks passed" in result.output
    assert_output_off(emu)


@pytest.mark.parametrize(
    "fault, failing, says",
    [
        ("stale_waveform", "waveform updates", "stale waveform"),
        ("no_trigger", "trigger on the marker", "wire AWG ch1 marker 1 to scope CH2"),
        ("swapped_channels", "trigger on the marker", "the cables are swapped"),
    ],
)
def test_each_fault_is_named_and_the_output_is_off(fault, failing, says):
    cfg = EmulatorConfig(seed=0, bench_faults=BenchFaults(**{fault: True}))
    with running_emulator(cfg) as emu:
        result = doctor(emu)
        assert result.exit_code == 1, result.output
        checks = status(result.output)
        assert [n for n, s in checks.items() if s == "FAIL"] == [failing], result.output
        assert says in result.output
        assert checks["AWG output off"] == "PASS"
        assert f"1 check(s) failed: {failing}" in result.output
        assert_output_off(emu)


def test_wrong_instrument_fails_identity_and_touches_no_output(emu):
    # the scope's address given for the AWG: *IDN? names a DPO72304SX
    result = doctor(emu, "--set", f"backend.awg_osc.awg.resource={emu.scope_resource}")
    assert result.exit_code == 1
    checks = status(result.output)
    assert checks["AWG identity"] == "FAIL" and "not a TEKTRONIX AWG70002A" in result.output
    assert checks["trigger on the marker"] == "SKIP"
    assert emu.awg.command_log == []  # the AWG itself was never addressed


def test_a_recipe_for_another_backend_exits_2():
    result = CliRunner().invoke(app, ["doctor", str(LAB_CONFIGS / "cartpole_sim.yaml")])
    assert result.exit_code == 2
    assert "backend.kind is 'sim'; labrl doctor checks an awg-osc bench" in result.output


@pytest.mark.e2e
@pytest.mark.slow
def test_doctor_against_labrl_emulate_with_a_fault():
    with emulate("no-trigger") as (awg, scope, text):
        assert "fault: no-trigger" in text
        r = run_labrl(
            "doctor",
            str(RECIPE),
            "--set", f"backend.awg_osc.awg.resource={awg}",
            "--set", f"backend.awg_osc.scope.resource={scope}",
            "--set", "backend.awg_osc.max_trials=4",
            timeout=120,
        )  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    assert status(r.stdout)["trigger on the marker"] == "FAIL"
    assert status(r.stdout)["AWG output off"] == "PASS"
