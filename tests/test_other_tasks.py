"""The recipes for tasks the paper does not run (Acrobot-v1, CartPole-v1) train through the CLI."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from tests.conftest import LAB_CONFIGS, only_run_dir, run_labrl

# each test takes about 4 s of CPU (the readout probes, three short episodes)
pytestmark = [pytest.mark.e2e, pytest.mark.slow]

#: Steps per episode in these tests: short enough to stay within seconds, long
#: enough for Eq. (4) to start (a minibatch of 256 after the first 256 steps).
MAX_STEPS = 100


def train(recipe: str, out: Path) -> tuple[Path, list[dict[str, str]]]:
    """Three capped episodes of ``recipe`` through ``labrl run``; its run dir and episodes."""
    res = run_labrl(
        "run",
        str(LAB_CONFIGS / recipe),
        "--episodes",
        "3",
        "--set",
        f"env.kwargs.max_episode_steps={MAX_STEPS}",
        "--set",
        "run.state_interval_s=0",
        "--out",
        str(out),
        "--quiet",
    )
    assert res.returncode == 0, res.stderr
    run_dir = only_run_dir(out)
    with open(run_dir / "episodes.csv", newline="") as fh:
        return run_dir, list(csv.DictReader(fh))


@pytest.mark.parametrize("recipe", ["acrobot_dde.yaml", "acrobot_sim.yaml"])
def test_acrobot_recipe_trains_a_centred_readout_on_the_step_penalty(recipe, out):
    run_dir, episodes = train(recipe, out)
    assert len(episodes) == 3
    for e in episodes:
        steps, ret = int(e["steps"]), float(e["return"])
        assert 1 <= steps <= MAX_STEPS
        # -1 per step, 0 for the step that swings the tip above the bar
        assert ret == float(e["train_return"]) and ret in (-steps, -(steps - 1))
    assert int(episodes[-1]["total_steps"]) > 256  # Eq. (4) ran
    summary = json.loads((run_dir / "summary.json").read_text())
    assert (summary["env_id"], summary["reward_threshold"]) == ("Acrobot-v1", -100.0)
    assert (run_dir / "readout.npz").is_file()  # the measured centre c


def test_cartpole_v1_recipe_scores_steps_and_trains_on_the_failure_reward(out):
    run_dir, episodes = train("cartpole_v1_dde.yaml", out)
    assert len(episodes) == 3
    for e in episodes:
        steps = int(e["steps"])
        assert float(e["return"]) == steps
        assert float(e["train_return"]) == (0.0 if steps == MAX_STEPS else -1.0)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert (summary["env_id"], summary["reward_threshold"]) == ("CartPole-v1", 475.0)
