"""A decaying step (``agent.alpha_decay``): alpha / (1 + n / tau) after n minibatches."""

from __future__ import annotations

import numpy as np
import pytest

from labrl.agent import LinearQAgent, Readouts
from labrl.features import NodeFeatures
from labrl.recipe import load_recipe
from labrl.trial import Seeds, make_learner
from labrl.update_reference import reference_update
from tests.test_agent import memory_with

N = 20


def test_each_minibatch_takes_alpha_over_one_plus_n_over_tau():
    rng = np.random.default_rng(0)
    m = memory_with(rng, 100, N, 3)
    f = NodeFeatures(center=np.full(N, 0.5, np.float32), bias=True)
    w0 = rng.uniform(-0.1, 0.1, (3, N + 1)).astype(np.float32)
    agent = LinearQAgent(w0.copy(), 0.4, 0.95, np.random.default_rng(1), features=f, nlms=True,
                         alpha_decay=2)  # fmt: skip
    draw = np.random.default_rng(1)  # the agent's minibatches, drawn again
    ref = w0.astype(np.float64)
    for n in range(5):
        assert agent.step_size() == 0.4 / (1 + n / 2)
        idx = m.sample_indices(draw, 16)
        agent.learn(m, 16)
        ref = reference_update(ref, m.v, m.action, m.reward, m.v_next, m.terminated, idx,
                               0.4 / (1 + n / 2), 0.95, center=f.center, bias=True,
                               nlms=True)  # fmt: skip
    np.testing.assert_allclose(agent.weights, ref, rtol=1e-4, atol=2e-6)
    constant = LinearQAgent(w0.copy(), 0.4, 0.95, np.random.default_rng(1), features=f, nlms=True)
    for _ in range(5):
        constant.learn(m, 16)
    assert constant.step_size() == 0.4 and np.abs(constant.weights - agent.weights).max() > 1e-3


@pytest.mark.parametrize(
    "schedule", [{"alpha_decay": 3}, {"alpha_zero_at": 5, "alpha_shape": "cosine"}]
)
def test_readouts_schedule_each_trial_by_its_own_count(schedule):
    """Each trial of a group takes its step from its own minibatch count, as alone: the
    decaying step and the step to 0 (tests/test_step_to_zero.py)."""
    rng = np.random.default_rng(3)
    f = NodeFeatures(center=np.full(N, 0.5, np.float32), bias=True)
    w0 = rng.uniform(-0.1, 0.1, (2, 3, N + 1)).astype(np.float32)
    group = Readouts(w0.copy(), [np.random.default_rng(i) for i in range(2)], 0.3, 0.95,
                     "sequential", 100, 8, f, nlms=True, **schedule)  # fmt: skip
    alone = [LinearQAgent(w0[i].copy(), 0.3, 0.95, np.random.default_rng(i), features=f,
                          nlms=True, **schedule) for i in range(2)]  # fmt: skip
    memories = [memory_with(np.random.default_rng(10 + i), 100, N, 3) for i in range(2)]
    for i in range(2):
        group.memories[i].load_state(memories[i].state())
    for step in range(7):  # trial 1 skips some minibatches: the two counts differ
        trials = [0, 1] if step % 3 else [0]
        assert group.learn(trials) == []
        for i in trials:
            alone[i].learn(memories[i], 8)
    assert group.agents[0].updates == 7 and group.agents[1].updates == 4
    if "alpha_zero_at" in schedule:  # trial 0 has stopped, trial 1 not yet
        assert group.agents[0].step_size() == 0.0 and group.agents[1].step_size() > 0.0
    for i in range(2):
        assert np.array_equal(group.weights[i], alone[i].weights)


def test_the_recipe_key_reaches_the_agent():
    agent, _ = make_learner(load_recipe(None, ["agent.alpha_decay=5000"]), Seeds(0), 2, 10)
    assert agent.alpha_decay == 5000 and agent.step_size() == agent.alpha


def test_the_averaged_update_counts_its_minibatches_for_the_step():
    """``agent.update: mean`` takes the decaying step too: its count of minibatches grows,
    alone and in a group, and is what ``step_size`` reads."""
    rng = np.random.default_rng(5)
    m = memory_with(rng, 60, N, 2)
    w0 = rng.uniform(-0.1, 0.1, (2, N)).astype(np.float32)
    agent = LinearQAgent(w0.copy(), 0.2, 0.9, np.random.default_rng(1), "mean", alpha_decay=4)
    group = Readouts(w0[None].copy(), [np.random.default_rng(1)], 0.2, 0.9, "mean", 60, 8,
                     alpha_decay=4)  # fmt: skip
    group.memories[0].load_state(m.state())
    for n in range(3):
        assert agent.step_size() == group.agents[0].step_size() == 0.2 / (1 + n / 4)
        agent.learn(m, 8)
        assert group.learn([0]) == []
    assert agent.updates == group.agents[0].updates == 3
    assert np.array_equal(agent.weights, group.weights[0])
