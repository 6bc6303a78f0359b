"""Bad input to ``labrl sweep``: one line, exit 2, nothing left behind (and memory limits)."""

from __future__ import annotations

import math

import pytest
from typer.testing import CliRunner

from labrl.cli import app
from labrl.errors import InputError
from labrl.memory_budget import available_memory_bytes
from labrl.recipe import load_recipe
from labrl.sweep import MAX_TRIALS, parse_grid, plan_sweep, run_sweep
from labrl.sweep import checks as sweep_checks
from labrl.sweep.grid import split_values
from labrl.sweep.plan import recipe_sha
from tests.conftest import LAB_CONFIGS

#: Options given to every refused sweep (a later option of the same name wins).
FAST = ["--trials", "1", "--workers", "0", "--quiet"]


def refused(tmp_path, *args: str) -> str:
    """Run ``labrl sweep`` into tmp_path/a/b; assert exit 2, one line, nothing created."""
    before = sorted(tmp_path.rglob("*"))
    res = CliRunner().invoke(app, ["sweep", "--out", str(tmp_path / "a" / "b"), *args])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith("labrl: error: "), res.output
    assert sorted(tmp_path.rglob("*")) == before  # not even the --out folder
    return lines[0]


@pytest.mark.parametrize(
    "args, words",
    [
        (["--set", "env.kwargs={max_episode_steps: 0}"], ["max_episode_steps"]),
        (["--set", "env.obs_low=[0,0,0]", "--set", "env.obs_high=[1,1,1]"], ["3 bounds"]),
        (["--grid", "env.id=CartPole-v0,Nope-v0"], ["Nope-v0"]),
        (["--grid", "reservoir.input_bias=0:1e999:1"], ["out of range"]),
        (["--grid", "reservoir.input_bias=1e999,0"], ["--grid reservoir.input_bias"]),
        (["--grid", "reservoir.input_bias=2001-02-30"], ["not valid YAML"]),
        (["--grid", "reservoir.input_bias=0:1:0.000001"], ["over the limit"]),
        (["--set", "agent.update=mean", "--trials", "2", "--lockstep", "2"], ["--lockstep"]),
        (["--grid", "agent.update=sequential,mean", "--lockstep", "2"], ["agent.update"]),
        (["--scheduler", "tcp://127.0.0.1:1", "--workers", "2"], ["not both"]),
        (["--episodes", "0"], ["--episodes", "run.episodes"]),
    ],
)
def test_bad_input_is_one_line_exit_2_and_nothing_created(tmp_path, args, words):
    line = refused(tmp_path, *FAST, *args)
    for w in words:
        assert w in line


def test_a_grid_too_large_is_refused_before_it_is_expanded(tmp_path):
    axes = ["--grid", "reservoir.input_bias=0:99.999:0.001"]
    axes += ["--grid", "reservoir.input_scale=0:99.999:0.001"]
    line = refused(tmp_path, *axes, "--trials", "10", "--workers", "0")
    assert "reservoir.input_bias (100,000 values)" in line
    assert "reservoir.input_scale (100,000 values)" in line
    assert "100,000,000,000 trials" in line and f"{MAX_TRIALS:,}" in line
    assert "1,000,000,000 trials" in refused(tmp_path, "--trials", "1000000000")
    assert "over the limit" in refused(tmp_path, "--seeds", "0:1e9:1")
    # exactly at the limit is a sweep: it plans (writing nothing), each seed's digest that
    # of its own recipe.yaml
    plan = plan_sweep(None, ["reservoir.input_bias=0:0.9:0.1"], tmp_path / "s", trials=10_000)
    assert len(plan.trials) == MAX_TRIALS and not (tmp_path / "s").exists()
    for spec in plan.trials[:: MAX_TRIALS // 7]:
        assert recipe_sha(load_recipe(spec.recipe, spec.overrides)) == spec.recipe_sha


def test_memory_of_one_trial_over_the_machine_is_refused(tmp_path):
    line = refused(
        tmp_path, *FAST, "--set", "agent.memory=10000000", "--set", "reservoir.nodes=100000"
    )
    assert "agent.memory" in line and "GiB" in line and "available" in line


def test_a_lockstep_group_over_the_machine_is_refused_though_one_trial_fits(tmp_path):
    have = available_memory_bytes()
    assert have is not None
    # each trial about 0.4 of what is free now: one fits, a group of 3 does not (a
    # transition holds about 9/8 of a float32 node vector: each vector is stored once)
    nodes = max(600, math.ceil(0.4 * have / (4.5 * 10_000_000)))
    memory = int(0.4 * have / (4.5 * nodes + 21))
    sets = ["--set", f"agent.memory={memory}", "--set", f"reservoir.nodes={nodes}"]
    line = refused(tmp_path, "--trials", "3", "--workers", "0", *sets, "--lockstep", "3")
    assert line.startswith("labrl: error: --lockstep 3: 1 group(s) of 3 trials at once need")
    assert "lower --lockstep" in line


def test_memory_counts_the_trials_that_run_at_once(tmp_path, monkeypatch):
    plan = plan_sweep(None, ["reservoir.input_bias=0.8,0.9"], tmp_path / "s", trials=4)
    assert plan.trial_bytes >= 4000 * 600 * 4  # the paper's replay memory, float32 nodes once
    monkeypatch.setattr(sweep_checks, "available_memory_bytes", lambda: int(2.5 * plan.trial_bytes))
    sweep_checks.check_memory(plan, lockstep=1, workers=0, scheduler=None)  # 1 at once
    sweep_checks.check_memory(plan, lockstep=2, workers=0, scheduler=None)  # 2 at once
    sweep_checks.check_memory(plan, lockstep=1, workers=2, scheduler=None)  # 2 at once
    with pytest.raises(InputError, match="3 trial\\(s\\) at once"):
        sweep_checks.check_memory(plan, lockstep=1, workers=3, scheduler=None)
    with pytest.raises(InputError, match="2 group\\(s\\) of 2 trials"):
        sweep_checks.check_memory(plan, lockstep=2, workers=2, scheduler=None)
    with pytest.raises(InputError, match="--lockstep 4: 1 group\\(s\\) of 4"):
        run_sweep(plan, workers=0, lockstep=4, quiet=True)
    assert not (tmp_path / "s").exists()
    # workers of a remote scheduler run elsewhere: not this machine's memory
    sweep_checks.check_memory(plan, lockstep=4, workers=None, scheduler="tcp://10.0.0.1:8786")


def test_another_sweeps_folder_is_refused_and_left_as_it_was(tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "trials.csv").write_text("point,other,seed\n")
    res = CliRunner().invoke(app, ["sweep", "--out", str(out), *FAST])
    assert res.exit_code == 2 and "holds another sweep" in res.output
    assert sorted(p.name for p in out.iterdir()) == ["trials.csv"]


def test_an_unreachable_scheduler_leaves_nothing_behind(tmp_path):
    line = refused(tmp_path, "--trials", "1", "--scheduler", "tcp://127.0.0.1:9", "--quiet")
    assert "--scheduler tcp://127.0.0.1:9: cannot connect" in line


def test_an_out_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "a").write_text("not a folder\n")
    res = CliRunner().invoke(app, ["sweep", "--out", str(tmp_path / "a" / "b"), *FAST])
    assert res.exit_code == 2 and "cannot create the sweep folder" in res.output
    assert (tmp_path / "a").read_text() == "not a folder\n"


def test_values_with_commas_inside_brackets_are_one_value():
    assert split_values("[0,1],[2,3],4") == ["[0,1]", "[2,3]", "4"]
    assert split_values("'a,b',{x: 1, y: 2}") == ["'a,b'", "{x: 1, y: 2}"]
    axis = parse_grid("env.obs_low=[-1,-1],[-2,-2]")
    assert axis.values == [[-1, -1], [-2, -2]]


def test_lockstep_beyond_the_instruments_cap_is_refused_before_anything(tmp_path):
    line = refused(
        tmp_path,
        str(LAB_CONFIGS / "cartpole_awg_osc.yaml"),
        "--trials", "2", "--lockstep", "2", "--set", "backend.awg_osc.max_trials=1",
    )  # fmt: skip
    assert "--lockstep 2: above backend.awg_osc.max_trials 1" in line
