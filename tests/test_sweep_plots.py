"""Sweep figures (Fig. 5a/5b): statistics, files, and the ``sweep-plot`` command."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from labrl.cli import app
from labrl.errors import InputError
from labrl.plots import plot_sweep, sweep_table
from labrl.sweep import load_sweep, plot_sweep_dir

PNG = b"\x89PNG\r\n\x1a\n"
B, K = "reservoir.input_bias", "backend.dde.feedback_strength"
COLUMNS = ["point", B, K, "seed", "status", "best_ma100", "solved_at", "mean_return"]
COLUMNS += ["episodes", "steps", "wall_s", "run_dir", "recipe_sha", "message"]


def fake_sweep(d: Path, values: dict | None = None, episodes: int = 1000) -> Path:
    """A Fig. 5a-shaped sweep folder: b in 0..1.2, kappa in {0, 0.9}, 4 seeds."""
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    bs = [f"{b / 10:.1f}" for b in range(13)]
    with open(d / "trials.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for b in bs:
            for k in ("0", "0.9"):
                for s in range(4):
                    v = -200 + 80 * np.exp(-((float(b) - 1) ** 2) / 0.1) + 10 * float(k)
                    v = (values or {}).get((b, k, s), v + rng.normal(0, 5))
                    short = episodes < 100
                    w.writerow(
                        {
                            "point": f"input_bias={b}_feedback_strength={k}",
                            B: b,
                            K: k,
                            "seed": s,
                            "status": "completed",
                            "best_ma100": "" if short else v,
                            "mean_return": v - 20,
                            "episodes": episodes,
                        }
                    )
    meta = {
        "grid": {B: bs, K: ["0", "0.9"]},
        "seeds": [0, 1, 2, 3],
        "episodes": episodes,
        "env_id": "MountainCar-v0",
        "backend": "dde",
        "reward_threshold": -110.0,
    }
    (d / "sweep.json").write_text(json.dumps(meta))
    return d


def append(d: Path, **row: object) -> None:
    with open(d / "trials.csv", "a", newline="") as fh:
        csv.DictWriter(fh, fieldnames=COLUMNS).writerow(row)


def test_table_is_median_min_max_over_completed_trials(tmp_path):
    values = {("1.0", "0.9", s): v for s, v in enumerate([-150.0, -120.0, -130.0, -100.0])}
    d = fake_sweep(tmp_path / "s", values)
    # a failed attempt of another trial and a re-run row: the newest row of a trial wins
    append(d, point="input_bias=1.0_feedback_strength=0.9", **{B: "1.0", K: "0.9"}, seed=3,
           status="failed", best_ma100="")  # fmt: skip
    rows, meta = load_sweep(d)
    assert len(rows) == 13 * 2 * 4
    t = sweep_table(rows, B, K)
    assert list(t) == ["0", "0.9"]
    curve = t["0.9"]
    assert list(curve["x_text"][:3]) == ["0.0", "0.1", "0.2"] and curve["x"][-1] == 1.2
    i = list(curve["x_text"]).index("1.0")
    assert curve["n"][i] == 3  # seed 3 now counts as failed
    assert curve["median"][i] == -130.0 and curve["min"][i] == -150.0 and curve["max"][i] == -120.0
    # transposed: Fig. 5b's layout, x = kappa, one curve per b
    t2 = sweep_table(rows, K, B)
    assert len(t2) == 13 and list(t2["0.5"]["x"]) == [0.0, 0.9]


@pytest.mark.parametrize("suffix, magic", [(".png", PNG), (".svg", b"<?xml"), (".pdf", b"%PDF")])
def test_figure_files_by_extension(tmp_path, suffix, magic):
    d = fake_sweep(tmp_path / "s")
    out = plot_sweep_dir(d, tmp_path / f"fig5a{suffix}")
    data = out.read_bytes()
    assert data[: len(magic)] == magic and len(data) > 10_000


def test_sweep_plot_command_defaults_and_errors(tmp_path):
    d = fake_sweep(tmp_path / "s")
    runner = CliRunner()
    res = runner.invoke(app, ["sweep-plot", str(d)])
    assert res.exit_code == 0, res.output
    assert (d / "sweep.png").read_bytes()[:8] == PNG
    res = runner.invoke(
        app, ["sweep-plot", str(d), "--x", K, "--curve", B, "--out", str(d / "b.png")]
    )
    assert res.exit_code == 0 and (d / "b.png").stat().st_size > 10_000
    for args, words in [
        (["--x", "agent.alpha"], "not a grid key"),
        (["--out", str(d / "x.jpg")], "unsupported figure type"),
        (["--x", B, "--curve", B], "same key"),
    ]:
        res = runner.invoke(app, ["sweep-plot", str(d), *args])
        assert res.exit_code == 2 and words in res.output, res.output
    res = runner.invoke(app, ["sweep-plot", str(tmp_path)])
    assert res.exit_code == 2 and "no trials.csv" in res.output


def test_short_runs_plot_the_mean_return(tmp_path):
    d = fake_sweep(tmp_path / "s", episodes=3)
    rows, _ = load_sweep(d)
    with pytest.raises(InputError, match="best_ma100"):
        plot_sweep(rows, tmp_path / "x.png", B, K)
    assert plot_sweep_dir(d).read_bytes()[:8] == PNG


def test_reward_average_is_the_runs_moving_average_from_episode_100():
    from labrl.plots import reward_figure
    from labrl.runs import moving_average

    returns = np.random.default_rng(0).integers(8, 200, 150).astype(float)
    ax = reward_figure([("run", returns)], threshold=195.0).axes[0]
    raw, average = ax.get_lines()[:2]
    assert list(raw.get_xdata()) == list(range(1, 151))
    assert list(average.get_xdata()) == list(range(100, 151))
    assert np.array_equal(average.get_ydata(), moving_average(returns))
    # under 100 episodes there is no 100-episode average to draw
    assert len(reward_figure([("run", returns[:99])]).axes[0].get_lines()) == 1


def test_plots_leave_matplotlib_as_they_found_it(tmp_path):
    """No pyplot, no backend switch: a notebook that imports labrl.plots keeps its own."""
    import subprocess
    import sys

    code = f"""
import sys
import matplotlib
backend = dict.__getitem__(matplotlib.rcParams, "backend")
import numpy as np
from labrl.plots import plot_rewards, plot_sweep
plot_rewards([("r", np.arange(120.0))], {str(tmp_path / "r.png")!r}, threshold=100.0)
rows = [dict(x="0.1", status="completed", best_ma100="1"), dict(x="0.2", status="completed",
        best_ma100="2")]
plot_sweep(rows, {str(tmp_path / "s.svg")!r}, "x")
assert dict.__getitem__(matplotlib.rcParams, "backend") is backend, "backend switched"
assert "matplotlib.pyplot" not in sys.modules, "pyplot imported"
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "r.png").read_bytes()[:8] == PNG
    assert (tmp_path / "s.svg").read_bytes()[:5] == b"<?xml"
