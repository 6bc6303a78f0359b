"""Shared fixtures: a CLI runner, quick recipes, run-directory helpers."""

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
