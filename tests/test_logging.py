"""Global options: `--version`, `--log-level`, `--log-file` (SCPI traffic at debug, retries at
warning), through the console script against the emulator."""

from __future__ import annotations

import contextlib
import csv
import os
import re
import subprocess
import threading
from importlib.metadata import version
from pathlib import Path

from conftest import LAB_CONFIGS, emulator_addresses, labrl_cmd, only_run_dir, run_labrl

from sim_backend.emulator import EmulatorConfig, FaultConfig, running_emulator

RECIPE = str(LAB_CONFIGS / "cartpole_awg_osc.yaml")
#: One step's traffic: data region upload, arm, trigger, wait, fetch (drivers/awg_osc.py).
STEP = [
    r'AWG70002A << WLISt:WAVeform:DATA "labrl_u",162,6000,#<6000 values, 24000 bytes>',
    r"DPO72304SX << ACQuire:STATE ON",
    r"AWG70002A << TRIGger:SEQuence:IMMediate ATRigger",
    r"DPO72304SX << \*OPC\?",
    r"DPO72304SX << CURVe\?",
    r"DPO72304SX >> #<15000 values, 15000 bytes>",
]
FILE_LINE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3} (DEBUG|INFO|WARNING|ERROR) +\S+: ")


def test_version():
    r = run_labrl("--version")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"labrl {version('labrl')}"


def test_bad_log_level_and_log_file_exit_2_with_one_line(tmp_path: Path):
    r = run_labrl("--log-level", "loud", "validate", str(LAB_CONFIGS / "cartpole_sim.yaml"))
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [
        "labrl: error: --log-level 'loud': expected one of debug, info, warning, error"
    ]
    bad = tmp_path / "no" / "such" / "dir" / "x.log"
    r = run_labrl("--log-file", str(bad), "validate", str(LAB_CONFIGS / "cartpole_sim.yaml"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert f"--log-file {bad}: cannot open it" in r.stderr
    assert not bad.parent.exists()


def run_on_terminal(*args: str, timeout: float = 120) -> tuple[int, str]:
    """Run labrl with stderr on a pseudo-terminal (as in a lab's shell); (exit code, stderr)."""
    master, slave = os.openpty()
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "COLUMNS": "250", "TERM": "xterm"}
    proc = subprocess.Popen(labrl_cmd(*args), stdout=subprocess.DEVNULL, stderr=slave, env=env)
    os.close(slave)
    chunks: list[bytes] = []

    def drain() -> None:
        with contextlib.suppress(OSError):  # EIO once the child has closed the terminal
            while data := os.read(master, 65536):
                chunks.append(data)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    code = proc.wait(timeout=timeout)
    reader.join(timeout=10)
    os.close(master)
    return code, re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", b"".join(chunks).decode(errors="replace"))


def test_debug_on_a_terminal_is_richs_handler(emu, tmp_path: Path):
    args = ["run", RECIPE, *emulator_addresses(emu), "--episodes", "1", "--quiet"]
    code, err = run_on_terminal("--log-level", "debug", *args, "--out", str(tmp_path / "runs"))
    assert code == 0, err
    assert re.search(r"\d\d:\d\d:\d\d DEBUG +AWG70002A << \*IDN\?", err)  # time, level columns
    for pattern in STEP:
        assert re.search(r"DEBUG +" + pattern, err), pattern


def test_debug_prints_each_steps_scpi_commands_and_the_file_gets_them(emu, tmp_path: Path):
    out, log_file = tmp_path / "runs", tmp_path / "labrl.log"
    args = ["run", RECIPE, *emulator_addresses(emu), "--episodes", "1", "--quiet"]
    r = run_labrl("--log-level", "debug", "--log-file", str(log_file), *args, "--out", str(out))
    assert r.returncode == 0, r.stderr
    for pattern in STEP:  # stderr is a pipe here: whole plain lines
        assert re.search(r"^DEBUG drivers\.scpi: " + pattern, r.stderr, re.M), pattern
    lines = log_file.read_text().splitlines()
    assert lines and all(FILE_LINE.match(line) for line in lines), lines[:3]
    assert not any("\x1b[" in line for line in lines)  # plain text, no terminal colours
    text = "\n".join(lines)
    for pattern in STEP:
        assert re.search(pattern, text), pattern
    # One capture per respond() (each env step, each episode's first observation) and
    # three for the delay measured at open: the log holds every step, not a sample.
    with open(only_run_dir(out) / "episodes.csv", newline="") as fh:
        (episode,) = list(csv.DictReader(fh))
    fetches = [line for line in lines if line.endswith("DPO72304SX << CURVe?")]
    assert len(fetches) == int(episode["steps"]) + 1 + 3
    # No waveform bytes in the log: blocks appear by their size only.
    assert max(len(line) for line in lines) < 300


def test_default_level_shows_no_traffic(emu, tmp_path: Path):
    log_file = tmp_path / "labrl.log"
    args = ["run", RECIPE, *emulator_addresses(emu), "--episodes", "1", "--quiet"]
    r = run_labrl("--log-file", str(log_file), *args, "--out", str(tmp_path / "runs"))
    assert r.returncode == 0, r.stderr
    assert "CURVe?" not in r.stderr and "CURVe?" not in log_file.read_text()
    assert "WARNING drivers.awg_osc: awg-osc: no calibration file" in log_file.read_text()


def test_retries_and_reconnects_are_warnings(tmp_path: Path):
    log_file = tmp_path / "labrl.log"
    # The scope drops its connection after its 150th message, in the middle of the episode.
    cfg = EmulatorConfig(seed=0, scope_faults=FaultConfig(drop_after_commands=150))
    with running_emulator(cfg) as emu:
        r = run_labrl(
            "--log-level", "warning", "--log-file", str(log_file),
            "run", RECIPE, *emulator_addresses(emu), "--episodes", "1", "--quiet",
            "--set", "backend.awg_osc.retry_delay_s=0.05", "--out", str(tmp_path / "runs"),
        )  # fmt: skip
    assert r.returncode == 0, r.stderr
    text = log_file.read_text()
    assert re.search(r"WARNING drivers\.awg_osc: awg-osc: .*reconnecting \(retry 1\)", text)
    assert "reconnecting (retry 1)" in r.stderr
    # no message traffic (DEBUG): the retry's warning may name the query it timed out on
    # (on a loaded machine the drop shows as a timeout), but no step's commands appear
    assert " DEBUG " not in text and " INFO " not in text
    assert "ACQuire:STATE" not in text and "WLISt:WAVeform:DATA" not in text
