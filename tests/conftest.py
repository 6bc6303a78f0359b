"""Shared fixtures: a CLI runner, quick recipes, run-directory helpers, the emulator."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import pyvisa

ROOT = Path(__file__).resolve().parents[1]
LAB_CONFIGS = ROOT / "lab_configs"

#: A short, noise-free CartPole recipe for fast CLI tests.
QUICK = [
    "--set",
    "backend.sim.noise_std=0.0",
    "--set",
    "run.state_interval_s=0",
]


def labrl_cmd(*args: str) -> list[str]:
    """The installed console script, as a user runs it."""
    return [sys.executable, "-m", "labrl.cli", *args]


def run_labrl(*args: str, timeout: float = 240, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(
        labrl_cmd(*args), capture_output=True, text=True, timeout=timeout, env=env, **kw
    )


def only_run_dir(parent: Path) -> Path:
    dirs = [p for p in parent.iterdir() if p.is_dir()]
    assert len(dirs) == 1, dirs
    return dirs[0]


def read_summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


@pytest.fixture
def out(tmp_path: Path) -> Path:
    d = tmp_path / "runs"
    return d


@pytest.fixture
def rm():
    """A pyvisa-py resource manager (real sockets, no VISA mock)."""
    manager = pyvisa.ResourceManager("@py")
    yield manager
    manager.close()


def open_visa(rm, resource: str, timeout_ms: int = 2000):
    """Open an emulated instrument's SOCKET resource with newline terminations."""
    return rm.open_resource(
        resource, read_termination="\n", write_termination="\n", timeout=timeout_ms
    )


@pytest.fixture
def emulator_config():
    """The emulator's settings for the ``emu`` fixture; override it in a module to change them."""
    from sim_backend.emulator import EmulatorConfig

    return EmulatorConfig(seed=0)


@pytest.fixture
def emu(emulator_config):
    """Both emulated instruments listening on loopback TCP for one test (pyvisa-py reaches them
    over a real socket)."""
    from sim_backend.emulator import running_emulator

    with running_emulator(emulator_config) as handle:
        yield handle


@pytest.fixture(scope="module")
def module_emu():
    """One emulator (default settings, seed 0) shared by the tests of a module, for
    module-scoped fixtures that train once and several tests that read the result."""
    from sim_backend.emulator import EmulatorConfig, running_emulator

    with running_emulator(EmulatorConfig(seed=0)) as handle:
        yield handle


def emulator_addresses(emu) -> list[str]:
    """``--set`` options that point an ``awg-osc`` recipe at a running emulator."""
    return [
        "--set",
        f"backend.awg_osc.awg.resource={emu.awg_resource}",
        "--set",
        f"backend.awg_osc.scope.resource={emu.scope_resource}",
    ]


def shutdown_messages(server) -> list[str]:
    """The messages of the session that sent the last ``OUTPut1:STATe OFF``, from it on.

    The emulator serves each session on its own thread, so on a loaded machine a
    closed session's last buffered message (say a reconnect's ``*CLS``) may run
    in between; what one session sent is its own order.
    """
    log = list(server.session_log)
    last = max(k for k, (_, m) in enumerate(log) if m == "OUTPut1:STATe OFF")
    session = log[last][0]
    return [m for s, m in log[last:] if s == session]
