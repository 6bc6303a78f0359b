"""Lockstep trials give each trial exactly what it gets alone."""

from __future__ import annotations

import numpy as np
import pytest

from labrl.lockstep import train_alone, train_many
from labrl.recipe import load_recipe
from labrl.runs import RunDirectory
from labrl.update_kernel import (
    sequential_update_2,
    sequential_update_many,
    sequential_update_many_parallel,
)
from tests.conftest import LAB_CONFIGS


def without_timing(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def train_alone_in(tmp_path, recipe, seed):
    """Train ``seed`` of ``recipe`` as a single run; returns its directory and (closed) backend."""
    alone = RunDirectory.create(tmp_path / "alone", f"s{seed}")
    return alone, train_alone(recipe, seed, alone)


@pytest.mark.parametrize(
    "update_many",
    [sequential_update_many, sequential_update_many_parallel],
    ids=["serial", "threads"],
)
def test_batch_kernel_is_bitwise_the_single_kernel(update_many):
    rng = np.random.default_rng(0)
    t, m, n = 3, 300, 600
    v = rng.random((t, m, n), dtype=np.float32)
    vn = rng.random((t, m, n), dtype=np.float32)
    act = rng.integers(0, 2, (t, m))
    rew = -(rng.random((t, m)) < 0.1).astype(np.float32)
    term = rew < 0
    idx = rng.integers(0, m, (t, 256))
    w = rng.uniform(-0.1, 0.1, (t, 2, n)).astype(np.float32)
    many = w.copy()
    update_many(many, v, act, rew, vn, term, idx, np.array([0, 2]), 4e-4, 0.995)
    for i in range(t):
        one = w[i].copy()
        if i != 1:
            sequential_update_2(one, v[i], act[i], rew[i], vn[i], term[i], idx[i], 4e-4, 0.995)
        assert np.array_equal(many[i], one), i


MOUNTAINCAR = ["env.id=MountainCar-v0", "env.kwargs={}", "agent.alpha=1e-5", "run.episodes=12"]


@pytest.mark.parametrize(
    "overrides",
    [
        ["run.episodes=25"],
        ["run.episodes=25", "reservoir.mask_seed=null"],
        MOUNTAINCAR,
        [*MOUNTAINCAR, "agent.bootstrap_truncated=false"],
    ],
    ids=[
        "cartpole-2-actions",
        "cartpole-mask-per-seed",
        "mountaincar-3",
        "mountaincar-time-limit-terminal",
    ],
)
def test_train_many_equals_each_seed_alone(tmp_path, overrides):
    recipe = load_recipe(None, [*overrides, "run.state_interval_s=0"])
    seeds = [0, 5, 9]
    last = recipe.run.episodes
    dirs = [RunDirectory.create(tmp_path / "lockstep", f"s{s}") for s in seeds]
    summaries = train_many(recipe, seeds, dirs)
    assert [s["status"] for s in summaries] == ["completed"] * 3
    for s, d in zip(seeds, dirs, strict=True):
        alone, _ = train_alone_in(tmp_path, recipe, s)
        assert without_timing(d.read_episodes()) == without_timing(alone.read_episodes())
        assert np.array_equal(d.load_checkpoint(last)[1], alone.load_checkpoint(last)[1])
        assert d.read_summary()["episodes"] == last
    # the trials differ from each other (different seeds)
    assert not np.array_equal(dirs[0].load_checkpoint(last)[1], dirs[1].load_checkpoint(last)[1])


def test_a_diverging_trial_stops_alone(tmp_path):
    recipe = load_recipe(None, ["run.episodes=6", "agent.alpha=5", "agent.batch=32"])
    dirs = [RunDirectory.create(tmp_path, f"s{s}") for s in (0, 1)]
    summaries = train_many(recipe, [0, 1], dirs)
    assert {s["status"] for s in summaries} == {"diverged"}


@pytest.mark.parametrize(
    "extra",
    [[], ["backend.dde.noise_strength=1e-6", "backend.dde.reset_mode=rest"]],
    ids=["keep", "noisy-rest"],
)
def test_dde_lockstep_equals_each_seed_alone(tmp_path, extra):
    recipe = load_recipe(
        str(LAB_CONFIGS / "mountaincar_dde.yaml"),
        ["run.episodes=3", "run.state_interval_s=0", "agent.batch=32", *extra],
    )
    seeds = [0, 1]
    dirs = [RunDirectory.create(tmp_path / "lockstep", f"s{s}") for s in seeds]
    train_many(recipe, seeds, dirs)
    for s, d in zip(seeds, dirs, strict=True):
        alone, be = train_alone_in(tmp_path, recipe, s)
        assert without_timing(d.read_episodes()) == without_timing(alone.read_episodes())
        assert np.array_equal(d.load_checkpoint(3)[1], alone.load_checkpoint(3)[1])
        # the saved state resumes as a single run would
        state = d.load_state()["backend"]
        ref = be.get_state()
        assert np.array_equal(state["single"]["x_history"], ref["single"]["x_history"])
        assert np.array_equal(state["single"]["y"], ref["single"]["y"])
