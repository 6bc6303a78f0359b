"""``labrl sweep``: grid parsing, validation, trials on Dask, resume, failures, retries."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from labrl.cli import app
from labrl.errors import InputError
from labrl.sweep import (
    TrialSpec,
    expand,
    expand_range,
    parse_grid,
    parse_seeds,
    plan_sweep,
    point_id,
    run_sweep,
    run_trial,
)
from tests.conftest import LAB_CONFIGS

PNG = b"\x89PNG\r\n\x1a\n"
#: 3 CartPole episodes on a noise-free sim: a trial takes well under a second once warm.
TINY = ["--episodes", "3", "--set", "backend.sim.noise_std=0.0", "--set", "run.state_interval_s=0"]
TINY_SETS = ["backend.sim.noise_std=0.0", "run.state_interval_s=0"]
#: With these, agent.alpha=10 makes the weights non-finite within the first episode.
DIVERGE_SETS = [*TINY_SETS, "agent.learn_start=1", "agent.batch=8"]


def read_rows(out: Path) -> list[dict[str, str]]:
    with open(out / "trials.csv", newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def cluster():
    """One 2-worker LocalCluster (loopback) shared by the tests that pass --scheduler."""
    distributed = pytest.importorskip("distributed")
    lc = distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
    )
    yield lc
    lc.close()


# -- grid parsing -------------------------------------------------------------------
def test_range_includes_stop_and_rounds_to_the_literals():
    values = expand_range("0:1.2:0.1")
    assert values is not None and len(values) == 13
    assert values[:4] == ["0.0", "0.1", "0.2", "0.3"] and values[-1] == "1.2"
    assert expand_range("0:10:5") == ["0", "5", "10"]
    assert expand_range("1e-5:3e-5:1e-5") == ["0.00001", "0.00002", "0.00003"]
    assert expand_range("1.5:0:-0.5") == ["1.5", "1.0", "0.5", "0.0"]
    assert expand_range("0:1.25:0.5") == ["0.0", "0.5", "1.0"]  # stop not on the grid
    assert expand_range("TCPIP0::1::INSTR") is None  # not a range: a plain value


def test_parse_grid_lists_ranges_and_canonical_numbers():
    axis = parse_grid("reservoir.input_bias=0:0.2:0.1,0.8")
    assert axis.key == "reservoir.input_bias"
    assert axis.values == [0.0, 0.1, 0.2, 0.8]
    # YAML 1.1 reads "4e-4" as a string: it becomes a float text
    assert parse_grid("agent.alpha=4e-4,1e-5").values == [0.0004, 0.00001]
    assert parse_grid("backend.kind=sim,dde").values == ["sim", "dde"]
    assert parse_seeds("3:5:1") == [3, 4, 5]


@pytest.mark.parametrize(
    "item, words",
    [
        ("reservoir.input_bias", "KEY=V1"),
        ("reservoir.input_bias=0:1:0", "step must not be 0"),
        ("reservoir.input_bias=1:0:0.1", "away from stop"),
        ("reservoir.input_bias=0.1,0.10", "given twice"),
        ("reservoir.input_bias=0,0.0", "given twice"),
        ("reservoir.input_bias=0.1,,0.2", "empty value"),
        ("run.seed=0,1", "--trials"),
        ("reservoir..x=1", "dotted recipe key"),
    ],
)
def test_parse_grid_rejects(item, words):
    with pytest.raises(InputError, match=words):
        parse_grid(item)


def test_expansion_is_the_product_times_the_seeds(tmp_path):
    plan = plan_sweep(
        LAB_CONFIGS / "mountaincar_dde.yaml",
        ["reservoir.input_bias=0:1.2:0.1", "backend.dde.feedback_strength=0,0.9"],
        tmp_path / "s",
        trials=3,
    )
    assert len(plan.trials) == 13 * 2 * 3
    assert len({t.run_dir for t in plan.trials}) == len(plan.trials)
    assert len({t.recipe_sha for t in plan.trials}) == len(plan.trials)
    first = plan.trials[0]
    assert first.point == {"reservoir.input_bias": "0.0", "backend.dde.feedback_strength": "0"}
    assert [t.seed for t in plan.trials[:3]] == [0, 1, 2]
    assert Path(first.run_dir).name == "input_bias=0.0_feedback_strength=0-seed0"
    assert not plan.sequential and plan.meta["reward_threshold"] == -110.0
    assert not (tmp_path / "s").exists()  # planning writes nothing
    assert len(plan_sweep(None, [], tmp_path / "d").trials) == 10  # default: 10 seeds, no grid
    assert [t.seed for t in plan_sweep(None, [], tmp_path / "e", seeds="4,7").trials] == [4, 7]
    assert len(expand([])) == 1 and point_id({}) == "base"


def test_awg_osc_sweeps_run_one_trial_at_a_time(tmp_path):
    plan = plan_sweep(
        LAB_CONFIGS / "cartpole_awg_osc.yaml", ["reservoir.input_bias=0.8,0.9"], tmp_path
    )
    assert plan.sequential
    assert not plan_sweep(None, ["reservoir.input_bias=0.8,0.9"], tmp_path).sequential


@pytest.mark.parametrize(
    "args, words",
    [
        (["--grid", "reservoir.input_bais=0,1"], ["--grid reservoir.input_bais", "unknown key"]),
        (["--grid", "reservoir.nodes=600,0"], ["--grid reservoir.nodes", "greater than or equal"]),
        (["--grid", "backend.dde.feedback_strength=0,0.9"], ["has no effect"]),
        (["--grid", "agent.alpha=1e-4", "--set", "agent.alpha=1e-3"], ["also given with --set"]),
        (["--set", "agent.gama=0.9"], ["--set agent.gama", "unknown key"]),
        (["--trials", "2", "--seeds", "0,1,2"], ["--trials 2"]),
    ],
)
def test_bad_input_exits_2_naming_the_key_before_anything_runs(tmp_path, args, words):
    out = tmp_path / "s"
    res = CliRunner().invoke(app, ["sweep", "--out", str(out), *args])
    assert res.exit_code == 2, res.output
    for w in words:
        assert w in res.output
    assert not out.exists()


# -- real sweeps -------------------------------------------------------------------------
def test_tiny_sweep_on_a_2_worker_cluster_then_resume_skips_finished_trials(tmp_path, cluster):
    out = tmp_path / "sweep"
    args = ["--grid", "reservoir.input_bias=0.8,0", "--trials", "2", *TINY, "--out", str(out)]
    sched = ["--scheduler", cluster.scheduler_address]
    res = CliRunner().invoke(app, ["sweep", *args, *sched])
    assert res.exit_code == 0, res.output
    assert "4 of 4 trials completed, 0 failed" in res.output
    rows = read_rows(out)
    assert len(rows) == 4 and {r["status"] for r in rows} == {"completed"}
    assert sorted((r["reservoir.input_bias"], r["seed"]) for r in rows) == [
        ("0", "0"),
        ("0", "1"),
        ("0.8", "0"),
        ("0.8", "1"),
    ]
    assert all(int(r["episodes"]) == 3 and int(r["steps"]) >= 3 * 8 for r in rows)
    assert all(float(r["wall_s"]) > 0 and r["mean_return"] for r in rows)
    dirs = sorted(p.name for p in (out / "trials").iterdir())
    assert dirs == sorted(f"input_bias={b}-seed{s}" for b in ("0.8", "0") for s in (0, 1))
    for r in rows:
        run_dir = out / r["run_dir"]
        assert (run_dir / "summary.json").is_file() and (run_dir / "recipe.yaml").is_file()
        assert len((run_dir / "episodes.csv").read_text().splitlines()) == 4
    png = (out / "sweep.png").read_bytes()
    assert png[:8] == PNG and len(png) > 10_000
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("trials/*/episodes.csv")}

    # The same command again: nothing runs, nothing is added.
    again = CliRunner().invoke(app, ["sweep", *args, *sched])
    assert again.exit_code == 0, again.output
    assert "4 of 4 trials completed" in again.output
    assert read_rows(out) == rows
    assert {p: p.stat().st_mtime_ns for p in out.glob("trials/*/episodes.csv")} == stamps

    # One more seed: only its two trials run (here one at a time, in this process).
    more = CliRunner().invoke(
        app,
        ["sweep", *args[:2], "--trials", "3", *TINY, "--out", str(out), "--workers", "0"],
    )
    assert more.exit_code == 0, more.output
    new = read_rows(out)[4:]
    assert sorted(r["seed"] for r in new) == ["2", "2"] and len(list(out.glob("trials/*"))) == 6
    # Another recipe in the same folder is refused, not mixed in.
    other = CliRunner().invoke(
        app, ["sweep", *args[:4], "--episodes", "4", "--out", str(out), "--workers", "0"]
    )
    assert other.exit_code == 2 and "another recipe" in other.output


def test_a_failing_trial_is_recorded_and_the_sweep_goes_on(tmp_path, cluster):
    out = tmp_path / "sweep"
    sets = [a for s in DIVERGE_SETS for a in ("--set", s)]
    args = ["sweep", "--grid", "agent.alpha=4e-4,10", "--trials", "2", "--episodes", "3", *sets]
    args += ["--out", str(out), "--scheduler", cluster.scheduler_address, "--quiet"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 1, res.output
    rows = read_rows(out)
    assert len(rows) == 4
    by_alpha = {a: [r for r in rows if r["agent.alpha"] == a] for a in ("0.0004", "10")}
    assert {r["status"] for r in by_alpha["0.0004"]} == {"completed"}
    assert {r["status"] for r in by_alpha["10"]} == {"diverged"}
    assert all("NaN/inf" in r["message"] for r in by_alpha["10"])
    assert "2 of 4 trials completed, 2 failed" in res.output
    # Re-running retries only the failed trials, from scratch.
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 1
    rows = read_rows(out)
    assert len(rows) == 6 and {r["agent.alpha"] for r in rows[4:]} == {"10"}


def _row(spec: TrialSpec) -> dict:
    """A finished trial's row without training (for the cluster mechanics)."""
    return {"point": spec.point_id, **spec.point, "seed": spec.seed, "status": "completed",
            "run_dir": spec.run_dir, "recipe_sha": spec.recipe_sha, "wall_s": 0.0}  # fmt: skip


def _dies_once(spec: TrialSpec) -> dict:
    """Kill the worker process the first time a trial is tried."""
    marker = Path(spec.run_dir + ".died")
    if not marker.exists():
        marker.write_text("killed\n")
        os._exit(1)
    return _row(spec)


def test_a_trial_whose_worker_dies_is_run_again(tmp_path, cluster):
    out = tmp_path / "sweep"
    plan = plan_sweep(None, ["reservoir.input_bias=0.8,0.9"], out, trials=1, sets=TINY_SETS)
    code = run_sweep(
        plan, scheduler=cluster.scheduler_address, retries=2, quiet=True, trial_fn=_dies_once
    )
    assert code == 0
    assert [r["status"] for r in read_rows(out)] == ["completed", "completed"]
    assert all(Path(t.run_dir + ".died").exists() for t in plan.trials)


def _must_not_run(spec: TrialSpec) -> dict:
    raise AssertionError(f"{spec.name} was run again")


def test_resume_matches_grid_values_not_their_spelling(tmp_path):
    out = tmp_path / "s"
    first = plan_sweep(None, ["reservoir.input_bias=0:0.5:0.5"], out, trials=2)
    assert [t.point["reservoir.input_bias"] for t in first.trials[::2]] == ["0.0", "0.5"]
    assert run_sweep(first, workers=0, quiet=True, figure=False, trial_fn=_row) == 0
    # the same values written as a list ("0" is 0.0): nothing to run again
    again = plan_sweep(None, ["reservoir.input_bias=0,0.50"], out, trials=2)
    assert run_sweep(again, workers=0, quiet=True, figure=False, trial_fn=_must_not_run) == 0
    assert len(read_rows(out)) == 4
    # one more seed runs only the new trials
    more = plan_sweep(None, ["reservoir.input_bias=0,0.5"], out, trials=3)
    assert run_sweep(more, workers=0, quiet=True, figure=False, trial_fn=_row) == 0
    assert sorted(r["seed"] for r in read_rows(out)) == ["0", "0", "1", "1", "2", "2"]


def _row_noting_threads(spec: TrialSpec) -> dict:
    """``_row``, after noting how many threads numba has in this worker."""
    import numba

    Path(spec.run_dir + ".threads").write_text(str(numba.get_num_threads()))
    return _row(spec)


def test_without_scheduler_a_local_cluster_of_w_workers_runs_the_trials(tmp_path):
    plan = plan_sweep(None, ["reservoir.input_bias=0.8,0.9"], tmp_path / "s", trials=2)
    assert run_sweep(plan, workers=2, quiet=True, figure=False, trial_fn=_row_noting_threads) == 0
    rows = read_rows(tmp_path / "s")
    seen = sorted((r["reservoir.input_bias"], r["seed"]) for r in rows)
    assert seen == [("0.8", "0"), ("0.8", "1"), ("0.9", "0"), ("0.9", "1")]
    # each of the 2 workers gets its share of the cores for numba's threads
    share = max(1, (os.cpu_count() or 1) // 2)
    assert {Path(t.run_dir + ".threads").read_text() for t in plan.trials} == {str(share)}


def test_a_trial_finished_before_a_kill_is_recorded_without_running_again(tmp_path):
    out = tmp_path / "sweep"
    plan = plan_sweep(None, ["reservoir.input_bias=0.8"], out, trials=1, sets=TINY_SETS, episodes=3)
    first = run_trial(plan.trials[0])  # as if the sweep was killed before writing its row
    assert first["status"] == "completed"
    episodes = Path(first["run_dir"]) / "episodes.csv"
    stamp = episodes.stat().st_mtime_ns
    assert run_sweep(plan, workers=0, quiet=True, figure=False) == 0
    assert [r["status"] for r in read_rows(out)] == ["completed"]
    assert episodes.stat().st_mtime_ns == stamp


def test_lockstep_trials_equal_trials_run_alone(tmp_path):
    def episodes(out: Path) -> dict[str, list[dict[str, str]]]:
        table = {}
        for r in read_rows(out):
            with open(out / r["run_dir"] / "episodes.csv", newline="") as fh:
                rows = [{k: v for k, v in e.items() if k != "wall_s"} for e in csv.DictReader(fh)]
            table[r["run_dir"]] = rows
        return table

    sets = [*TINY_SETS, "agent.learn_start=40"]  # learning starts within the 4 episodes
    grid = ["reservoir.input_bias=0.8"]
    alone = plan_sweep(None, grid, tmp_path / "alone", trials=3, sets=sets, episodes=4)
    together = plan_sweep(None, grid, tmp_path / "lockstep", trials=3, sets=sets, episodes=4)
    assert run_sweep(alone, workers=0, quiet=True, figure=False) == 0
    assert run_sweep(together, workers=0, quiet=True, figure=False, lockstep=3) == 0
    a, b = episodes(tmp_path / "alone"), episodes(tmp_path / "lockstep")
    assert len(a) == 3 and a == b
    assert all((tmp_path / "lockstep" / d / "rewards.png").is_file() for d in b)
    # lockstep within what the backend runs at once (awg-osc: backend.awg_osc.max_trials)
    sets = ["backend.awg_osc.max_trials=1"]
    awg = plan_sweep(LAB_CONFIGS / "cartpole_awg_osc.yaml", [], tmp_path / "awg", 2, sets=sets)
    with pytest.raises(InputError, match="--lockstep 2: above backend.awg_osc.max_trials 1"):
        run_sweep(awg, quiet=True, lockstep=2)
    assert not (tmp_path / "awg").exists()


def test_one_sweep_per_folder(tmp_path):
    import fcntl

    plan = plan_sweep(None, [], tmp_path / "s", trials=1, sets=TINY_SETS, episodes=3)
    (tmp_path / "s").mkdir()
    with open(tmp_path / "s" / ".sweep.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running sweep holds it
        with pytest.raises(InputError, match="another labrl sweep"):
            run_sweep(plan, workers=0, quiet=True)
    assert not (tmp_path / "s" / "trials.csv").exists()


def test_interrupted_sweep_exits_130_and_records_nothing(tmp_path):
    plan = plan_sweep(None, [], tmp_path / "s", trials=2, sets=TINY_SETS, episodes=3)

    def interrupt(spec: TrialSpec) -> dict:
        raise KeyboardInterrupt

    assert run_sweep(plan, workers=0, quiet=True, trial_fn=interrupt) == 130
    assert not (tmp_path / "s" / "trials.csv").exists()


def test_labrl_run_and_sweep_planning_do_not_import_dask(tmp_path):
    code = f"""
import sys
from typer.testing import CliRunner
from labrl.cli import app
from labrl.sweep import plan_sweep
res = CliRunner().invoke(app, ["run", "--episodes", "1", "--out", {str(tmp_path)!r}, "--quiet"])
assert res.exit_code == 0, res.output
plan_sweep(None, ["reservoir.input_bias=0,1"], {str(tmp_path / "s")!r}, trials=1)
print(sorted(m for m in sys.modules if m.split(".")[0] in {{"dask", "distributed"}}))
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
