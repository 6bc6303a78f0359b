"""The emulated instruments coupled through the optical chain, driven through pyvisa-py."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
import pyvisa
from scipy.optimize import curve_fit

from sim_backend.emulator import EmulatorConfig, running_emulator
from sim_backend.emulator.raw_client import (
    RawClient,
    configure,
    configure_commands,
    first_node_marker,
    float_block,
    step,
)
from sim_backend.optics import OpticalChain
from tests.conftest import open_visa

N_AWG = 6000
RECORD = 13000  # 240 ns input + 12 ns cable delay at 50 GS/s, with margin
LEVELS = 12
HOLD = N_AWG // LEVELS  # AWG samples per staircase step (20 ns)


def _setup(awg, scope, vpp=0.3, record=RECORD, scale=0.03, offset=0.14):
    awg_cmds, scope_cmds = configure_commands(N_AWG, record, vpp, scale, offset)
    for cmd in awg_cmds:
        awg.write(cmd)
    awg.write_binary_values(
        'WLISt:WAVeform:MARKer:DATA "labrl_u",0,6000,', first_node_marker(N_AWG), datatype="B"
    )
    for cmd in scope_cmds:
        scope.write(cmd)
    assert awg.query("SYSTem:ERRor?") == '0,"No error"'
    assert scope.query("*ESR?") == "0"


def _acquire(awg, scope, u):
    awg.write_binary_values(
        'WLISt:WAVeform:DATA "labrl_u",0,6000,', u, datatype="f", is_big_endian=False
    )
    scope.write("ACQuire:STATE ON")
    deadline = time.monotonic() + 2
    while scope.query("TRIGger:STATE?") != "READY":
        assert time.monotonic() < deadline
    awg.write("TRIGger:SEQuence:IMMediate ATRigger")
    assert scope.query("*OPC?") == "1"


def _volts(scope, datatype="b", big_endian=False):
    codes = scope.query_binary_values(
        "CURVe?", datatype=datatype, is_big_endian=big_endian, container=np.array
    )
    pre = scope.query("WFMOutpre?").split(";")
    ymult, yoff, yzero = float(pre[13]), float(pre[14]), float(pre[15])
    return (codes - yoff) * ymult + yzero, pre


def _staircase():
    x = np.linspace(-0.9, 0.9, LEVELS)
    return x, np.repeat(x, HOLD).astype(np.float32)


def test_staircase_recovers_mzm_cos2_transfer(rm):
    with running_emulator(EmulatorConfig(seed=3)) as emu:
        awg, scope = open_visa(rm, emu.awg_resource), open_visa(rm, emu.scope_resource)
        _setup(awg, scope)
        x, u = _staircase()
        _acquire(awg, scope, u)
        volts, pre = _volts(scope)
        assert volts.shape == (RECORD,) and int(pre[6]) == RECORD
        # locate the start from the data: first sample that leaves the idle (quadrature) level
        idle = np.median(volts[:300])
        start = int(np.argmax(np.abs(volts - idle) > 0.02))
        delay_ns = start / 50.0
        assert abs(delay_ns - emu.config.cable_delay_ns) < 0.1
        per = 2 * HOLD  # scope samples per stair (50 GS/s vs 25 GS/s)
        stairs = volts[start : start + LEVELS * per].reshape(LEVELS, per)
        measured = stairs[:, per // 4 : -per // 4].mean(axis=1)
        chain = OpticalChain()
        drive = x * 0.3 / 2 * chain.amplifier_gain  # V at the MZM

        def model(v, peak, v_pi, bias):
            return peak * np.cos(math.pi * v / (2 * v_pi) + bias) ** 2

        (peak, v_pi, bias), _ = curve_fit(model, drive, measured, p0=(0.3, 3.5, -0.7))
        assert v_pi == pytest.approx(chain.v_pi, rel=0.02)
        assert bias == pytest.approx(chain.bias_phase_rad, abs=0.03)
        assert peak == pytest.approx(chain.peak_volts, rel=0.02)
        expected = model(drive, chain.peak_volts, chain.v_pi, chain.bias_phase_rad)
        assert np.max(np.abs(measured - expected)) < 3e-3


def test_encodings_decode_to_the_same_volts_and_marker_on_ch2(rm):
    with running_emulator(EmulatorConfig(seed=4)) as emu:
        awg, scope = open_visa(rm, emu.awg_resource), open_visa(rm, emu.scope_resource)
        _setup(awg, scope)
        _acquire(awg, scope, _staircase()[1])
        ref, _ = _volts(scope)
        scope.write("DATa:ENCdg RIBinary")  # signed big-endian
        raw = scope.query_binary_values("CURVe?", datatype="b", container=np.array)
        np.testing.assert_allclose(_volts(scope)[0], ref)
        scope.write("WFMOutpre:BYT_Nr 2")
        v16, pre = _volts(scope, datatype="h", big_endian=True)
        assert pre[0] == "2" and pre[4] == "MSB"
        np.testing.assert_allclose(v16, ref, atol=1e-12)
        codes16 = scope.query_binary_values(
            "CURVe?", datatype="h", is_big_endian=True, container=np.array
        )
        np.testing.assert_array_equal(codes16, raw.astype(np.int32) * 256)
        scope.write("DATa:ENCdg SRIbinary")  # little-endian
        v16le, pre = _volts(scope, datatype="h")
        assert pre[4] == "LSB"
        np.testing.assert_allclose(v16le, ref, atol=1e-12)
        # unsigned encodings: codes shifted by half the range, YOFf says by how much
        scope.write("DATa:ENCdg RPBinary;:WFMOutpre:BYT_Nr 1")
        vu8, pre = _volts(scope, datatype="B")
        assert pre[3] == "RP"
        np.testing.assert_allclose(vu8, ref, atol=1e-12)
        scope.write("DATa:ENCdg SRPbinary;:WFMOutpre:BYT_Nr 2")
        vu16, _ = _volts(scope, datatype="H")
        np.testing.assert_allclose(vu16, ref, atol=1e-12)
        scope.write("DATa:ENCdg ASCii;:WFMOutpre:BYT_Nr 1")
        ascii_codes = np.array(scope.query("CURVe?").split(","), dtype=int)
        np.testing.assert_array_equal(ascii_codes, raw)
        scope.write("DATa:STARt 101;STOP 200")
        assert len(scope.query("CURVe?").split(",")) == 100
        assert float(scope.query("WFMOutpre:XZEro?")) == pytest.approx(100 / 50e9)
        # CH2 shows the marker: high (1 V) for the first 10 AWG samples = 20 scope samples
        scope.write("DATa:SOUrce CH2;:DATa:ENCdg SRIbinary;:DATa:STARt 1;STOP 100")
        ch2, _ = _volts(scope)
        assert np.all(np.abs(ch2[2:18] - 1.0) < 0.02) and np.all(np.abs(ch2[22:] - 0.0) < 0.02)


def test_codes_clip_at_the_screen_edges(rm):
    with running_emulator(EmulatorConfig(seed=5)) as emu:
        awg, scope = open_visa(rm, emu.awg_resource), open_visa(rm, emu.scope_resource)
        _setup(awg, scope, scale=0.005, offset=0.0)  # 0.14 V idle = 28 divisions: off screen
        _acquire(awg, scope, np.zeros(N_AWG, dtype=np.float32))
        codes = scope.query_binary_values("CURVe?", datatype="b", container=np.array)
        assert np.all(codes == 127)
        scope.write("CH1:POSition -3;:CH1:SCAle 0.1")  # affects the next acquisition only
        volts, pre = _volts(scope)
        assert float(pre[13]) == pytest.approx(0.005 / 25) and float(pre[14]) == 0
        assert np.all(volts <= 5.08 * 0.005 + 1e-12)
        _acquire(awg, scope, np.zeros(N_AWG, dtype=np.float32))
        volts, pre = _volts(scope)
        assert float(pre[14]) == pytest.approx(-75)  # YOFf = 25 codes/div * position
        assert np.median(volts) == pytest.approx(0.14, abs=0.004)


def test_trigger_before_ready_is_missed_then_completes_after_ready(rm):
    with running_emulator(EmulatorConfig(seed=6, arming_time_s=0.3)) as emu:
        awg, scope = (
            open_visa(rm, emu.awg_resource),
            open_visa(rm, emu.scope_resource, timeout_ms=500),
        )
        _setup(awg, scope)
        awg.write_binary_values(
            'WLISt:WAVeform:DATA "labrl_u",0,6000,', _staircase()[1], datatype="f"
        )
        scope.write("ACQuire:STATE ON")
        assert scope.query("TRIGger:STATE?") == "ARMED"
        awg.write("TRIGger:SEQuence:IMMediate ATRigger")  # too early: missed
        assert awg.query("*OPC?") == "1"
        scope.write("*OPC?")
        t0 = time.monotonic()
        with pytest.raises(pyvisa.errors.VisaIOError):
            scope.read()  # the record never comes: the client's timeout fires
        assert time.monotonic() - t0 >= 0.45
        assert emu.scope.missed_triggers == 1
        # the AWG is not frozen while the scope connection blocks in *OPC?
        t0 = time.monotonic()
        assert awg.query("AWGControl:RSTate?") == "1"
        assert time.monotonic() - t0 < 0.4  # far below the scope's 0.5 s wait
        # a second scope connection sees READY; a trigger now completes the acquisition
        other = open_visa(rm, emu.scope_resource)
        deadline = time.monotonic() + 2
        while other.query("TRIGger:STATE?") != "READY":
            assert time.monotonic() < deadline
        awg.write("TRIGger:SEQuence:IMMediate ATRigger")
        assert scope.read() == "1"  # the pending *OPC? answers at last
        assert other.query("TRIGger:STATE?") == "SAVE"
        assert other.query("ACQuire:STATE?") == "0"


def test_acquisition_stopped_from_another_connection_releases_opc(rm):
    with running_emulator(EmulatorConfig(seed=7)) as emu:
        scope = open_visa(rm, emu.scope_resource, timeout_ms=3000)
        scope.write("HEADer OFF;:ACQuire:STOPAfter SEQuence;STATE ON")
        scope.write("*OPC?")
        time.sleep(0.1)
        other = open_visa(rm, emu.scope_resource)
        other.write("ACQuire:STATE OFF")
        assert scope.read() == "1"


def test_awg_waveform_list_run_states_and_delete_stops(rm):
    with running_emulator(EmulatorConfig(seed=8)) as emu:
        awg = open_visa(rm, emu.awg_resource)
        assert awg.query("WLISt:SIZE?") == "0"
        awg.write('WLIS:WAV:NEW "a",100;NEW "b",200')
        assert awg.query("WLIS:LIST?") == '"a","b"'
        assert awg.query('WLIS:WAV:LENG? "b"') == "200"
        assert awg.query("WLIS:WAV:LMIN?;LMAX?;GRAN?") == "1;2000000000;1"
        awg.write('WLIS:WAV:NEW "a",10')  # already exists
        assert awg.query("SYST:ERR?").startswith("-221,")
        awg.write("AWGC:RUN")  # nothing assigned
        assert awg.query("SYST:ERR?").startswith("-221,")
        awg.write('SOUR1:CASS:WAV "nope"')
        assert awg.query("SYST:ERR?").startswith("-224,")
        awg.write('SOUR1:CASS:WAV "a";:SOUR1:RMOD TRIG;:OUTP1 ON;:AWGC:RUN')
        assert awg.query("AWGC:RST?;:SOUR1:RMOD?;:SOUR1:CASS?") == '1;TRIG;"a"'
        awg.write('WLIS:WAV:DATA "a",90,20,' + "#280" + "\x00" * 80)  # beyond the end
        assert awg.query("SYST:ERR?").startswith("-222,")
        bad = np.zeros(10, dtype="<f4")
        bad[3] = 1.5
        awg.write_raw(b'WLIS:WAV:DATA "a",0,10,' + float_block(bad) + b"\n")
        assert awg.query("SYST:ERR?").startswith("-222,")
        good = np.linspace(-1, 1, 10).astype("<f4")
        awg.write_raw(b'WLIS:WAV:DATA "a",5,' + float_block(good) + b"\n")  # size from block
        back = awg.query_binary_values('WLIS:WAV:DATA? "a",5,10', datatype="f", container=np.array)
        np.testing.assert_array_equal(back, good)
        awg.write('WLIS:WAV:DEL "a"')  # playing: the AWG stops, as the instrument does
        assert awg.query("AWGC:RST?;:SOUR1:CASS?;:WLIS:LIST?") == '0;"";"b"'
        awg.write('SOUR1:CASS:WAV "b";:SOUR1:RMOD CONT;:AWGC:RUN')
        assert awg.query("AWGC:RST?") == "2"
        awg.write("AWGC:STOP;:WLIS:WAV:DEL ALL")
        assert awg.query("AWGC:RST?;:WLIS:SIZE?;:SYST:ERR?") == '0;0;0,"No error"'


def test_continuous_play_triggers_the_scope_once_ready(rm):
    with running_emulator(EmulatorConfig(seed=9)) as emu:
        awg, scope = open_visa(rm, emu.awg_resource), open_visa(rm, emu.scope_resource)
        _setup(awg, scope)
        awg.write("AWGControl:STOP;:SOURce1:RMODe CONTinuous;:AWGControl:RUN")
        assert awg.query("AWGControl:RSTate?") == "2"
        scope.write("ACQuire:STATE ON")
        assert scope.query("*OPC?") == "1"  # no AWG trigger needed
        assert emu.awg.plays == 0 and scope.query("ACQuire:NUMACq?") == "1"


def test_average_mode_needs_numavg_triggers(rm):
    with running_emulator(EmulatorConfig(seed=10, arming_time_s=1e-4)) as emu:
        awg, scope = open_visa(rm, emu.awg_resource), open_visa(rm, emu.scope_resource)
        _setup(awg, scope)
        scope.write("ACQuire:MODe AVErage;NUMAVg 4;:WFMOutpre:BYT_Nr 2")
        awg.write_binary_values(
            'WLISt:WAVeform:DATA "labrl_u",0,6000,', np.zeros(N_AWG, np.float32), datatype="f"
        )
        scope.write("ACQuire:STATE ON")
        for i in range(4):
            deadline = time.monotonic() + 2
            while scope.query("TRIGger:STATE?") != "READY":
                assert time.monotonic() < deadline
            assert scope.query("ACQuire:STATE?") == "1"
            awg.write("TRIGger:SEQuence:IMMediate ATRigger")
            assert awg.query("*OPC?") == "1"
            assert scope.query("ACQuire:NUMACq?") == str(i + 1)
        assert scope.query("*OPC?") == "1"
        assert scope.query("ACQuire:STATE?") == "0"
        volts, pre = _volts(scope, datatype="h")
        assert "Average mode" in pre[5]
        noise = np.std(volts[1000:12000])
        chain = OpticalChain()
        assert noise < 0.75 * chain.noise_v  # four averages halve the noise


def test_jitter_moves_the_waveform_by_a_fraction_of_a_sample():
    cfg = EmulatorConfig(seed=11, trigger_jitter_ps=20.0)
    with running_emulator(cfg) as emu:
        awg, scope = RawClient(emu.awg_resource), RawClient(emu.scope_resource)
        configure(awg, scope)
        u = np.where(np.arange(N_AWG) < 3000, -1.0, 1.0).astype(np.float32)
        times = [ev.t_trigger_s for _ in range(20) for ev in _events(emu, awg, scope, u)]
        awg.close()
        scope.close()
    spread_ps = np.std(times) * 1e12
    assert 10 < spread_ps < 35  # 20 ps rms, as configured


def _events(emu, awg, scope, u):
    step(awg, scope, u)
    return emu.scope.record.events


def test_trigger_level_outside_the_marker_swing_never_triggers(rm):
    with running_emulator(EmulatorConfig(seed=12)) as emu:
        awg, scope = (
            open_visa(rm, emu.awg_resource),
            open_visa(rm, emu.scope_resource, timeout_ms=300),
        )
        _setup(awg, scope)
        scope.write("TRIGger:A:LEVel:CH2 1.5;:ACQuire:STATE ON")
        time.sleep(0.01)
        assert scope.query("TRIGger:STATE?") == "READY"
        awg.write("TRIGger:SEQuence:IMMediate ATRigger")
        assert awg.query("*OPC?") == "1"
        assert scope.query("ACQuire:STATE?;:TRIGger:A:LEVel?") == "1;1.5000E+0"
        scope.write("ACQuire:STATE OFF")


def test_servers_run_on_their_own_threads():
    """A blocked *OPC? on the scope does not stop the AWG server from answering."""
    with running_emulator(EmulatorConfig(seed=13)) as emu:
        scope = RawClient(emu.scope_resource)
        scope.write("ACQuire:STOPAfter SEQuence;STATE ON;*OPC?")
        answers = []

        def ask():
            awg = RawClient(emu.awg_resource)
            answers.append(awg.query("*IDN?"))
            awg.close()

        t = threading.Thread(target=ask)
        t.start()
        t.join(2.0)
        assert answers and answers[0].startswith("TEKTRONIX,AWG70002A")
        scope.close()


@pytest.mark.parametrize(
    ("awg_samples", "record", "t0_s"),
    [
        (6194, 15000, 1.2e-9),  # one segment's waveform, the record runs past the play
        (6194, 15000, -5e-9),  # the record starts before the play (idle first)
        (60284, 123000, 3.7e-9),  # ten segments
    ],
)
def test_fused_record_codes_are_the_general_paths_bit_for_bit(awg_samples, record, t0_s):
    """The detector channel's one-pass kernel gives the codes of the numpy path, same noise."""
    from sim_backend.emulator.optical_bench import OpticalBench, Play
    from sim_backend.emulator.scope import Acq, Record, ScopeInstrument, Vertical

    bench = OpticalBench(OpticalChain())
    scope = ScopeInstrument(bench)
    rng = np.random.default_rng(awg_samples)
    nodes = rng.uniform(-0.15, 0.15, awg_samples // 10 + 1)
    volts = np.repeat(nodes, 10)[:awg_samples].astype(np.float32).astype(np.float64)
    play = Play(volts, np.ones(awg_samples, dtype=bool), 25e9, 0.0, False)
    vertical = {c: Vertical(0.035, 0.14, 0.0) for c in (1, 2, 3, 4)}

    def codes() -> np.ndarray:
        return scope.codes(Record(50e9, record, -1e-9, vertical, [Acq(play, t0_s, 5)], False), 1)

    fused = codes()
    general = bench.detector_codes_uniform
    bench.detector_codes_uniform = lambda *a, **k: None  # the numpy path
    try:
        reference = codes()
    finally:
        bench.detector_codes_uniform = general
    assert fused.dtype == reference.dtype == np.int16
    assert np.array_equal(fused, reference)
    assert len(np.unique(fused)) > 50  # a signal with noise, not a constant
