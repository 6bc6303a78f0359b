"""Short, seeded learning checks of the whole loop on ``sim`` (CartPole-v0, 40 episodes).

Random play balances about 20 steps. With the paper's input bias the readout
learns to balance within 40 episodes; with b = 0 it does not (Fig. 3, red).
"""

from __future__ import annotations

import numpy as np
import pytest

from labrl.backend import get_backend
from labrl.loop import Seeds, evaluate, train
from labrl.recipe import load_recipe
from labrl.runs import RunDirectory


def returns_of(tmp_path, *overrides: str, seed: int = 0) -> np.ndarray:
    r = load_recipe(None, ["run.episodes=40", f"run.seed={seed}", "run.state_interval_s=1e9",
                           *overrides])  # fmt: skip
    d = RunDirectory.create(tmp_path, f"s{seed}")
    be = get_backend("sim").from_recipe(r, Seeds(seed).backend())
    be.open()
    try:
        train(r, be, d)
    finally:
        be.close()
    return d.returns()


@pytest.mark.parametrize("seed", [0, 1])
def test_cartpole_learns_with_input_bias(tmp_path, seed):
    ret = returns_of(tmp_path, seed=seed)
    assert ret[:10].mean() < 40
    assert ret[-10:].mean() > 100
    assert ret.max() == 200


def test_cartpole_does_not_learn_without_input_bias(tmp_path):
    ret = returns_of(tmp_path, "reservoir.input_bias=0.0", seed=0)
    assert ret[-10:].mean() < 60 and ret.max() < 200


def test_frozen_weights_do_not_change_and_play_greedily(tmp_path):
    r = load_recipe(None, ["run.episodes=40", "run.state_interval_s=1e9"])
    d = RunDirectory.create(tmp_path, "train")
    be = get_backend("sim").from_recipe(r, Seeds(0).backend())
    be.open()
    train(r, be, d)
    _, w = d.load_checkpoint(40)
    frozen = w.copy()
    e = RunDirectory.create(tmp_path, "eval")
    evaluate(r, be, w, e, episodes=5)
    be.close()
    assert np.array_equal(w, frozen)
    rows = e.read_episodes()
    assert len(rows) == 5 and all(float(x["epsilon"]) == 0.0 for x in rows)
    assert np.mean([float(x["return"]) for x in rows]) > 100
