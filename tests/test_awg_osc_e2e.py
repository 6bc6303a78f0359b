"""End to end: `labrl run` / `labrl eval` / `--resume` as subprocesses against the emulator.

The emulator runs in this test process (its servers are threads); the CLI
runs in a child process and reaches it over loopback TCP, as a lab would.
"""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

from sim_backend.emulator import EmulatorConfig, running_emulator
from tests.conftest import LAB_CONFIGS, emulator_addresses, labrl_cmd, only_run_dir, run_labrl

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

RECIPE = LAB_CONFIGS / "cartpole_awg_osc.yaml"


def addresses(emu) -> list[str]:
    """The emulator's addresses, with short timeouts: a dead instrument fails within seconds."""
    return [
        *emulator_addresses(emu),
        "--set", "backend.awg_osc.awg.timeout_s=0.5",
        "--set", "backend.awg_osc.scope.timeout_s=0.5",
        "--set", "backend.awg_osc.retry_delay_s=0.05",
    ]  # fmt: skip


def labrl(*args: str) -> subprocess.CompletedProcess:
    return run_labrl(*args, timeout=120)


def rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "episodes.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def trained(module_emu, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    r = labrl(
        "run", str(RECIPE), *addresses(module_emu), "--episodes", "3", "--quiet", "--out", str(out)
    )
    assert r.returncode == 0, r.stderr
    return only_run_dir(out)


def test_run_three_episodes(module_emu, trained):
    summary = json.loads((trained / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["episodes"] == 3
    assert summary["backend"] == "awg-osc"
    recs = rows(trained)
    assert [int(r["episode"]) for r in recs] == [1, 2, 3]
    for r in recs:
        assert float(r["fetch_ms"]) > 0 and float(r["step_ms"]) >= float(r["upload_ms"])
        assert int(r["retries"]) == 0 and "clipped_samples" in r
    meta = json.loads((trained / "meta.json").read_text())
    assert meta["backend"]["awg_idn"].startswith("TEKTRONIX,AWG70002A")
    assert meta["backend"]["scope_idn"].startswith("TEKTRONIX,DPO72304SX")
    assert meta["backend"]["deterministic"] is False
    assert (trained / "checkpoints").is_dir() and (trained / "rewards.png").exists()
    assert not module_emu.awg.channels[1].output and module_emu.awg.run_state == 0


def test_eval_frozen_weights(module_emu, trained, tmp_path):
    r = labrl(
        "eval", str(trained), "--episodes", "2", *addresses(module_emu),
        "--quiet", "--out", str(tmp_path),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    run_dir = only_run_dir(tmp_path)
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["frozen_weights"] is True and meta["checkpoint_episode"] == 3
    assert len(rows(run_dir)) == 2
    assert not module_emu.awg.channels[1].output


def test_dead_instrument_stops_cleanly_and_the_run_resumes(tmp_path):
    with running_emulator(EmulatorConfig(seed=3)) as emu:
        out = tmp_path / "runs"
        cmd = labrl_cmd("run", str(RECIPE), *addresses(emu))
        cmd += ["--episodes", "60", "--quiet", "--out", str(out), "--set", "run.state_interval_s=0"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                dirs = list(out.glob("*/episodes.csv")) if out.exists() else []
                if dirs and len(dirs[0].read_text().splitlines()) >= 3:  # header + 2 episodes
                    break
                time.sleep(0.05)
            emu.scope.kill()  # mid-run: the scope is gone
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 1, err
        assert "instrument fault" in err and "retries" in err
        run_dir = only_run_dir(out)
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["status"] == "failed"
        assert not emu.awg.channels[1].output and emu.awg.run_state == 0  # output off
        done = len(rows(run_dir))
        assert done >= 2 and (run_dir / "state").is_dir()

        emu.scope.revive()
        r = labrl(
            "run", "--resume", str(run_dir), "--episodes", str(done + 2), *addresses(emu), "--quiet"
        )
        assert r.returncode == 0, r.stderr
        eps = [int(x["episode"]) for x in rows(run_dir)]
        assert eps == list(range(1, done + 3))
        assert json.loads((run_dir / "summary.json").read_text())["status"] == "completed"
        assert not emu.awg.channels[1].output


def test_sigterm_mid_run_leaves_the_output_off(tmp_path):
    with running_emulator(EmulatorConfig(seed=5)) as emu:
        out = tmp_path / "runs"
        cmd = labrl_cmd("run", str(RECIPE), *addresses(emu))
        cmd += ["--episodes", "60", "--quiet", "--out", str(out)]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not emu.awg.channels[1].output:
                time.sleep(0.02)
            time.sleep(0.3)  # inside the episodes now
            assert emu.awg.channels[1].output and proc.poll() is None
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 130
        assert not emu.awg.channels[1].output and emu.awg.run_state == 0
        assert emu.awg.command_log[-5:-2] == [
            "OUTPut1:STATe OFF",
            "OUTPut2:STATe OFF",
            "AWGControl:STOP",
        ]
