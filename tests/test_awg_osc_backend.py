"""The awg-osc backend against the instrument emulator over loopback TCP (pyvisa-py).

Protocol (exact command sequences from the emulator's ``command_log``), node
extraction against cos^2 of the intended phase, safety, and faults injected
by the emulator.
"""

from __future__ import annotations

import json
import logging
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.awg_osc import AwgOscBackend
from labrl.errors import InstrumentError, RecipeError, SafetyError
from labrl.recipe import validate_recipe
from sim_backend.emulator import EmulatorConfig, FaultConfig, running_emulator
from sim_backend.optics import OpticalChain
from tests.conftest import shutdown_messages

RECIPE = Path(__file__).resolve().parents[1] / "lab_configs" / "cartpole_awg_osc.yaml"

STEP_KEYS = {
    "upload_ms",
    "arm_ms",
    "trigger_ms",
    "capture_ms",
    "fetch_ms",
    "extract_ms",
    "step_ms",
    "clipped_samples",
    "clipped_fraction",
    "retries",
}


#: What safe_shutdown sends: outputs off, stop, then a read-back (a query, so it has run).
SHUTDOWN = [
    "OUTPut1:STATe OFF",
    "OUTPut2:STATe OFF",
    "AWGControl:STOP",
    "OUTPut1:STATe?",
    "OUTPut2:STATe?",
]


def make_backend(emu, safety_vpp: float = 0.5, **section) -> AwgOscBackend:
    awg_osc = {
        "awg": {"resource": emu.awg_resource, "timeout_s": 0.5},
        "scope": {"resource": emu.scope_resource, "timeout_s": 0.5},
        "retry_delay_s": 0.01,
    }
    for key, value in section.items():
        if isinstance(value, dict):
            awg_osc.setdefault(key, {}).update(value)
        else:
            awg_osc[key] = value
    recipe = validate_recipe(
        {
            "name": "test-awg-osc",
            "backend": {"kind": "awg-osc", "awg_osc": awg_osc},
            "safety": {"max_awg_vpp": safety_vpp},
        },
        "<test>",
    )
    return AwgOscBackend.from_recipe(recipe, np.random.default_rng(0))


def expected_nodes(backend: AwgOscBackend, u: np.ndarray) -> np.ndarray:
    return np.cos((math.pi / 4) * u + backend.bias_phase_rad) ** 2


def in_range_u(backend: AwgOscBackend, rng, n=600) -> np.ndarray:
    return rng.uniform(-0.95, 0.95, n) / backend.samples_per_u


def test_safety_refuses_amplitude_before_anything_is_sent(emu):
    for vpp, limit in ((0.45, 0.4), (0.6, 0.5), (0.2, 0.5)):
        with pytest.raises(RecipeError, match=r"backend\.awg_osc\.amplitude_vpp: refused"):
            make_backend(emu, safety_vpp=limit, amplitude_vpp=vpp)
        # settings that skipped validation: open() refuses them again
        backend = make_backend(emu, safety_vpp=limit)
        backend.settings = backend.settings.model_copy(update={"amplitude_vpp": vpp})
        with pytest.raises(SafetyError, match="nothing was sent"):
            backend.open()
        backend.close()
    assert emu.awg.command_log == [] and emu.scope.command_log == []


def test_configure_step_shutdown_sequence(emu):
    backend = make_backend(emu)
    backend.open()
    awg_log = list(emu.awg.command_log)
    n = backend.layout.length
    assert awg_log[:21] == [
        "*IDN?",
        "*CLS",
        "WLISt:WAVeform:LMINimum?",
        "WLISt:WAVeform:LMAXimum?",
        "WLISt:WAVeform:GRANularity?",
        "OUTPut1:STATe OFF",
        "AWGControl:STOP",
        "CLOCk:SRATe 25000000000",
        "WLISt:LIST?",
        f'WLISt:WAVeform:NEW "labrl_u",{n}',
        f'WLISt:WAVeform:DATA "labrl_u",0,{n},#<{n} float32>',
        f'WLISt:WAVeform:MARKer:DATA "labrl_u",0,{n},#<{n} bytes>',
        "SYSTem:ERRor:NEXT?",
        'SOURce1:CASSet:WAVeform "labrl_u"',
        "SOURce1:VOLTage:AMPLitude 0.3",
        "SOURce1:RMODe TRIGgered",
        "SOURce1:TINPut ATRigger",
        "OUTPut1:STATe ON",
        "AWGControl:RUN",
        "SYSTem:ERRor:NEXT?",
        "AWGControl:RSTate?",
    ]
    scope_log = list(emu.scope.command_log)
    rl = backend.record_length
    assert scope_log[:29] == [
        "*IDN?",
        "*CLS",
        "HEADer OFF",
        "HORizontal:MODE MANual",
        "HORizontal:MODE:SAMPLERate 50000000000",
        f"HORizontal:MODE:RECOrdlength {rl}",
        "HORizontal:POSition 0",
        "CH1:SCAle 0.035",
        "CH1:OFFSet 0.14",
        "CH2:SCAle 0.2",
        "TRIGger:A:EDGE:SOUrce CH2",
        "TRIGger:A:EDGE:SLOpe RISe",
        "TRIGger:A:LEVel:CH2 0.5",
        "ACQuire:MODe SAMple",
        "ACQuire:STOPAfter SEQuence",
        "DATa:SOUrce CH1",
        "DATa:ENCdg SRIbinary",
        "WFMOutpre:BYT_Nr 1",
        "DATa:STARt 1",
        f"DATa:STOP {rl}",
        "*ESR?",
        "WFMOutpre:YMUlt?",
        "WFMOutpre:YOFf?",
        "WFMOutpre:YZEro?",
        "WFMOutpre:XINcr?",
        "WFMOutpre:XZEro?",
        "WFMOutpre:NR_Pt?",
        "WFMOutpre:BYT_Nr?",
        "WFMOutpre:BYT_Or?",
    ]
    # one step
    a0, s0 = len(emu.awg.command_log), len(emu.scope.command_log)
    backend.respond(np.zeros(600))
    start = backend.layout.data_start
    assert emu.awg.command_log[a0:] == [
        f'WLISt:WAVeform:DATA "labrl_u",{start},6000,#<6000 float32>',
        "SYSTem:ERRor:NEXT?",
        "TRIGger:SEQuence:IMMediate ATRigger",
    ]
    step = emu.scope.command_log[s0:]
    assert step[0] == "ACQuire:STATE ON"
    assert set(step[1:-3]) == {"TRIGger:STATE?"}
    assert step[-3:] == ["*OPC?", "CURVe?", "*ESR?"]
    assert emu.scope.missed_triggers == 0
    for _ in range(5):
        backend.respond(np.zeros(600))
    backend.close()
    backend.close()  # twice: harmless, nothing more sent
    log = emu.awg.command_log
    assert log[-5:] == SHUTDOWN
    run_at = log.index("AWGControl:RUN")
    assert not any("DELete" in c for c in log[run_at:]), "no DELete during a run"
    assert sum(c.startswith("WLISt:WAVeform:MARKer") for c in log) == 1  # markers only once
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0


def test_a_step_learns_while_the_scope_re_arms(emu):
    """start_batch ends with the waveform written and the scope arming, before any poll or
    trigger (the window the loop's Eq. (4) fills); finish_batch polls until READY, and only
    then triggers the AWG, so no trigger is missed."""
    backend = make_backend(emu)
    backend.open()
    backend.respond_batch(np.zeros((2, 600)))  # the waveform laid out for two segments
    a0, s0 = len(emu.awg.command_log), len(emu.scope.command_log)
    pending = backend.start_batch(np.zeros((2, 600)))
    assert emu.awg.command_log[a0:][0].startswith('WLISt:WAVeform:DATA "labrl_u"')
    assert not any(c.startswith("TRIGger:SEQuence") for c in emu.awg.command_log[a0:])
    deadline = time.monotonic() + 5  # a command is not answered: wait for the server to log it
    while len(emu.scope.command_log) == s0 and time.monotonic() < deadline:
        time.sleep(0.001)
    assert emu.scope.command_log[s0:] == ["ACQuire:STATE ON"]
    time.sleep(2 * emu.scope.arming_time_s)  # Eq. (4) longer than the re-arm: READY at once
    nodes = backend.finish_batch(pending)
    assert nodes.shape == (2, 600)
    assert emu.awg.command_log[-1] == "TRIGger:SEQuence:IMMediate ATRigger"
    assert emu.scope.command_log[s0:] == [
        "ACQuire:STATE ON", "TRIGger:STATE?", "*OPC?", "CURVe?", "*ESR?",
    ]  # fmt: skip
    s1 = len(emu.scope.command_log)
    backend.finish_batch(backend.start_batch(np.zeros((2, 600))))  # no pause: poll until READY
    polls = emu.scope.command_log[s1 + 1 : -3]
    assert polls and set(polls) == {"TRIGger:STATE?"}
    assert emu.scope.missed_triggers == 0
    backend.close()


def test_nodes_follow_cos2_of_intended_phase(emu):
    rng = np.random.default_rng(5)
    with make_backend(emu) as backend:
        errs = []
        for _ in range(5):
            u = in_range_u(backend, rng)
            v = backend.respond(u)
            assert v.shape == (600,)
            errs.append(v - expected_nodes(backend, u))
        err = np.concatenate(errs)
        # detector noise 4 mV of 0.28 V per sample, 14 samples averaged: about 0.004
        assert np.sqrt(np.mean(err**2)) < 0.01
        assert np.abs(err).max() < 0.06
        stats = backend.episode_stats()
        assert set(stats) == STEP_KEYS and stats["clipped_samples"] == 0
        assert stats["step_ms"] >= stats["fetch_ms"] > 0
        assert set(backend.episode_stats()) == STEP_KEYS  # same keys, also for an empty episode


def test_clipping_is_counted(emu):
    with make_backend(emu) as backend:
        u = np.zeros(600)
        u[:7] = 3.0 / backend.samples_per_u  # 3x the AWG's range
        u[7:10] = -1.5 / backend.samples_per_u
        v = backend.respond(u)
        stats = backend.episode_stats()
        assert stats["clipped_samples"] == 10 * backend.awg_spn
        assert stats["clipped_fraction"] == pytest.approx(10 / 600, abs=1e-6)
        # clipped at +1: the phase pi/4 / samples_per_u, not 3x that
        limit = 1.0 / backend.samples_per_u
        assert v[3] == pytest.approx(expected_nodes(backend, np.array([limit]))[0], abs=0.03)


def test_describe_has_both_idns(emu):
    with make_backend(emu) as backend:
        d = backend.describe()
        assert d["awg_idn"].startswith("TEKTRONIX,AWG70002A")
        assert d["scope_idn"].startswith("TEKTRONIX,DPO72304SX")
        assert d["deterministic"] is False and d["name"] == "awg-osc"
        assert d["samples_per_u"] == pytest.approx(4.0 / (10**1.5 * 0.3))
        assert d["calibration"] == "nominal"


def test_start_located_despite_a_different_cable_delay():
    cfg = EmulatorConfig(seed=1, cable_delay_ns=25.0, trigger_jitter_ps=40.0)
    with running_emulator(cfg) as emu, make_backend(emu) as backend:
        assert backend.delay_samples == pytest.approx(25.0 * 50 + 2 * 16, abs=3)
        rng = np.random.default_rng(0)
        u = in_range_u(backend, rng)
        v = backend.respond(u)
        assert np.sqrt(np.mean((v - expected_nodes(backend, u)) ** 2)) < 0.01


def test_dropped_connection_mid_episode_is_survived(emu, caplog):
    rng = np.random.default_rng(1)
    with make_backend(emu) as backend:
        for _ in range(3):
            backend.respond(in_range_u(backend, rng))
        backend.episode_stats()
        emu.awg.faults = FaultConfig(drop_after_commands=4)
        emu.scope.faults = FaultConfig(drop_after_commands=25)
        with caplog.at_level(logging.WARNING, logger="drivers.awg_osc"):
            for _ in range(6):
                u = in_range_u(backend, rng)
                v = backend.respond(u)
                assert np.sqrt(np.mean((v - expected_nodes(backend, u)) ** 2)) < 0.01
        stats = backend.episode_stats()
        assert stats["retries"] >= 2
        assert "reconnecting" in caplog.text
        assert emu.awg.channels[1].output  # back in business after reconfiguring
    assert not emu.awg.channels[1].output


def test_dead_scope_stops_with_instrument_error_and_output_off(emu):
    backend = make_backend(emu, retries=2)
    backend.open()
    backend.respond(np.zeros(600))
    emu.scope.kill()
    t0 = time.monotonic()
    with pytest.raises(InstrumentError, match="after 2 retries"):
        backend.respond(np.zeros(600))
    assert time.monotonic() - t0 < 5
    backend.close()  # what the loop's finally does
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0
    assert shutdown_messages(emu.awg) == SHUTDOWN


def test_dead_awg_stops_with_instrument_error_close_still_safe(emu):
    backend = make_backend(emu, retries=1)
    backend.open()
    emu.awg.kill()
    with pytest.raises(InstrumentError):
        backend.respond(np.zeros(600))
    with pytest.raises(InstrumentError, match="could not be verified off.*at the instrument"):
        backend.close()  # cannot reach the AWG: says so
    backend.close()  # twice: harmless
    emu.awg.revive()
    assert not emu.awg.channels[1].output  # power-cycled: output off


def test_injected_scpi_error_is_reported_with_its_text(emu):
    with make_backend(emu) as backend:
        backend.respond(np.zeros(600))
        emu.scope.faults = FaultConfig(inject_error=(-300, "Device-specific error; ADC overload"))
        with pytest.raises(InstrumentError, match="ADC overload") as info:
            backend.respond(np.zeros(600))
        assert "DPO72304SX" in str(info.value)
        assert backend.episode_stats()["retries"] == 0  # an instrument's error is not retried
    with make_backend(emu) as backend:
        emu.awg.faults = FaultConfig(inject_error=(-350, "Queue overflow; test"))
        with pytest.raises(InstrumentError, match=r"AWG70002A.*-350.*Queue overflow"):
            backend.respond(np.zeros(600))
    assert not emu.awg.channels[1].output


def test_truncated_block_is_retried(emu):
    with make_backend(emu) as backend:
        backend.respond(np.zeros(600))
        emu.scope.faults = FaultConfig(truncate_next_block=True)
        v = backend.respond(np.zeros(600))
        assert np.mean(v) == pytest.approx(0.5, abs=0.02)
        assert backend.episode_stats()["retries"] == 1


def test_calibration_recovers_a_drifted_mzm(tmp_path, capsys):
    from drivers.calibrate import run_calibration

    chain = OpticalChain(v_pi=4.4, bias_phase_rad=-math.pi / 4 + 0.3)
    with running_emulator(EmulatorConfig(seed=2, chain=chain)) as emu:
        backend = make_backend(emu)
        out = tmp_path / "cal.json"
        lines: list[str] = []
        cal = run_calibration(backend.recipe, out, levels=25, repeats=4, echo=lines.append)
        assert cal.v_pi_v == pytest.approx(4.4, rel=0.03)
        assert cal.bias_phase_rad == pytest.approx(-math.pi / 4 + 0.3, abs=0.03)
        assert cal.peak_volts == pytest.approx(chain.peak_volts, rel=0.03)
        assert any("warning: the MZM bias is +0.3" in line for line in lines)
        assert out.exists() and not emu.awg.channels[1].output
        # a run with this file: node states are cos^2 of the phase the MZM really gets
        calibrated = make_backend(emu, calibration_file=str(out))
        with calibrated:
            assert calibrated.delay_samples == cal.delay_samples
            assert calibrated.describe()["calibration"]["file"] == str(out)
            rng = np.random.default_rng(3)
            u = in_range_u(calibrated, rng)
            v = calibrated.respond(u)
            assert np.sqrt(np.mean((v - expected_nodes(calibrated, u)) ** 2)) < 0.012


def test_labrl_calibrate_command_writes_the_file(tmp_path):
    from typer.testing import CliRunner

    from labrl.cli import app

    with running_emulator(EmulatorConfig(seed=4)) as emu:
        out = tmp_path / "cal.json"
        args = ["calibrate", str(RECIPE), "--out", str(out), "--repeats", "2"]
        args += ["--set", f"backend.awg_osc.awg.resource={emu.awg_resource}"]
        args += ["--set", f"backend.awg_osc.scope.resource={emu.scope_resource}"]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        assert "V_pi 4.0" in result.output and f"wrote {out}" in result.output
        assert "warning" not in result.output  # the emulator's MZM sits at quadrature
        # the readout centre of agent.readout: centered, one probe per round trip (B = 1)
        centre = re.search(r"256 probes in 256 round trips: c (0\.\d+) mean", result.output)
        assert centre and 0.3 < float(centre.group(1)) < 0.7, result.output
        data = json.loads(out.read_text())
        assert data["version"] == 1 and data["v_pi_v"] == pytest.approx(4.0, rel=0.03)
        assert not emu.awg.channels[1].output
        # amplitude above the safety limit: refused, exit 2, nothing sent to the AWG
        n = len(emu.awg.command_log)
        result = CliRunner().invoke(app, [*args, "--set", "safety.max_awg_vpp=0.28"])
        assert result.exit_code == 2 and "refused" in result.output
        assert len(emu.awg.command_log) == n


def test_bench_figures_against_the_in_process_emulator(monkeypatch):
    from benchmarks.awg_osc import figures

    monkeypatch.delenv("LABRL_AWG_RESOURCE", raising=False)
    monkeypatch.delenv("LABRL_SCOPE_RESOURCE", raising=False)
    assert figures("sim", quick=True) == {}
    figs = figures("awg-osc", quick=True)
    assert set(figs) == {
        "awg_osc.step_ms",
        "awg_osc.driver_ms",
        "awg_osc.upload_ms",
        "awg_osc.trigger_capture_ms",
        "awg_osc.fetch_ms",
        "awg_osc.extract_ms",
        "awg_osc.per_trial_ms.B1",
        "awg_osc.per_trial_ms.B10",
        "awg_osc.per_trial_ms.B16",
        "awg_osc.per_trial_ms.B64",
        "awg_osc.per_trial_ratio.B10",
        "awg_osc.per_trial_ratio.B16",
        "awg_osc.per_trial_ratio.B64",
    }
    # many trials per round trip cost less per trial than one
    assert figs["awg_osc.per_trial_ratio.B64"]["median"] < 1
    assert figs["awg_osc.per_trial_ms.B64"]["unit"] == "ms"
    step, driver = figs["awg_osc.step_ms"], figs["awg_osc.driver_ms"]
    assert step["unit"] == "ms" and 0 < driver["median"] < step["median"]
    assert step["min"] <= step["median"] <= step["max"]
