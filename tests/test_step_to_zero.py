"""A step that falls to 0 (``agent.alpha_zero_at`` T, ``agent.alpha_shape``): a learner that
stops after T minibatches."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labrl.agent import LinearQAgent
from labrl.errors import RecipeError
from labrl.features import NodeFeatures
from labrl.recipe import load_recipe
from labrl.trial import Seeds, make_learner
from labrl.update_reference import reference_update
from tests.test_agent import memory_with
from tests.test_loop import train_run

N = 20


def _agent(w0: np.ndarray, **kw) -> LinearQAgent:
    f = NodeFeatures(center=np.full(N, 0.5, np.float32), bias=True)
    return LinearQAgent(w0.copy(), 0.4, 0.95, np.random.default_rng(1), features=f, nlms=True,
                        **kw)  # fmt: skip


@pytest.mark.parametrize(
    ("shape", "hold", "step"),
    [
        ("linear", 0, lambda n: 0.4 * (1 - min(n / 4, 1))),
        ("cosine", 0, lambda n: 0.4 * 0.5 * (1 + math.cos(math.pi * min(n / 4, 1)))),
        ("linear", 2, lambda n: 0.4 * (1 - min(max(n - 2, 0) / 2, 1))),
    ],
)
def test_each_minibatch_takes_the_scheduled_step_then_none(shape, hold, step):
    rng = np.random.default_rng(0)
    m = memory_with(rng, 100, N, 3)
    w0 = rng.uniform(-0.1, 0.1, (3, N + 1)).astype(np.float32)
    agent = _agent(w0, alpha_zero_at=4, alpha_shape=shape, alpha_hold=hold)
    draw = np.random.default_rng(1)  # the agent's minibatches, drawn again
    ref = w0.astype(np.float64)
    for n in range(4):
        assert agent.step_size() == pytest.approx(step(n), abs=1e-15)
        idx = m.sample_indices(draw, 16)
        agent.learn(m, 16)
        ref = reference_update(ref, m.v, m.action, m.reward, m.v_next, m.terminated, idx,
                               step(n), 0.95, center=np.full(N, 0.5, np.float32), bias=True,
                               nlms=True)  # fmt: skip
    np.testing.assert_allclose(agent.weights, ref, rtol=1e-4, atol=2e-6)
    assert np.abs(agent.weights - w0).max() > 1e-3  # it did learn before T
    stopped = agent.weights.copy()
    for _ in range(5):  # after T minibatches: step 0, the readout no longer moves
        assert agent.step_size() == 0.0
        agent.learn(m, 16)
    assert np.array_equal(agent.weights, stopped)


def test_a_resumed_agent_takes_the_step_where_it_left_off():
    rng = np.random.default_rng(0)
    m = memory_with(rng, 100, N, 3)
    w0 = rng.uniform(-0.1, 0.1, (3, N + 1)).astype(np.float32)
    agent = _agent(w0, alpha_zero_at=10)
    for _ in range(3):
        agent.learn(m, 16)
    resumed = _agent(agent.weights, alpha_zero_at=10)
    assert resumed.step_size() == 0.4
    resumed.load_learner_state(agent.learner_state())
    assert resumed.step_size() == agent.step_size() == pytest.approx(0.4 * 0.7)


def test_the_recipe_keys_reach_the_agent_and_one_schedule_at_a_time():
    recipe = load_recipe(None, ["agent.alpha_zero_at=5000", "agent.alpha_shape=cosine"])
    agent, _ = make_learner(recipe, Seeds(0), 2, 10)
    assert (agent.alpha_zero_at, agent.alpha_shape) == (5000, "cosine")
    assert agent.step_size() == agent.alpha
    with pytest.raises(RecipeError, match="alpha_zero_at"):
        load_recipe(None, ["agent.alpha_zero_at=5000", "agent.alpha_decay=100"])
    with pytest.raises(RecipeError, match="alpha_hold"):
        load_recipe(None, ["agent.alpha_zero_at=5000", "agent.alpha_hold=5000"])
    with pytest.raises(RecipeError, match="alpha_shape"):
        load_recipe(None, ["agent.alpha_shape=step"])


@pytest.mark.parametrize("greedy", [True, False])
def test_a_stopped_readout_acts_greedily_when_the_recipe_says_so(tmp_path, greedy):
    overrides = ["run.episodes=8", "agent.batch=16", "agent.alpha_zero_at=60",
                 f"agent.greedy_when_stopped={str(greedy).lower()}"]  # fmt: skip
    run_dir, _ = train_run(tmp_path, overrides)
    rows = run_dir.read_episodes()
    learned = [int(r["total_steps"]) - 16 + 1 for r in rows]  # minibatches by each episode end
    first = next(k for k, n in enumerate(learned) if n >= 60) + 1  # starts after the stop
    assert 1 < first < len(rows)
    for k, r in enumerate(rows):
        scheduled = 0.01 + 0.99 * math.exp(-0.04 * k)
        expected = 0.0 if greedy and k >= first else scheduled
        assert float(r["epsilon"]) == pytest.approx(expected, abs=1e-6)
    with pytest.raises(RecipeError, match="greedy_when_stopped"):
        load_recipe(None, ["agent.greedy_when_stopped=true"])
