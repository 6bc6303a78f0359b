"""Fault injection, dead instruments and the loopback-only default of the emulator."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from sim_backend.emulator import EmulatorConfig, FaultConfig, running_emulator
from sim_backend.emulator.raw_client import RawClient, configure, step


def test_faults_are_off_by_default():
    cfg = EmulatorConfig()
    assert cfg.awg_faults == FaultConfig() == cfg.scope_faults
    f = FaultConfig()
    assert (f.reply_delay_s, f.drop_after_commands, f.inject_error, f.truncate_next_block) == (
        0.0,
        None,
        None,
        False,
    )
    with pytest.raises(ValueError):
        FaultConfig(reply_delay_s=-1)


def test_reply_delay():
    with running_emulator(EmulatorConfig(awg_faults=FaultConfig(reply_delay_s=1.0))) as emu:
        c = RawClient(emu.awg_resource)
        t0 = time.monotonic()
        assert c.query("*IDN?").startswith("TEKTRONIX")
        assert time.monotonic() - t0 >= 1.0
        c.close()
        emu.awg.faults = FaultConfig()  # off again at run time
        c = RawClient(emu.awg_resource)
        t0 = time.monotonic()
        c.query("*IDN?")
        assert time.monotonic() - t0 < 0.8  # not the 1 s delay
        c.close()


def test_drop_connection_after_n_commands_then_reconnect():
    with running_emulator() as emu:
        emu.scope.faults = FaultConfig(drop_after_commands=3)
        c = RawClient(emu.scope_resource, timeout_s=2)
        c.write("HEADer OFF")
        assert c.query("*IDN?").startswith("TEKTRONIX")
        assert c.query("HEADer?") == "0"  # third message: answered, then the line goes dead
        with pytest.raises((ConnectionError, OSError)):
            c.query("*IDN?")
        c.close()
        c = RawClient(emu.scope_resource, timeout_s=2)  # one-shot: a new connection works
        assert c.query("*IDN?").startswith("TEKTRONIX")
        assert emu.scope.command_log[:3] == ["HEADer OFF", "*IDN?", "HEADer?"]
        c.close()


def test_injected_error_shows_in_both_error_mechanisms():
    with running_emulator() as emu:
        awg = RawClient(emu.awg_resource)
        awg.write("*CLS")
        emu.awg.faults = FaultConfig(inject_error=(-300, "Device-specific error; injected"))
        awg.write("CLOCk:SRATe 25e9")  # the command still runs
        assert awg.query("SYSTem:ERRor?") == '-300,"Device-specific error; injected"'
        assert awg.query("SYSTem:ERRor?") == '0,"No error"'  # once only
        scope = RawClient(emu.scope_resource)
        scope.write("*CLS;HEADer OFF")
        emu.scope.faults = FaultConfig(inject_error=(-300, "Device-specific error; injected"))
        scope.write("CH1:SCAle 0.05")
        assert scope.query("*ESR?") == "8"  # DDE
        assert scope.query("ALLEv?") == '-300,"Device-specific error; injected"'
        assert scope.query("CH1:SCAle?") == "50.0000E-3"
        awg.close()
        scope.close()


def test_truncated_block_reply_then_recovery():
    with running_emulator() as emu:
        awg, scope = RawClient(emu.awg_resource), RawClient(emu.scope_resource, timeout_s=0.5)
        configure(awg, scope)
        step(awg, scope, np.zeros(6000, np.float32))
        emu.scope.faults = FaultConfig(truncate_next_block=True)
        with pytest.raises(TimeoutError):
            scope.query_block("CURVe?")  # the header promises 12000 bytes; 6000 come
        assert len(scope.buf) < 12000
        scope.close()
        scope = RawClient(emu.scope_resource, timeout_s=2)
        assert len(scope.query_block("CURVe?")) == 12000  # one-shot
        awg.close()
        scope.close()


def test_kill_refuses_connections_and_revive_listens_on_the_same_port():
    with running_emulator() as emu:
        port = emu.awg.port
        c = RawClient(emu.awg_resource)
        c.write('WLIS:WAV:NEW "x",10')
        assert c.query("WLIS:SIZE?") == "1"
        emu.awg.kill()
        with pytest.raises((ConnectionError, OSError)):
            c.query("*IDN?")
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", port), timeout=1)
        emu.awg.revive()
        assert emu.awg.port == port
        c = RawClient(emu.awg_resource)
        assert c.query("WLIS:SIZE?") == "0"  # power-cycled: empty waveform list
        assert c.query("*ESR?") == "128"  # PON
        c.close()


def test_listens_on_loopback_only_by_default():
    # checked from the socket and from the kernel's table, without touching any other address
    with running_emulator() as emu:
        for server in (emu.awg, emu.scope):
            assert server._lsock.getsockname()[0] == "127.0.0.1"
            assert server.resource.startswith("TCPIP0::127.0.0.1::")
            # the kernel's table of listening sockets agrees (0100007F = 127.0.0.1)
            entry = f"0100007F:{server.port:04X}"
            with open("/proc/net/tcp") as f:
                rows = [line.split() for line in f.readlines()[1:]]
            listening = [
                r[1] for r in rows if r[3] == "0A" and r[1].endswith(f":{server.port:04X}")
            ]
            assert listening == [entry]


# -- faults after the N-th message (what `labrl emulate --fault` sets) -----------------------
def test_reply_delay_after_n_messages(emu, rm):
    from tests.conftest import open_visa

    emu.awg.faults = FaultConfig(reply_delay_s=1.0, delay_after_commands=2)
    awg = open_visa(rm, emu.awg_resource)
    times = []
    for _ in range(4):
        t0 = time.monotonic()
        awg.query("*OPC?")
        times.append(time.monotonic() - t0)
    assert max(times[:2]) < 0.8 and min(times[2:]) >= 1.0, times
    awg.close()


def test_error_after_n_messages_is_queued_with_the_next_one(emu, rm):
    from tests.conftest import open_visa

    awg = open_visa(rm, emu.awg_resource)
    error = (-300, "Device-specific error")
    emu.awg.faults = FaultConfig(inject_error=error, error_after_commands=2)
    awg.write("*CLS")
    assert awg.query("SYSTem:ERRor:NEXT?") == '0,"No error"'  # messages 1 and 2: none yet
    awg.write("CLOCk:SRATe 25e9")  # message 3 "fails" (and runs)
    assert awg.query("SYSTem:ERRor:NEXT?") == '-300,"Device-specific error"'
    assert awg.query("SYSTem:ERRor:NEXT?") == '0,"No error"'
    awg.close()


def test_truncate_after_n_messages_cuts_the_first_block_after_them(emu, rm):
    import pyvisa

    from tests.conftest import open_visa

    awg = open_visa(rm, emu.awg_resource, timeout_ms=500)
    awg.write('WLISt:WAVeform:NEW "w",100')
    assert awg.query("*OPC?") == "1"  # a query: the write has landed before the faults are set
    emu.awg.faults = FaultConfig(truncate_next_block=True, truncate_after_commands=1)
    query = 'WLISt:WAVeform:DATA? "w"'
    assert len(awg.query_binary_values(query, datatype="f")) == 100  # message 1: whole
    with pytest.raises(pyvisa.errors.VisaIOError):
        awg.query_binary_values(query, datatype="f")  # message 2: cut in half
    awg.close()


def test_fault_items_map_onto_the_config():
    from sim_backend.emulator.faults import faults_from_specs

    faults = faults_from_specs(
        ["awg.slow-after=300:2.5", "awg.drop-after=7", "scope.error-after=4:-222"]
    )
    assert faults["awg"] == FaultConfig(
        reply_delay_s=2.5, delay_after_commands=300, drop_after_commands=7
    )
    assert faults["scope"] == FaultConfig(
        inject_error=(-222, "Data out of range; injected"), error_after_commands=4
    )
    assert faults_from_specs([]) == {"awg": FaultConfig(), "scope": FaultConfig()}
    with pytest.raises(ValueError):
        FaultConfig(delay_after_commands=-1)
