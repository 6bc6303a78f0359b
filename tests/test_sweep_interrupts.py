"""Sweeps stopped by Ctrl-C, SIGTERM and SIGKILL: the lock, what is recorded, the re-run."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from labrl.cli import app
from labrl.errors import LockedError
from labrl.recipe import load_recipe
from labrl.sweep import plan_sweep, run_sweep
from labrl.sweep import trial as trial_module
from labrl.sweep.orchestrate import SweepLock
from tests.conftest import ROOT

#: Small, noise-free CartPole trials (50 nodes) that learn and save their state every episode.
SETS = ["backend.sim.noise_std=0.0", "run.state_interval_s=0", "agent.learn_start=40"]
SETS += ["reservoir.nodes=50", "agent.batch=8", "agent.memory=500"]


def sweep_process(out: Path, *args: str) -> subprocess.Popen:
    """``labrl sweep`` in its own process, as a user starts it."""
    sets = [a for s in SETS for a in ("--set", s)]
    cmd = [sys.executable, "-m", "labrl.cli", "sweep", "--out", str(out), "--quiet", *sets, *args]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def wait_for_episodes(proc: subprocess.Popen, out: Path, n: int, timeout: float = 180) -> None:
    """Until some trial of ``out`` has recorded ``n`` episodes (the sweep still running)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        for f in out.glob("trials/*/episodes.csv"):
            if len(f.read_text().splitlines()) > n:
                return
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"no trial of {out} reached {n} episodes in {timeout} s")


def episodes(run_dir: Path) -> list[list[str]]:
    """The first four columns of episodes.csv (episode, return, steps, epsilon)."""
    with open(run_dir / "episodes.csv", newline="") as fh:
        return [row[:4] for row in csv.reader(fh)]


def rows(out: Path) -> list[dict[str, str]]:
    if not (out / "trials.csv").exists():
        return []
    with open(out / "trials.csv", newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stopped_sweep_exits_130_releases_its_lock_and_resumes(tmp_path, sig):
    out = tmp_path / "s"
    # episodes enough for hours: a signal the sweep lost shows as a timeout, never as exit 0
    proc = sweep_process(out, "--trials", "2", "--episodes", "10000000", "--workers", "0")
    wait_for_episodes(proc, out, 3)
    # while it runs, the lock names its holder and refuses a second sweep
    second = CliRunner().invoke(app, ["sweep", "--out", str(out), "--workers", "0", "--quiet"])
    assert second.exit_code == 2, second.output
    assert f"another labrl sweep is running there (pid {proc.pid} on " in second.output
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "run the same command to resume" in err
    assert not (out / ".sweep.lock").exists()
    assert [r for r in rows(out) if r["status"] != "completed"] == []  # nothing half-recorded
    # the stopped trial resumes from its state on the same command; the lock can be taken
    plan = plan_sweep(None, [], out, trials=2, sets=SETS, episodes=10000000)
    stopped = plan.trials[0]
    rec = load_recipe(stopped.recipe, stopped.overrides)
    assert trial_module.prepare_run_dir(rec, stopped)[1] == trial_module.RESUME
    assert len(episodes(Path(stopped.run_dir))) > 3
    with SweepLock(out):
        assert (out / ".sweep.lock").read_text().startswith(f"pid {os.getpid()} on ")
    assert not (out / ".sweep.lock").exists()


def test_a_killed_lockstep_sweep_run_again_gives_the_uninterrupted_episodes(tmp_path):
    args = ["--trials", "4", "--episodes", "40", "--workers", "0", "--lockstep", "4"]
    killed = tmp_path / "killed"
    proc = sweep_process(killed, *args)
    wait_for_episodes(proc, killed, 3)
    proc.kill()  # SIGKILL: no cleanup at all, the lock file stays behind
    proc.communicate(timeout=60)
    assert (killed / ".sweep.lock").exists()
    assert not all((d / "summary.json").exists() for d in (killed / "trials").iterdir())

    again = plan_sweep(None, [], killed, trials=4, sets=SETS, episodes=40)
    assert run_sweep(again, workers=0, quiet=True, figure=False, lockstep=4) == 0
    whole = plan_sweep(None, [], tmp_path / "whole", trials=4, sets=SETS, episodes=40)
    assert run_sweep(whole, workers=0, quiet=True, figure=False, lockstep=4) == 0
    for s in range(4):
        name = f"base-seed{s}"
        assert episodes(killed / "trials" / name) == episodes(tmp_path / "whole" / "trials" / name)
        assert len(episodes(killed / "trials" / name)) == 41


def test_a_lockstep_group_keeps_finished_trials_and_resumes_the_others(tmp_path, monkeypatch):
    out = tmp_path / "s"
    plan = plan_sweep(None, [], out, trials=3, sets=SETS, episodes=4)
    assert run_sweep(plan, workers=0, quiet=True, figure=False, lockstep=3) == 0
    first = {s: episodes(out / "trials" / f"base-seed{s}") for s in range(3)}
    # As if killed after seed 1 saved its last state but before its summary, with seed 2
    # never started and no row recorded at all:
    finished = out / "trials" / "base-seed0" / "episodes.csv"
    stamp = finished.stat().st_mtime_ns
    (out / "trials" / "base-seed1" / "summary.json").unlink()
    shutil.rmtree(out / "trials" / "base-seed2")
    (out / "trials.csv").unlink()

    calls = []
    real = trial_module._train_group

    def spy(recipes, run_dirs, resume):
        calls.append(([r.run.seed for r in recipes], [d.path.name for d in run_dirs], resume))
        return real(recipes, run_dirs, resume)

    monkeypatch.setattr(trial_module, "_train_group", spy)
    again = plan_sweep(None, [], out, trials=3, sets=SETS, episodes=4)
    assert run_sweep(again, workers=0, quiet=True, figure=False, lockstep=3) == 0
    assert calls == [([1, 2], ["base-seed1", "base-seed2"], True)]
    assert finished.stat().st_mtime_ns == stamp  # the finished trial was not run again
    assert {s: episodes(out / "trials" / f"base-seed{s}") for s in range(3)} == first
    assert sorted(r["seed"] for r in rows(out)) == ["0", "1", "2"]
    assert all((out / "trials" / f"base-seed{s}" / "summary.json").is_file() for s in range(3))


def test_a_trial_another_process_owns_is_refused_not_deleted(tmp_path):
    """A sweep that would start a trial afresh while another process owns its run
    directory (say ``labrl run --resume`` on it) records a failed row and deletes
    nothing; once the owner is gone, the trial starts afresh."""
    out = tmp_path / "s"
    plan = plan_sweep(None, [], out, trials=1, sets=SETS, episodes=2)
    spec = plan.trials[0]
    rec = load_recipe(spec.recipe, spec.overrides)
    assert trial_module.run_trial(spec)["status"] == "completed"
    rd = trial_module.RunDirectory(Path(spec.run_dir))
    before = sorted(p.relative_to(rd.path) for p in rd.path.rglob("*"))
    owner = subprocess.Popen(
        [sys.executable, "-c", "import sys; from labrl.runs import RunDirectory; "
         f"d = RunDirectory({str(rd.path)!r}); held = d.owned(); held.__enter__(); print('owned', "
         "flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert owner.stdout.readline().strip() == "owned"
        spec.fresh = True  # a failed last attempt: the sweep would start over
        with pytest.raises(LockedError, match="run directory"):
            trial_module.prepare_run_dir(rec, spec)
        row = trial_module.run_trial(spec)
        assert row["status"] == "failed" and "LockedError" in row["message"]
        assert sorted(p.relative_to(rd.path) for p in rd.path.rglob("*")) == before
    finally:
        owner.stdin.close()
        owner.wait(timeout=30)
    rd2, found = trial_module.prepare_run_dir(rec, spec)
    assert found == trial_module.START and not (rd2.path / "episodes.csv").exists()
    left = sorted(p.name for p in rd2.path.rglob("*"))
    assert left == ["checkpoints", "lock", "recipe.yaml", "state"]


def test_prepare_run_dir_keeps_resumes_or_restarts(tmp_path):
    out = tmp_path / "s"
    plan = plan_sweep(None, [], out, trials=1, sets=SETS, episodes=2)
    spec = plan.trials[0]
    rec = load_recipe(spec.recipe, spec.overrides)
    rd, found = trial_module.prepare_run_dir(rec, spec)
    assert found == trial_module.START and rd.recipe_path.read_text() == rec.to_yaml()
    assert trial_module.run_trial(spec)["status"] == "completed"
    assert trial_module.prepare_run_dir(rec, spec)[1] == trial_module.DONE
    (rd.path / "summary.json").unlink()  # killed before the summary: resume writes it
    assert trial_module.prepare_run_dir(rec, spec)[1] == trial_module.RESUME
    row = trial_module.run_trial(spec)
    assert row["status"] == "completed" and row["episodes"] == 2
    assert (rd.path / "summary.json").is_file()
    spec.fresh = True  # the last attempt failed: start over
    assert trial_module.prepare_run_dir(rec, spec)[1] == trial_module.START
    assert not (rd.path / "episodes.csv").exists()
    other = load_recipe(spec.recipe, [*spec.overrides, "run.episodes=3"])
    spec.fresh = False
    assert trial_module.run_trial(spec)["status"] == "completed"
    assert trial_module.prepare_run_dir(other, spec)[1] == trial_module.START  # another recipe
