"""``labrl emulate --fault``: every fault kind injected from the command line.

Each test starts ``labrl emulate --fault ...`` as a subprocess, reads the
resources it prints and talks to it through pyvisa-py over loopback TCP (or
runs ``labrl run`` against it). Bad fault items exit 2 with one line.
"""

from __future__ import annotations

import contextlib
import os
import re
import selectors
import signal
import subprocess
import time
from collections.abc import Iterator

import numpy as np
import pytest
import pyvisa
import typer
from typer.testing import CliRunner

from drivers.awg70002a import AWG70002A, marker_bytes
from drivers.dpo72304sx import DPO72304SX
from labrl.errors import InstrumentError
from sim_backend.emulator.cli import register
from tests.conftest import LAB_CONFIGS, labrl_cmd, only_run_dir, open_visa, run_labrl

RESOURCE = r"TCPIP0::127\.0\.0\.1::\d+::SOCKET"


@contextlib.contextmanager
def emulate(*faults: str) -> Iterator[tuple[str, str, str]]:
    """``labrl emulate`` with ``--fault`` items: (AWG resource, scope resource, its stdout)."""
    args = [a for f in faults for a in ("--fault", f)]
    proc = subprocess.Popen(
        labrl_cmd("emulate", *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        text, deadline = "", time.monotonic() + 60
        while "scope.resource=" not in text and time.monotonic() < deadline:
            if sel.select(timeout=0.2):
                chunk = os.read(proc.stdout.fileno(), 4096).decode()
                if not chunk:
                    break
                text += chunk
        awg = re.search(rf"AWG70002A:\s+({RESOURCE})", text)
        scope = re.search(rf"DPO72304SX:\s+({RESOURCE})", text)
        assert awg and scope, (text, proc.stderr.read().decode() if proc.poll() else "")
        yield awg.group(1), scope.group(1), text
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def test_drop_after_on_the_awg_and_slow_after_on_the_scope(rm):
    with emulate("awg.drop-after=2", "scope.slow-after=1:1.0") as (awg_res, scope_res, out):
        assert "fault: awg.drop-after=2" in out and "fault: scope.slow-after=1:1.0" in out
        awg = open_visa(rm, awg_res, timeout_ms=1000)
        assert awg.query("*IDN?").startswith("TEKTRONIX,AWG70002A")  # message 1
        awg.write("*CLS")  # message 2: the AWG hangs up after it
        with pytest.raises(pyvisa.errors.VisaIOError):
            awg.query("*IDN?")
        awg.close()
        awg = open_visa(rm, awg_res, timeout_ms=1000)  # one-shot: a new session works
        assert awg.query("WLISt:SIZE?") == "0"
        awg.close()

        scope = open_visa(rm, scope_res, timeout_ms=500)
        t0 = time.monotonic()
        assert scope.query("*IDN?").startswith("TEKTRONIX,DPO72304SX")  # message 1: at once
        assert time.monotonic() - t0 < 0.5
        with pytest.raises(pyvisa.errors.VisaIOError):  # message 2: 1 s late, past 0.5 s
            scope.query("*ESR?")
        scope.timeout = 3000
        assert re.search(r"\d+$", scope.read())  # the late *ESR? reply comes after all
        t0 = time.monotonic()
        assert scope.query("*IDN?").startswith("TEKTRONIX,DPO72304SX")
        assert 0.9 <= time.monotonic() - t0 < 3  # every reply after message 1 is 1 s late
        scope.close()


def test_error_after_on_both_instruments(rm):
    with emulate("awg.error-after=1:-300", "scope.error-after=0:-222") as (awg_res, scope_res, _):
        awg = open_visa(rm, awg_res)
        awg.write("*CLS")  # message 1
        awg.write("CLOCk:SRATe 25e9")  # message 2 "fails" with -300 (and still runs)
        assert awg.query("SYSTem:ERRor:NEXT?") == '-300,"Device-specific error; injected"'
        assert awg.query("SYSTem:ERRor:NEXT?") == '0,"No error"'  # once only
        assert float(awg.query("CLOCk:SRATe?")) == 25e9
        awg.close()
        scope = open_visa(rm, scope_res)
        scope.write("HEADer OFF")  # message 1 "fails" with -222
        assert int(scope.query("*ESR?")) & 16  # EXE: an execution error
        assert scope.query("ALLEv?").endswith('-222,"Data out of range; injected"')  # after PON
        scope.close()


def _capture(awg: AWG70002A, scope: DPO72304SX) -> np.ndarray:
    """One triggered record of the scope (AWG marker 1 on CH2 triggers it)."""
    scope.arm(timeout_s=2.0)
    awg.trigger()
    scope.wait(timeout_s=2.0)
    return scope.fetch_volts()


def test_truncate_after_on_both_instruments(rm):
    with emulate("awg.truncate-after=0", "scope.truncate-after=0") as (awg_res, scope_res, _):
        # the AWG: its one block reply, WLISt:WAVeform:DATA?, is cut in half once
        awg = open_visa(rm, awg_res, timeout_ms=500)
        awg.write('WLISt:WAVeform:NEW "w",1000')
        with pytest.raises(pyvisa.errors.VisaIOError):
            awg.query_binary_values('WLISt:WAVeform:DATA? "w"', datatype="f")
        awg.close()
        awg = open_visa(rm, awg_res, timeout_ms=2000)
        assert len(awg.query_binary_values('WLISt:WAVeform:DATA? "w"', datatype="f")) == 1000
        awg.close()

        # the scope: the first CURVe? of a triggered capture is cut in half once
        with (
            AWG70002A(awg_res, timeout_s=2.0) as awg,
            DPO72304SX(scope_res, timeout_s=0.5) as scope,
        ):
            awg.upload_waveform("w", np.zeros(1000, np.float32), marker_bytes(np.arange(1000) > 5))
            awg.ch1.waveform = "w"
            awg.ch1.run_mode = "TRIGgered"
            awg.ch1.output_enabled = True
            awg.run()
            scope.horizontal_mode = "MANual"
            scope.record_length = 1000
            scope.trigger_source = "CH2"
            scope.channel(2).trigger_level_v = 0.5
            scope.stop_after = "SEQuence"
            scope.data_start, scope.data_stop = 1, 1000
            with pytest.raises(InstrumentError):
                _capture(awg, scope)
            scope.close()
            scope.open()
            assert _capture(awg, scope).shape == (1000,)  # one-shot


def test_slow_awg_mid_run_ends_the_run_with_exit_1_and_the_output_off(tmp_path, rm):
    # the case: every AWG reply after its 300th message takes 2.5 s
    with emulate("awg.slow-after=300:2.5") as (awg_res, scope_res, _):
        out = tmp_path / "runs"
        r = run_labrl(
            "run", str(LAB_CONFIGS / "cartpole_awg_osc.yaml"),
            "--set", f"backend.awg_osc.awg.resource={awg_res}",
            "--set", f"backend.awg_osc.scope.resource={scope_res}",
            "--set", "backend.awg_osc.awg.timeout_s=0.5",
            "--set", "backend.awg_osc.scope.timeout_s=0.5",
            "--set", "backend.awg_osc.retry_delay_s=0.05",
            "--episodes", "40", "--quiet", "--out", str(out),
            timeout=120,
        )  # fmt: skip
        assert r.returncode == 1, r.stderr
        assert "Traceback" not in r.stderr
        assert only_run_dir(out).joinpath("summary.json").exists()
        awg = open_visa(rm, awg_res, timeout_ms=6000)  # its replies are still 2.5 s late
        assert awg.query("OUTPut1:STATe?") == "0"
        assert awg.query("AWGControl:RSTate?") == "0"
        awg.close()


# -- bad fault items: exit 2, one line naming the option and what is expected ---------------
def _app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def main() -> None:
        pass

    register(app)
    return app


@pytest.mark.parametrize(
    "spec, expected",
    [
        ("awg.slow-after=3", r"expected \{awg,scope\}\.slow-after=N:SECONDS"),
        ("awg.slow-after=3:-1", "SECONDS '-1' must be a number >= 0"),
        ("awg.slow-after=3:nan", "SECONDS 'nan' must be a number >= 0"),
        ("awg.drop-after=0", "N must be >= 1"),
        ("awg.drop-after=two", "N 'two' is not a whole number"),
        ("scope.error-after=1:5", "CODE must be -999 to -100"),
        ("scope.error-after=1:x", "CODE 'x' is not an SCPI error code"),
        ("scope.truncate-after=-1", "N must be >= 0"),
        ("laser.drop-after=1", "unknown instrument 'laser'"),
        ("awg.melt=1", "unknown fault 'melt'"),
        ("awg", r"expected \{awg,scope\}\.drop-after=N, "),
    ],
)
def test_bad_fault_item_exits_2_with_one_line(spec, expected):
    result = CliRunner().invoke(_app(), ["emulate", "--fault", spec])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"labrl: error: --fault {spec}: "), lines
    assert re.search(expected, lines[0]), lines[0]


def test_the_same_fault_twice_is_refused():
    args = ["emulate", "--fault", "awg.drop-after=3", "--fault", "awg.drop-after=5"]
    result = CliRunner().invoke(_app(), args)
    assert result.exit_code == 2
    assert "awg.drop-after is given twice" in result.output


def test_help_documents_every_fault_kind():
    result = CliRunner().invoke(_app(), ["emulate", "--help"])
    text = " ".join(result.output.replace("│", " ").split())
    for kind in ("drop-after=N", "slow-after=N:SECONDS", "error-after=N:CODE", "truncate-after=N"):
        assert kind in text
