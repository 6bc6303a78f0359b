"""benchmarks.peers without torch: the solved criterion, medians, ratios, tables, figure.

The peers themselves (torch, stable-baselines3) are exercised by
``python -m benchmarks.peers --task CartPole-v0 --quick``, not here.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from benchmarks import peers
from labrl.runs import solved_at


def curve(returns, steps_per_episode=None, wall_per_episode=0.5):
    r = np.asarray(returns, dtype=np.float64)
    steps = np.asarray(steps_per_episode if steps_per_episode is not None else np.abs(r))
    return peers.Curve(
        r, np.cumsum(steps).astype(np.int64), np.cumsum(np.full(r.size, wall_per_episode))
    )


def run(method, seed, returns, params=1200, **kw):
    return peers.RunResult(method, seed, curve(returns, **kw), params, "test budget")


# -- the criterion -----------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_solved_index_agrees_with_labrl_solved_at(seed):
    rng = np.random.default_rng(seed)
    # a noisy learning curve that crosses 195 somewhere (or not) in 300 episodes
    returns = np.clip(np.linspace(20, 200 + 10 * seed - 20, 300) + rng.normal(0, 15, 300), 8, 200)
    k = peers.solved_index(returns, 195.0)
    expected = solved_at(returns, 195.0)
    assert (None if k is None else k + 1) == expected


def test_solved_exactly_at_threshold_on_the_hundredth_episode():
    returns = np.full(100, 195.0)
    assert peers.solved_index(returns, 195.0) == 99
    assert peers.solved_index(returns[:99], 195.0) is None
    returns[0] = 194.0  # mean 194.99: not yet; one more full episode pushes it over
    assert peers.solved_index(returns, 195.0) is None
    assert peers.solved_index(np.append(returns, 200.0), 195.0) == 100


def test_mountaincar_threshold_is_reached_from_below():
    returns = np.array([-200.0] * 50 + [-100.0] * 200)
    k = peers.solved_index(returns, -110.0)
    # need mean >= -110 over 100: at most 10 of the 100 at -200 -> window starts at 40
    assert k == 139


def test_to_solve_reads_steps_and_wall_at_the_solving_episode():
    c = curve([200.0] * 150, steps_per_episode=[200] * 150, wall_per_episode=0.25)
    s = c.to_solve(195.0)
    assert s == {"episodes": 100, "steps": 20_000, "wall_s": 25.0}
    assert c.totals() == {"episodes": 150, "steps": 30_000, "wall_s": 37.5}
    assert curve([10.0] * 150).to_solve(195.0) is None


# -- medians over seeds with unsolved runs -------------------------------------------


def _solves_at(n_bad):
    """A CartPole run whose average reaches 195 exactly at episode 100 + n_bad."""
    return [10.0] * n_bad + [200.0] * 100


def test_median_of_all_solved_runs_is_exact():
    runs = [run("x", s, _solves_at(n)) for s, n in enumerate([0, 10, 50])]
    st = peers.median_to_solve(runs, 195.0, "episodes")
    eps = sorted(peers.Curve.to_solve(r.curve, 195.0)["episodes"] for r in runs)
    assert st.value == eps[1] and not st.lower_bound
    assert (st.lo, st.hi) == (eps[0], eps[2])


def test_a_minority_unsolved_ranks_above_solved_runs():
    runs = [run("x", 0, _solves_at(0)), run("x", 1, _solves_at(30)), run("x", 2, [10.0] * 500)]
    st = peers.median_to_solve(runs, 195.0, "steps")
    solved = [r.curve.to_solve(195.0)["steps"] for r in runs[:2]]
    # sorted (solved, solved, unsolved): the median is the larger of the two solved runs
    assert not st.lower_bound
    assert st.value == max(solved) and st.value != float(np.median(solved))


def test_a_majority_unsolved_gives_a_lower_bound_from_the_totals():
    runs = [run("x", 0, _solves_at(0)), run("x", 1, [10.0] * 300), run("x", 2, [10.0] * 400)]
    st = peers.median_to_solve(runs, 195.0, "episodes")
    assert st.lower_bound
    assert st.value == 300  # median of (100 solved, 300 used, 400 used)
    assert st.text() == "> 300"
    assert (st.lo, st.hi) == (100, 100)


def test_failed_runs_are_left_out_and_all_failed_is_nan():
    bad = peers.RunResult("x", 0, peers.empty_curve(), 0, "", {}, "exit 1")
    assert np.isnan(peers.median_to_solve([bad], 195.0, "steps").value)
    good = run("x", 1, _solves_at(0))
    assert peers.median_to_solve([bad, good], 195.0, "steps").value == 20_000


@pytest.mark.parametrize(
    ("num", "den", "text"),
    [
        ((100, False), (400, False), "0.25"),
        ((100, False), (400, True), "< 0.25"),
        ((100, True), (400, False), "> 0.25"),
        ((100, True), (400, True), "n/a"),
        ((float("nan"), False), (400, False), "n/a"),
    ],
)
def test_ratio_text(num, den, text):
    a = peers.Stat(num[0], num[1], 0, 0)
    b = peers.Stat(den[0], den[1], 0, 0)
    assert peers.ratio_text(a, b) == text


# -- tables, figure, reading a labrl run ---------------------------------------------


def test_markdown_tables_carry_medians_params_and_ratios():
    results = [run("labrl-sim", s, _solves_at(5 * s), params=1200) for s in range(3)]
    results += [
        run("ppo", s, _solves_at(100 + s), params=9155, wall_per_episode=0.1) for s in range(3)
    ]
    results += [run("dqn", s, [10.0] * 200, params=67586) for s in range(3)]
    summary = peers.summarise(results, 195.0, ["labrl-sim", "ppo", "dqn"])
    assert summary["labrl-sim"]["solved"] == 3 and summary["dqn"]["solved"] == 0
    md = peers.markdown_tables(summary)
    lab_eps = summary["labrl-sim"]["episodes"].value
    ppo_eps = summary["ppo"]["episodes"].value
    assert f"| labrl-sim / ppo | {lab_eps / ppo_eps:.2f} |" in md
    assert "| labrl-sim / dqn | < " in md  # dqn never solved: labrl is at most this fraction
    assert "| dqn | 0/3 | > 200 |" in md
    assert f"{1200 / 9155:.3f}" in md and "67,586" in md


def test_plot_writes_a_png(tmp_path):
    results = [run("labrl-sim", 0, _solves_at(20)), run("ppo", 0, [10.0] * 150)]
    out = tmp_path / "f" / "return_vs_wall_CartPole-v0.png"
    peers.plot(results, peers.TASKS["CartPole-v0"], out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_read_labrl_run(tmp_path):
    rows = ["episode,return,steps,epsilon,train_return,wall_s,total_steps"]
    rows += [f"{i + 1},20.0,20,0.5,-1.0,0.25,{20 * (i + 1)}" for i in range(4)]
    (tmp_path / "episodes.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "recipe.yaml").write_text("env:\n  id: CartPole-v0\nreservoir:\n  nodes: 600\n")
    (tmp_path / "summary.json").write_text(json.dumps({"solved_at": None}))
    c, params, summary = peers.read_labrl_run(tmp_path)
    assert params == 2 * 600
    np.testing.assert_allclose(c.wall_cum_s, [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_array_equal(c.steps_cum, [20, 40, 60, 80])
    assert summary["solved_at"] is None


# -- the zoo's schedules keep their absolute length ---------------------------------


def test_linear_schedule_follows_the_zoos_n_timesteps():
    lin = peers.LinearSchedule(1e-3)  # budget = n_timesteps: the zoo's p * X
    assert lin(1.0) == pytest.approx(1e-3) and lin(0.25) == pytest.approx(2.5e-4)
    half = peers.LinearSchedule(1e-3, scale=0.5)  # budget half the zoo's run
    assert half(0.0) == pytest.approx(5e-4)  # the end of the budget is the zoo's midpoint
    double = peers.LinearSchedule(1e-3, scale=2.0)
    assert double(0.5) == 0.0 and double(0.0) == 0.0  # past the zoo's end: its final value


def test_importing_peers_needs_no_torch():
    code = (
        "import sys; import benchmarks.peers;"
        "print('torch' in sys.modules, 'stable_baselines3' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_render_rewrites_tables_and_figure_from_the_json(tmp_path):
    results = [run("labrl-sim", s, _solves_at(5 * s)) for s in range(2)]
    results += [run("ppo", s, _solves_at(50), params=9155) for s in range(2)]
    doc = {
        "command": "python benchmarks/peers.py --task CartPole-v0",
        "task": "CartPole-v0",
        "seeds": [0, 1],
        "methods": ["labrl-sim", "ppo"],
        "started_utc": "2026-01-01T00:00:00+00:00",
        "finished_utc": "2026-01-01T00:10:00+00:00",
        "loadavg_start": "0.10 0.20 0.30 1/100 1",
        "loadavg_end": "0.40 0.50 0.60 1/100 2",
        "threads": 1,
        "skipped": {"labrl-dde": "test"},
        "runs": [r.to_json(195.0) for r in results],
    }
    path = tmp_path / "peers_CartPole-v0.json"
    path.write_text(json.dumps(doc))
    assert peers.main(["--render", str(path)]) == 0
    md = (tmp_path / "peers_CartPole-v0.md").read_text()
    assert md.startswith("Command: `python benchmarks/peers.py --task CartPole-v0`")
    assert "`0.10 0.20 0.30 1/100 1`" in md and "Skipped labrl-dde: test" in md
    assert "| labrl-sim | 2/2 |" in md and "| ppo | 2/2 |" in md
    again = json.loads(path.read_text())
    assert again["summary"]["ppo"]["solved"] == 2
    back = [peers.RunResult.from_json(d) for d in again["runs"]]
    np.testing.assert_array_equal(back[1].curve.returns, results[1].curve.returns)
    assert (tmp_path / "return_vs_wall_CartPole-v0.png").exists()
