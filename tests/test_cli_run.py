"""``labrl run`` / ``eval`` / ``plot`` end to end on the sim backend, as a user runs them."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.conftest import QUICK, labrl_cmd, only_run_dir, read_summary, run_labrl

pytestmark = pytest.mark.e2e

PNG = b"\x89PNG\r\n\x1a\n"


def rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "episodes.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def without_timing(table: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in table]


def test_run_writes_a_complete_run_directory(out):
    res = run_labrl("run", "--episodes", "4", "--out", str(out), "--quiet", *QUICK)
    assert res.returncode == 0, res.stderr
    d = only_run_dir(out)
    assert d.name.endswith("-cartpole-sim")
    for name in ("recipe.yaml", "meta.json", "episodes.csv", "summary.json", "rewards.png"):
        assert (d / name).is_file(), name
    assert (d / "rewards.png").read_bytes()[:8] == PNG
    table = rows(d)
    assert [int(r["episode"]) for r in table] == [1, 2, 3, 4]
    assert list(table[0])[:6] == ["episode", "return", "steps", "epsilon", "train_return", "wall_s"]
    # return is the standard score (steps balanced) whatever reward trains
    assert all(float(r["return"]) == int(r["steps"]) for r in table)
    assert all(float(r["train_return"]) == -1.0 for r in table if int(r["steps"]) < 200)
    assert sorted(p.name for p in (d / "checkpoints").iterdir())[-1] == "ep000004.npy"
    assert (d / "state" / "latest.npz").is_file() and not list(d.rglob("*.pkl"))
    assert not list(d.rglob("*.tmp*")) and (d / "state" / "lock").read_text() == ""
    s = read_summary(d)
    assert s["status"] == "completed" and s["episodes"] == 4 and s["env_id"] == "CartPole-v0"
    assert s["solved_at"] is None and s["backend"] == "sim"
    meta = json.loads((d / "meta.json").read_text())
    assert meta["backend"]["name"] == "sim" and meta["seed"] == 0 and "numpy" in meta["versions"]
    assert yaml.safe_load((d / "recipe.yaml").read_text())["run"]["episodes"] == 4


@pytest.mark.slow
def test_same_seed_same_episodes_other_seed_differs(out):
    for seed in ("1", "1", "2"):
        res = run_labrl("run", "--episodes", "3", "--seed", seed, "--out", str(out), "--quiet")
        assert res.returncode == 0, res.stderr
    a, b, c = (without_timing(rows(d)) for d in sorted(out.iterdir()))
    assert a == b and a != c


@pytest.mark.slow
def test_sigkill_then_resume_gives_the_uninterrupted_episodes(out):
    # noise on: the resumed run must continue the same noise sequence
    args = ["--episodes", "45", "--seed", "3", "--quiet", "--set", "run.state_interval_s=0"]
    ref = run_labrl("run", "--out", str(out / "ref"), *args)
    assert ref.returncode == 0, ref.stderr
    proc = subprocess.Popen(
        labrl_cmd("run", "--out", str(out / "cut"), *args),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        found = list((out / "cut").glob("*/episodes.csv"))
        if found and len(found[0].read_text().splitlines()) > 16:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    cut = only_run_dir(out / "cut")
    assert not (cut / "summary.json").exists()  # killed: nothing written on the way out
    assert len(rows(cut)) < 45
    inode = (cut / "recipe.yaml").stat().st_ino
    res = run_labrl("run", "--resume", str(cut), "--quiet")
    assert res.returncode == 0, res.stderr
    assert (cut / "recipe.yaml").stat().st_ino == inode  # nothing changed: not rewritten
    assert without_timing(rows(cut)) == without_timing(rows(only_run_dir(out / "ref")))
    assert read_summary(cut)["status"] == "completed"


@pytest.mark.slow
def test_resume_extends_a_finished_run(out):
    assert run_labrl("run", "--episodes", "3", "--out", str(out), "--quiet").returncode == 0
    d = only_run_dir(out)
    res = run_labrl("run", "--resume", str(d), "--episodes", "5", "--quiet")
    assert res.returncode == 0, res.stderr
    assert [int(r["episode"]) for r in rows(d)] == [1, 2, 3, 4, 5]
    assert run_labrl("run", "--resume", str(d), "--episodes", "5").returncode == 0
    bad = run_labrl("run", "--resume", str(d), "--set", "agent.alpha=1")
    assert bad.returncode == 2 and "only backend.* keys" in bad.stderr


def test_resume_keeps_the_backend_and_rewrites_the_recipe_only_on_a_change(out):
    assert run_labrl("run", "--episodes", "3", "--out", str(out), "--quiet", *QUICK).returncode == 0
    d = only_run_dir(out)
    recipe = d / "recipe.yaml"
    text, inode = recipe.read_text(), recipe.stat().st_ino
    res = run_labrl("run", "--resume", str(d), "--set", "backend.kind=dde", "--episodes", "5")
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "continues on the backend it started on (sim), not dde" in lines[0]
    assert recipe.read_text() == text and len(rows(d)) == 3
    res = run_labrl("run", "--resume", str(d), "--set", "backend.sim.noise_std=0.0", "--quiet")
    assert res.returncode == 0 and "nothing to do" in res.stdout
    assert recipe.stat().st_ino == inode
    res = run_labrl("run", "--resume", str(d), "--episodes", "4", "--quiet")
    assert res.returncode == 0, res.stderr
    assert yaml.safe_load(recipe.read_text())["run"]["episodes"] == 4
    assert yaml.safe_load(recipe.read_text())["backend"]["kind"] == "sim"


def test_resume_writes_a_missing_summary_and_figure(out):
    assert run_labrl("run", "--episodes", "3", "--out", str(out), "--quiet", *QUICK).returncode == 0
    d = only_run_dir(out)
    first = read_summary(d)
    # killed after the last state save, before summary.json and rewards.png
    (d / "summary.json").unlink()
    (d / "rewards.png").unlink()
    res = run_labrl("run", "--resume", str(d), "--quiet")
    assert res.returncode == 0, res.stderr
    assert "nothing to do" not in res.stdout and "status=completed" in res.stdout
    assert read_summary(d) == first and (d / "rewards.png").read_bytes()[:8] == PNG
    # an "interrupted" summary of a complete state becomes "completed"
    (d / "summary.json").write_text(json.dumps({**first, "status": "interrupted"}))
    assert run_labrl("run", "--resume", str(d), "--quiet").returncode == 0
    assert read_summary(d)["status"] == "completed"
    res = run_labrl("run", "--resume", str(d), "--quiet")
    assert res.returncode == 0 and "nothing to do" in res.stdout


def test_errors_are_one_plain_line_without_markup(out, tmp_path, capsys):
    from labrl.cli import fail
    from labrl.errors import InputError

    fail(InputError("pip install 'labrl[sweep]' [bold]not bold[/] :smile:\nsecond line"))
    err = capsys.readouterr().err
    assert err == (
        "labrl: error: pip install 'labrl[sweep]' [bold]not bold[/] :smile: second line\n"
    )
    res = run_labrl("run", str(tmp_path / "[sweep].yaml"))
    assert res.returncode == 2
    assert res.stderr == f"labrl: error: {tmp_path}/[sweep].yaml: recipe file not found\n"
    # an outcome message (divergence) names its run directory, brackets kept
    where = out / "[red]x"
    res = run_labrl(
        "run", "--episodes", "50", "--out", str(where), "--quiet", "--set", "agent.alpha=5", *QUICK
    )
    assert res.returncode == 1
    (line,) = res.stderr.splitlines()
    assert line.startswith("labrl: error: the readout weights became NaN/inf")
    assert line.endswith(f"({only_run_dir(where)})")


@pytest.mark.slow
@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_sigterm_or_a_hang_up_stops_cleanly_and_is_resumable(out, signame):
    proc = subprocess.Popen(
        labrl_cmd("run", "--episodes", "1000000", "--out", str(out), "--quiet", *QUICK),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        found = list(out.glob("*/episodes.csv"))
        if found and len(found[0].read_text().splitlines()) > 5:
            break
        time.sleep(0.05)
    proc.send_signal(getattr(signal, signame))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    d = only_run_dir(out)
    s = read_summary(d)
    assert s["status"] == "interrupted" and s["episodes"] >= 5
    assert (d / "rewards.png").read_bytes()[:8] == PNG
    assert "can be resumed" in err


@pytest.mark.slow
def test_divergence_exits_1_with_records(out):
    res = run_labrl(
        "run", "--episodes", "50", "--out", str(out), "--quiet", "--set", "agent.alpha=5", *QUICK
    )
    assert res.returncode == 1
    assert "NaN/inf" in res.stderr and "Traceback" not in res.stderr
    d = only_run_dir(out)
    assert read_summary(d)["status"] == "diverged"


@pytest.mark.slow
def test_bad_inputs_exit_2_and_create_nothing(out, tmp_path):
    cases = [
        ("run", "--set", "env.id=NoSuchTask-v9"),
        ("run", "--set", "env.id=MountainCarContinuous-v0", "--set", "env.kwargs={}"),
        ("run", "--set", "reservoir.nodes=0"),
        ("run", str(tmp_path / "missing.yaml")),
        ("run", "--backend", "warp"),
        ("run", "--set", "env.kwargs={no_such_kwarg: 1}"),
    ]
    for args in cases:
        res = run_labrl(*args, "--out", str(out), "--quiet")
        assert res.returncode == 2, (args, res.stderr)
        assert "Traceback" not in res.stderr, args
        assert len([ln for ln in res.stderr.splitlines() if ln.strip()]) == 1, (args, res.stderr)
    assert not out.exists()
    res = run_labrl("run", "--set", "env.id=MountainCarContinuous-v0", "--set", "env.kwargs={}")
    assert "Box action space; the linear Q readout needs a Discrete one" in res.stderr
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    res = run_labrl("run", "--episodes", "1", "--out", str(blocker), "--quiet")
    assert res.returncode == 2 and "cannot create a run directory" in res.stderr
    res = run_labrl("eval", str(tmp_path))
    assert res.returncode == 2 and "not a labrl run directory" in res.stderr


@pytest.mark.slow
def test_eval_frozen_weights_and_missing_checkpoint(out):
    assert (
        run_labrl("run", "--episodes", "3", "--out", str(out / "train"), "--quiet").returncode == 0
    )
    d = only_run_dir(out / "train")
    before = np.load(d / "checkpoints" / "ep000002.npy")
    res = run_labrl(
        "eval", str(d), "--checkpoint", "2", "--episodes", "3", "--out", str(out / "ev"), "--quiet"
    )
    assert res.returncode == 0, res.stderr
    e = only_run_dir(out / "ev")
    assert e.name.endswith("-eval-ep2")
    assert len(rows(e)) == 3 and all(float(r["epsilon"]) == 0.0 for r in rows(e))
    meta = json.loads((e / "meta.json").read_text())
    assert meta["checkpoint_episode"] == 2 and meta["frozen_weights"] is True
    assert np.array_equal(np.load(d / "checkpoints" / "ep000002.npy"), before)
    res = run_labrl("eval", str(d), "--checkpoint", "180", "--out", str(out / "ev2"))
    assert res.returncode == 2 and "no checkpoint for episode 180" in res.stderr
    assert not (out / "ev2").exists()


@pytest.mark.slow
def test_any_box_discrete_task_runs_by_id(out):
    res = run_labrl(
        "run",
        "--set",
        "env.id=Acrobot-v1",
        "--set",
        "env.kwargs={}",
        "--set",
        "name=acrobot",
        "--episodes",
        "1",
        "--out",
        str(out),
        "--quiet",
    )
    assert res.returncode == 0, res.stderr
    t = rows(only_run_dir(out))
    assert float(t[0]["return"]) == float(t[0]["train_return"])  # summed reward, no shaping


@pytest.mark.slow
def test_plot_overlays_runs(out, tmp_path):
    for seed in ("0", "1"):
        assert (
            run_labrl(
                "run", "--episodes", "2", "--seed", seed, "--out", str(out), "--quiet"
            ).returncode
            == 0
        )
    dirs = sorted(str(p) for p in out.iterdir())
    fig = tmp_path / "both.png"
    res = run_labrl("plot", *dirs, "--out", str(fig))
    assert res.returncode == 0, res.stderr
    assert fig.read_bytes()[:8] == PNG and fig.stat().st_size > 10_000
    assert run_labrl("plot", *dirs, "--out", str(tmp_path / "x.gif")).returncode == 2


def test_the_command_line_starts_without_the_heavy_libraries():
    # every labrl command pays for what `import labrl.cli` imports (with every plugin's
    # command registered): matplotlib, scipy's filters and fits, pyvisa and numba wait
    # for the command that needs them
    code = """
import sys
import json
import labrl.cli
heavy = ("matplotlib", "scipy", "pyvisa", "numba", "gymnasium", "dask")
print(sorted({m.split(".")[0] for m in sys.modules if m.split(".")[0] in heavy}))
print(json.dumps(sorted(c.name or c.callback.__name__ for c in labrl.cli.app.registered_commands)))
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    imported, commands = res.stdout.splitlines()
    assert imported == "[]"
    assert {"doctor", "calibrate", "emulate", "run", "sweep"} <= set(json.loads(commands))
