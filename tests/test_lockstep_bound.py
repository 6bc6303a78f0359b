"""benchmarks.lockstep_bound: the "no Eq. (4)" way plays the same steps and never learns."""

from __future__ import annotations

import numpy as np

from benchmarks.lockstep_bound import measure, no_eq4, recipe_overrides
from benchmarks.training import lockstep_rate
from labrl.agent import initial_weights
from labrl.recipe import load_recipe
from labrl.runs import RunDirectory
from labrl.trial import Seeds


def _final_weights(tmp_path, name: str, extra: list[str], episodes: int) -> tuple[list, list]:
    recipe = load_recipe(None, [*recipe_overrides("sim", episodes), *extra])
    lockstep_rate(recipe, [0, 1], tmp_path / name)
    dirs = [RunDirectory(next((tmp_path / name).glob(f"*-s{s}"))) for s in (0, 1)]
    steps = [int(d.read_episodes()[-1]["total_steps"]) for d in dirs]
    weights = [np.load(d.path / "checkpoints" / f"ep{episodes:06d}.npy") for d in dirs]
    return steps, weights


def test_without_eq4_the_weights_stay_initial_and_the_steps_are_the_same(tmp_path):
    episodes = 2  # 400 steps: Eq. (4) runs from the 256th transition on
    steps, learnt = _final_weights(tmp_path, "eq4", [], episodes)
    steps_no, frozen = _final_weights(tmp_path, "no", no_eq4(episodes), episodes)
    assert steps == steps_no == [400, 400]
    recipe = load_recipe(None, recipe_overrides("sim", episodes))
    for seed, w, w0 in zip((0, 1), learnt, frozen, strict=True):
        start = initial_weights(Seeds(seed).weights(), 3, recipe.reservoir.nodes,
                                recipe.agent.weight_init)  # fmt: skip
        assert np.array_equal(w0, start)  # never learnt
        assert not np.array_equal(w, start)  # learnt: the premise is not vacuous


def test_measure_reports_each_way_once_per_round():
    rates = measure("sim", rounds=1, trials=2, episodes=1)
    assert sorted(rates) == sorted([
        "lockstep", "lockstep, no Eq. (4)", "one after another", "one after another, no Eq. (4)"
    ])  # fmt: skip
    assert all(len(v) == 1 and v[0] > 0 for v in rates.values())
