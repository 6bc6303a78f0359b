"""The SCPI drivers against the instrument emulator, through pyvisa-py over loopback TCP.

Each test reads the emulator's ``command_log`` (what the instrument received)
or its model state; nothing here mocks pyvisa.
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from drivers.awg70002a import AWG70002A
from drivers.dpo72304sx import DPO72304SX
from drivers.scpi import InstrumentTimeout, ScpiError, WrongInstrument
from labrl.errors import InstrumentError, SafetyError
from sim_backend.emulator import EmulatorConfig, FaultConfig, running_emulator

#: What safe_shutdown sends: outputs off, stop, then a read-back (a query, so it has run).
SHUTDOWN = [
    "OUTPut1:STATe OFF",
    "OUTPut2:STATe OFF",
    "AWGControl:STOP",
    "OUTPut1:STATe?",
    "OUTPut2:STATe?",
]


def eventually(condition, timeout_s: float = 2.0) -> bool:
    """Writes are not acknowledged: poll the emulator's model until ``condition()`` holds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


def test_open_sets_terminations_nodelay_and_checks_identity(emu):
    with AWG70002A(emu.awg_resource, timeout_s=1.0) as awg:
        res = awg._res
        assert res.read_termination == "\n" and res.write_termination == "\n"
        sock = res.visalib.sessions[res.session].interface
        assert isinstance(sock, socket.socket)
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
        assert awg.nodelay
        assert awg.idn.startswith("TEKTRONIX,AWG70002A,")
        # With Nagle off, a write followed by a query costs well under the 40 ms delayed ACK.
        times = []
        for _ in range(20):
            t0 = time.perf_counter()
            awg.write("CLOCk:SRATe 25e9")
            awg.ask("CLOCk:SRATe?")
            times.append(time.perf_counter() - t0)
        assert np.median(times) < 0.01
    assert emu.awg.command_log[:2] == ["*IDN?", "*CLS"]


def test_wrong_instrument_is_refused_clearly(emu):
    awg = AWG70002A(emu.scope_resource, timeout_s=1.0)
    with pytest.raises(WrongInstrument, match=r"DPO72304SX.*not a TEKTRONIX AWG70002A"):
        awg.open()
    assert not awg.is_open
    assert emu.scope.command_log == ["*IDN?"]  # nothing after the refusal


def test_setting_roundtrip_and_range_refused_before_sending(emu):
    with AWG70002A(emu.awg_resource, timeout_s=1.0, max_vpp=0.4) as awg:
        awg.sample_rate_hz = 25e9
        assert awg.sample_rate_hz == pytest.approx(25e9)
        awg.ch1.amplitude_vpp = 0.3
        assert awg.ch1.amplitude_vpp == pytest.approx(0.3)
        awg.ch1.run_mode = "trig"
        assert awg.ch1.run_mode == "TRIGgered"
        n = len(emu.awg.command_log)
        with pytest.raises(SafetyError):
            awg.ch1.amplitude_vpp = 0.45  # above max_vpp 0.4, within the instrument's range
        with pytest.raises(ValueError, match=r"sample_rate_hz: 3e\+10 Sa/s is out of range"):
            awg.sample_rate_hz = 30e9
        assert len(emu.awg.command_log) == n  # nothing was sent
    assert emu.awg.channels[1].amplitude_vpp == pytest.approx(0.3)


def test_scpi_error_raised_with_instrument_text(emu):
    with AWG70002A(emu.awg_resource, timeout_s=1.0) as awg:
        awg.write("SOURce1:VOLTage:AMPLitude 0.9")  # a bare write bypasses the validator
        with pytest.raises(ScpiError, match="-222") as info:
            awg.check_errors(context="test")
        assert "Data out of range" in str(info.value)
        awg.check_errors()  # drained: nothing left
    with DPO72304SX(emu.scope_resource, timeout_s=1.0) as scope:
        scope.write("CH1:FOOBar 1")
        with pytest.raises(ScpiError, match="Undefined header"):
            scope.check_errors()
        scope.check_errors()


def test_upload_overwrites_in_place_and_checks_errors(emu):
    with AWG70002A(emu.awg_resource, timeout_s=1.0) as awg:
        awg.new_waveform("w", 100)
        x = np.linspace(-1, 1, 100, dtype=np.float32)
        m = np.zeros(100, dtype=np.uint8)
        m[10:] = 64
        awg.upload_waveform("w", x, m)
        awg.upload_waveform("w", np.full(20, 0.5, dtype=np.float32), start=30)
        data = emu.awg.waveforms["w"].data
        assert np.allclose(data[:30], x[:30]) and np.allclose(data[30:50], 0.5)
        assert np.array_equal(emu.awg.waveforms["w"].markers, m)
        log = emu.awg.command_log
        assert 'WLISt:WAVeform:DATA "w",0,100,#<100 float32>' in log
        assert 'WLISt:WAVeform:MARKer:DATA "w",0,100,#<100 bytes>' in log
        assert log[-2:] == ['WLISt:WAVeform:DATA "w",30,20,#<20 float32>', "SYSTem:ERRor:NEXT?"]
        with pytest.raises(ScpiError, match="-224"):  # unknown waveform, reported after the block
            awg.upload_waveform("nope", x)


def test_delete_refused_while_running(emu):
    with AWG70002A(emu.awg_resource, timeout_s=1.0) as awg:
        awg.new_waveform("w", 100)
        awg.ch1.waveform = "w"
        awg.ch1.run_mode = "TRIGgered"
        awg.run()
        with pytest.raises(InstrumentError, match="refusing"):
            awg.delete_waveform("w")
        assert not any("DELete" in c for c in emu.awg.command_log)
        awg.stop()
        awg.delete_waveform("w")
        assert "w" not in awg.waveform_names()


def test_safe_shutdown_and_context_exit(emu):
    with AWG70002A(emu.awg_resource, timeout_s=1.0) as awg:
        awg.new_waveform("w", 100)
        awg.ch1.waveform = "w"
        awg.ch1.output_enabled = True
        awg.run()
        assert awg.run_state == 2 and awg.ch1.output_enabled  # queries: the writes have landed
        assert emu.awg.channels[1].output
    assert eventually(lambda: not emu.awg.channels[1].output and emu.awg.run_state == 0)
    assert emu.awg.command_log[-5:] == SHUTDOWN
    awg.close()  # again: harmless


def test_scope_arm_wait_fetch(emu):
    with (
        AWG70002A(emu.awg_resource, timeout_s=1.0) as awg,
        DPO72304SX(emu.scope_resource, timeout_s=1.0) as scope,
    ):
        awg.new_waveform("w", 400)
        m = np.zeros(400, dtype=np.uint8)
        m[5:300] = 64
        awg.upload_waveform("w", np.zeros(400, dtype=np.float32), m)
        awg.ch1.waveform = "w"
        awg.ch1.amplitude_vpp = 0.3
        awg.ch1.run_mode = "TRIGgered"
        awg.ch1.output_enabled = True
        awg.run()
        scope.horizontal_mode = "MANual"
        scope.sample_rate_hz = 50e9
        scope.record_length = 1000
        scope.horizontal_position_pct = 0
        scope.channel(1).scale_v_per_div = 0.035
        scope.channel(1).offset_v = 0.14
        scope.trigger_source = "CH2"
        scope.channel(2).trigger_level_v = 0.5
        scope.stop_after = "SEQuence"
        scope.data_source = "CH1"
        scope.data_encoding = "SRIbinary"
        scope.byte_width = 1
        scope.data_start = 1
        scope.data_stop = 1000
        scope.check_errors()
        pre = scope.read_preamble()
        assert pre.nr_pt == 1000 and pre.xincr == pytest.approx(20e-12)
        n_wfmo = sum(c.startswith("WFMOutpre:") for c in emu.scope.command_log)
        t0 = time.perf_counter()
        scope.arm(timeout_s=1.0)
        assert time.perf_counter() - t0 >= 0.9e-3  # arming time 1 ms: READY only after it
        assert emu.scope.command_log[-1] == "TRIGger:STATE?"
        awg.trigger()
        scope.wait(1.0)
        v = scope.fetch_volts()
        assert v.shape == (1000,) and v.dtype == np.float64
        # quadrature with zero drive: half the peak (0.28 V / 2), within noise
        assert np.mean(v[700:]) == pytest.approx(0.14, abs=0.01)
        assert emu.scope.command_log[-2:] == ["CURVe?", "*ESR?"]
        # scaling cached: WFMOutpre is read again once after the settings changed (it
        # describes the last acquisition), then not per fetch
        n_wfmo = sum(c.startswith("WFMOutpre:") for c in emu.scope.command_log)
        scope.arm(timeout_s=1.0)
        awg.trigger()
        scope.wait(1.0)
        assert scope.fetch_volts().shape == (1000,)
        assert sum(c.startswith("WFMOutpre:") for c in emu.scope.command_log) == n_wfmo
        assert emu.scope.missed_triggers == 0


def test_arm_deadline_expires():
    with (
        running_emulator(EmulatorConfig(arming_time_s=5.0)) as emu,
        DPO72304SX(emu.scope_resource, timeout_s=1.0) as scope,
    ):
        scope.stop_after = "SEQuence"
        t0 = time.monotonic()
        with pytest.raises(InstrumentTimeout, match="TRIGger:STATE.*0.2 s.*ARMED"):
            scope.arm(timeout_s=0.2, interval_s=1e-3)
        assert 0.19 < time.monotonic() - t0 < 2.0  # the 0.2 s deadline, not the 5 s arming
        assert isinstance(InstrumentTimeout("x"), TimeoutError)


def test_opc_deadline_expires_without_trigger(emu):
    with DPO72304SX(emu.scope_resource, timeout_s=2.0) as scope:
        scope.stop_after = "SEQuence"
        scope.arm(timeout_s=1.0)
        t0 = time.monotonic()
        with pytest.raises(InstrumentTimeout, match="no trigger seen"):
            scope.wait(0.3)  # nobody triggers
        assert 0.29 < time.monotonic() - t0 < 1.9  # the 0.3 s deadline, not the 2 s timeout
        assert scope._res.timeout == 2000  # the session's own timeout is restored


def test_reply_delay_beyond_timeout_is_a_timeout(emu):
    emu.awg.faults = FaultConfig(reply_delay_s=2.0)
    awg = AWG70002A(emu.awg_resource, timeout_s=0.2)
    t0 = time.monotonic()
    with pytest.raises(InstrumentTimeout):
        awg.open()
    assert time.monotonic() - t0 < 1.8  # the 0.2 s timeout, not the 2 s reply
    assert not awg.is_open


def test_lost_connection_is_reported(emu):
    awg = AWG70002A(emu.awg_resource, timeout_s=0.3)
    awg.open()
    emu.awg.kill()
    with pytest.raises(InstrumentError):
        for _ in range(3):  # the first write may still land in the socket buffer
            awg.ask("AWGControl:RSTate?")
    awg.close()
    awg.close()
    refused = AWG70002A(emu.awg_resource, timeout_s=0.3)
    with pytest.raises(InstrumentError):
        refused.open()


def test_a_record_block_reads_whole_with_or_without_a_response_header():
    """CURVe? of 12,000 one-byte codes (0x0A bytes among them) read as one block either way."""
    import pyvisa

    from drivers.scpi import read_block
    from sim_backend.emulator.raw_client import RawClient, configure, step
    from tests.conftest import open_visa

    with running_emulator(EmulatorConfig(seed=5)) as emu:
        awg, scope = RawClient(emu.awg_resource), RawClient(emu.scope_resource)
        try:
            configure(awg, scope)
            u = np.random.default_rng(5).uniform(-1, 1, 6000).astype(np.float32)
            raw = np.frombuffer(step(awg, scope, u), dtype=np.int8)
            res = open_visa(pyvisa.ResourceManager("@py"), emu.scope_resource)
            try:
                got = {}
                for header in ("OFF", "ON"):  # ON: the reply is ':CURVE #...'
                    res.write(f"HEADer {header}")
                    res.write("CURVe?")
                    got[header] = read_block(res, "b", False)
                    assert res.query("*IDN?").startswith("TEKTRONIX")  # nothing left unread
            finally:
                res.close()
        finally:
            awg.close()
            scope.close()
    assert np.count_nonzero(raw == 0x0A) > 10  # the termination byte occurs inside the data
    assert np.array_equal(got["OFF"], raw) and np.array_equal(got["ON"], raw)
