"""The AWG's safe shutdown: output OFF is the first message on every path, then verified.

Against the emulator through pyvisa-py over loopback TCP: a slow AWG (replies
past the timeout), a dropped connection, no session at all, and whole
``labrl run`` subprocesses that end on a slow AWG or on Ctrl-C while a reply
is pending. What the AWG received is read from the emulator's
``command_log``, its state from its model.
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.awg70002a import AWG70002A, OutputNotVerified
from drivers.awg_osc import AwgOscBackend
from drivers.scpi import InstrumentTimeout
from labrl.errors import InstrumentError
from labrl.recipe import validate_recipe
from sim_backend.emulator import FaultConfig
from tests.conftest import (
    LAB_CONFIGS,
    emulator_addresses,
    labrl_cmd,
    only_run_dir,
    read_summary,
    run_labrl,
    shutdown_messages,
)

RECIPE = LAB_CONFIGS / "cartpole_awg_osc.yaml"

#: What the AWG receives at a shutdown on a session that can carry it.
SHUTDOWN = [
    "OUTPut1:STATe OFF",
    "OUTPut2:STATe OFF",
    "AWGControl:STOP",
    "OUTPut1:STATe?",
    "OUTPut2:STATe?",
]


def playing_awg(emu, timeout_s: float = 0.5) -> AWG70002A:
    awg = AWG70002A(emu.awg_resource, timeout_s=timeout_s)
    awg.open()
    awg.new_waveform("w", 100)
    awg.ch1.waveform = "w"
    awg.ch1.output_enabled = True
    awg.run()
    assert awg.ch1.output_enabled and emu.awg.channels[1].output  # a query: the writes landed
    return awg


def eventually(condition, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def test_slow_reply_pending_off_goes_first_and_is_verified(emu):
    awg = playing_awg(emu)
    n = len(emu.awg.command_log)
    emu.awg.faults = FaultConfig(reply_delay_s=1.0)  # every reply from now on, past the timeout
    with pytest.raises(InstrumentTimeout):
        awg.run_state  # noqa: B018 - a query whose reply is still owed
    awg.safe_shutdown(verify_timeout_s=6.0)
    # no query before the OFF; the late RSTate? reply is read and dropped before the read-back
    assert emu.awg.command_log[n:] == ["AWGControl:RSTate?", *SHUTDOWN]
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0
    assert awg.enabled_channels == set()
    awg.close()


def test_slow_read_back_past_its_deadline_says_so_but_the_output_is_off(emu):
    awg = playing_awg(emu)
    n = len(emu.awg.command_log)
    emu.awg.faults = FaultConfig(reply_delay_s=2.0)
    t0 = time.monotonic()
    with pytest.raises(OutputNotVerified, match=r"^AWG output could not be verified off: .*"):
        awg.safe_shutdown(verify_timeout_s=1.0)
    assert time.monotonic() - t0 < 6
    with pytest.raises(OutputNotVerified, match="switch it off at the instrument"):
        awg.safe_shutdown(verify_timeout_s=0.5)
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0
    assert emu.awg.command_log[n] == "OUTPut1:STATe OFF"
    # two sessions per call, their messages interleaved (and some still queued): count them
    assert eventually(lambda: emu.awg.command_log[n:].count("AWGControl:STOP") == 4)
    assert emu.awg.command_log[n:].count("OUTPut1:STATe OFF") == 4
    awg.close()


def test_ctrl_c_during_the_shutdown_waits_for_its_end_then_interrupts(emu):
    """A Ctrl-C while the sequence waits on a slow read-back is held (labrl.signals):
    every message of the shutdown is sent and the outputs are verified off, then the
    KeyboardInterrupt comes."""
    import os
    import threading

    awg = playing_awg(emu, timeout_s=3.0)
    n = len(emu.awg.command_log)
    emu.awg.faults = FaultConfig(reply_delay_s=0.5)  # the read-back takes a second

    def ctrl_c_once_off_was_sent():
        if eventually(lambda: "OUTPut1:STATe OFF" in emu.awg.command_log[n:]):
            os.kill(os.getpid(), signal.SIGINT)

    sender = threading.Thread(target=ctrl_c_once_off_was_sent)
    sender.start()
    with pytest.raises(KeyboardInterrupt):
        awg.safe_shutdown(verify_timeout_s=6.0)
    sender.join()
    assert emu.awg.command_log[n:] == SHUTDOWN  # nothing cut short, nothing twice
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0
    assert awg.enabled_channels == set()  # read back as off before the interrupt
    awg.close()


def test_dropped_connection_off_is_the_first_message_of_the_fresh_session(emu):
    awg = playing_awg(emu)
    emu.awg.faults = FaultConfig(drop_after_commands=1)
    awg.sample_rate_hz = 25e9  # the AWG hangs up after this message
    assert eventually(lambda: emu.awg.command_log[-1] == "CLOCk:SRATe 25000000000")
    n = len(emu.awg.command_log)
    awg.safe_shutdown(verify_timeout_s=3.0)
    log = emu.awg.command_log[n:]
    assert log[0] == "OUTPut1:STATe OFF" and "*IDN?" not in log
    assert shutdown_messages(emu.awg) == SHUTDOWN
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0
    awg.close()


def test_no_session_a_fresh_one_sends_off_before_anything(emu):
    awg = playing_awg(emu)
    awg.close()  # e.g. a reconnect that failed: no session, the output still on
    n = len(emu.awg.command_log)
    awg.safe_shutdown()
    assert emu.awg.command_log[n:] == SHUTDOWN
    assert not emu.awg.channels[1].output
    awg.close()


def backend_for(emu, **awg) -> AwgOscBackend:
    recipe = validate_recipe(
        {
            "backend": {
                "kind": "awg-osc",
                "awg_osc": {
                    "awg": {"resource": emu.awg_resource, "timeout_s": 0.5, **awg},
                    "scope": {"resource": emu.scope_resource, "timeout_s": 0.5},
                    "retry_delay_s": 0.01,
                    "retries": 1,
                },
            }
        },
        "<test>",
    )
    return AwgOscBackend.from_recipe(recipe, np.random.default_rng(0))


def test_backend_close_on_a_slow_awg_raises_once_output_off(emu):
    backend = backend_for(emu, off_verify_timeout_s=0.8)
    backend.open()
    backend.respond(np.zeros(600))
    emu.awg.faults = FaultConfig(reply_delay_s=2.0)
    with pytest.raises(InstrumentError, match="after 1 retries: reconnect failed"):
        backend.respond(np.zeros(600))
    with pytest.raises(OutputNotVerified, match="could not be verified off"):
        backend.close()
    backend.close()  # twice: nothing more
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0
    assert not backend.awg.is_open and not backend.scope.is_open


def test_backend_close_of_an_awg_never_reached_does_not_raise(emu):
    port = emu.awg.port
    emu.awg.kill()
    backend = backend_for(emu)
    with pytest.raises(InstrumentError, match="refused"):
        backend.open()
    backend.close()  # nothing was switched on: nothing to verify
    assert backend.resources() == [emu.awg_resource, emu.scope_resource]
    assert f"::{port}::" in emu.awg_resource


def run_args(emu, out: Path, *more: str) -> list[str]:
    return [
        "run", str(RECIPE), *emulator_addresses(emu),
        "--set", "backend.awg_osc.awg.timeout_s=0.5",
        "--set", "backend.awg_osc.scope.timeout_s=0.5",
        "--set", "backend.awg_osc.retry_delay_s=0.05",
        "--set", "run.state_interval_s=0",
        "--episodes", "40", "--quiet", "--out", str(out), *more,
    ]  # fmt: skip


@pytest.mark.parametrize("verify_s", [1.0, 8.0], ids=["unverified", "verified"])
def test_run_on_an_awg_that_turns_slow_ends_with_exit_1_and_output_off(emu, tmp_path, verify_s):
    # every reply after the 150th AWG message (mid-run) takes 2.5 s, past the 0.5 s timeout
    emu.awg.faults = FaultConfig(reply_delay_s=2.5, delay_after_commands=150)
    out = tmp_path / "runs"
    r = run_labrl(
        *run_args(emu, out, "--set", f"backend.awg_osc.awg.off_verify_timeout_s={verify_s}"),
        timeout=120,
    )
    assert r.returncode == 1, r.stderr
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0
    said = [line for line in r.stderr.splitlines() if "could not be verified off" in line]
    if verify_s < 2.5:  # the read-back cannot come in time: one line says so
        # one line: the step's fault, then the unverified output, then the run directory
        assert len(said) == 1 and "switch it off at the instrument" in said[0], r.stderr
        assert said[0].startswith("labrl: error: instrument fault: awg-osc: step failed")
    else:
        assert said == [] and "instrument fault" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    run_dir = only_run_dir(out)
    assert read_summary(run_dir)["status"] == "failed"
    assert (run_dir / "episodes.csv").exists() and (run_dir / "state").is_dir()


def test_ctrl_c_twice_while_an_awg_reply_is_pending_leaves_the_output_off(emu, tmp_path):
    # replies turn slow (1.5 s) mid-run under a 10 s timeout: the run waits inside a read
    emu.awg.faults = FaultConfig(reply_delay_s=1.5, delay_after_commands=150)
    out = tmp_path / "runs"
    args = run_args(emu, out, "--set", "backend.awg_osc.awg.timeout_s=10")
    args += ["--set", "backend.awg_osc.awg.off_verify_timeout_s=8"]
    proc = subprocess.Popen(labrl_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert eventually(lambda: len(emu.awg.command_log) > 152, timeout_s=60)
        n = len(emu.awg.command_log)
        proc.send_signal(signal.SIGINT)
        # an impatient second Ctrl-C while the outputs go off: held until they are off
        assert eventually(lambda: "OUTPut1:STATe OFF" in emu.awg.command_log[n:], timeout_s=30)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err.decode()
    assert "SIGINT held until" in err.decode()  # the user is told why it did not stop at once
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0
    # the shutdown: its five messages in order on one session (a fresh one if the signal
    # came mid-message), nothing after them. Before it, only what the client had sent when
    # the signal came: the step's data write and its error query, waiting for the slow
    # reply. The emulator serves each session on its own thread, so a message of the
    # interrupted session may be logged after the fresh session's first OFF. No message
    # of another step, no reconnect (*IDN?).
    log = emu.awg.session_log[n:]
    first_off = next(k for k, (_, m) in enumerate(log) if m == "OUTPut1:STATe OFF")
    off_session = log[first_off][0]
    shutdown = [m for k, (s, m) in enumerate(log) if s == off_session and k >= first_off]
    in_flight = [m for k, (s, m) in enumerate(log) if s != off_session or k < first_off]
    assert shutdown == SHUTDOWN, log
    assert len(in_flight) <= 2 and "*IDN?" not in [m for _, m in log], log
    assert all(m.startswith("WLISt:WAVeform:DATA") or m == "SYSTem:ERRor:NEXT?" for m in in_flight)
    if len(in_flight) == 2:
        assert in_flight[0].startswith("WLISt:WAVeform:DATA"), log
        assert in_flight[1] == "SYSTem:ERRor:NEXT?", log


def test_resource_manager_closed_underneath_a_fresh_session_still_switches_off(emu):
    import pyvisa

    awg = playing_awg(emu)
    pyvisa.ResourceManager("@py").close()  # PyVISA's one manager per library: the driver's too
    awg.safe_shutdown(verify_timeout_s=3.0)
    assert not emu.awg.channels[1].output and emu.awg.run_state == 0
    assert shutdown_messages(emu.awg) == SHUTDOWN
    awg.close()
