"""Acting with averaged weights (``agent.average_tau`` tau_w): w_bar += (s_n / alpha)
(w - w_bar) / tau_w per minibatch; Eq. (4) learns on the live w."""

from __future__ import annotations

import io

import numpy as np
import pytest

from labrl import state_file
from labrl.agent import LinearQAgent, Readouts
from labrl.errors import RecipeError
from labrl.features import NodeFeatures
from labrl.recipe import load_recipe
from labrl.trial import Seeds, make_learner
from tests.test_agent import memory_with
from tests.test_loop import train_run

N = 20
F = NodeFeatures(center=np.full(N, 0.5, np.float32), bias=True)


def _agent(w0: np.ndarray, **kw) -> LinearQAgent:
    return LinearQAgent(w0.copy(), 0.2, 0.95, np.random.default_rng(1), features=F, nlms=True,
                        **kw)  # fmt: skip


def test_the_agent_acts_with_the_average_and_learns_as_without_it():
    rng = np.random.default_rng(0)
    m = memory_with(rng, 100, N, 3)
    w0 = rng.uniform(-0.1, 0.1, (3, N + 1)).astype(np.float32)
    averaged, plain = _agent(w0, average_tau=4), _agent(w0)
    expected = w0.copy()
    for _ in range(6):
        averaged.learn(m, 16)
        plain.learn(m, 16)
        expected += np.float32(1 / 4) * (plain.weights - expected)
    assert np.array_equal(averaged.weights, plain.weights)  # the live w learns unchanged
    np.testing.assert_allclose(averaged.acting_weights, expected, rtol=1e-6, atol=1e-7)
    assert np.abs(averaged.acting_weights - averaged.weights).max() > 1e-3
    v = rng.uniform(0, 1, N).astype(np.float32)
    x = np.append(v - 0.5, 1.0).astype(np.float32)
    np.testing.assert_allclose(averaged.q_values(v), expected @ x, rtol=1e-5, atol=1e-6)
    assert plain.acting_weights is plain.weights  # without averaging: the live weights


def test_the_average_moves_with_the_step_and_stops_with_it():
    rng = np.random.default_rng(1)
    m = memory_with(rng, 100, N, 3)
    w0 = rng.uniform(-0.1, 0.1, (3, N + 1)).astype(np.float32)
    a = _agent(w0, average_tau=3, alpha_zero_at=4, alpha_hold=2)  # steps 0.2, 0.2, 0.2, 0.1
    expected = w0.copy()
    for rate in (1 / 3, 1 / 3, 1 / 3, 0.5 / 3):
        a.learn(m, 16)
        expected += np.float32(rate) * (a.weights - expected)
    np.testing.assert_allclose(a.acting_weights, expected, rtol=1e-6, atol=1e-7)
    stopped = a.acting_weights.copy()
    for _ in range(3):  # step 0: neither w nor w_bar moves
        a.learn(m, 16)
    assert np.array_equal(a.acting_weights, stopped)


def test_readouts_average_each_trial_as_alone():
    rng = np.random.default_rng(3)
    w0 = rng.uniform(-0.1, 0.1, (2, 3, N + 1)).astype(np.float32)
    group = Readouts(w0.copy(), [np.random.default_rng(i) for i in range(2)], 0.3, 0.95,
                     "sequential", 100, 8, F, nlms=True, average_tau=5)  # fmt: skip
    alone = [LinearQAgent(w0[i].copy(), 0.3, 0.95, np.random.default_rng(i), features=F,
                          nlms=True, average_tau=5) for i in range(2)]  # fmt: skip
    memories = [memory_with(np.random.default_rng(10 + i), 100, N, 3) for i in range(2)]
    for i in range(2):
        group.memories[i].load_state(memories[i].state())
    for step in range(6):
        trials = [0, 1] if step % 3 else [0]
        assert group.learn(trials) == []
        for i in trials:
            alone[i].learn(memories[i], 8)
    for i in range(2):
        assert np.array_equal(group.weights[i], alone[i].weights)
        assert np.array_equal(group.agents[i].acting_weights, alone[i].acting_weights)


def test_the_average_resumes_through_the_state_file():
    rng = np.random.default_rng(4)
    m = memory_with(rng, 100, N, 3)
    w0 = rng.uniform(-0.1, 0.1, (3, N + 1)).astype(np.float32)
    a = _agent(w0, average_tau=4)
    for _ in range(3):
        a.learn(m, 16)
    buf = io.BytesIO()
    state_file.write(buf, {"w": a.weights, "rng": a.rng.bit_generator.state,
                           "learner": a.learner_state()})  # fmt: skip
    buf.seek(0)
    saved = state_file.read(buf)
    b = _agent(np.zeros_like(w0), average_tau=4)
    b.weights[:] = saved["w"]
    b.rng.bit_generator.state = saved["rng"]
    b.load_learner_state(saved["learner"])
    for _ in range(3):
        a.learn(m, 16)
        b.learn(m, 16)
    assert np.array_equal(a.acting_weights, b.acting_weights)


def test_checkpoints_hold_the_weights_the_agent_acts_with(tmp_path):
    overrides = ["run.episodes=3", "agent.batch=32", "agent.readout=centered", "agent.nlms=true",
                 "agent.alpha=0.01"]  # fmt: skip
    avg, _ = train_run(tmp_path, [*overrides, "agent.average_tau=50"], name="avg")
    live, _ = train_run(tmp_path, overrides, name="live")
    state = avg.load_state()  # saved at the last episode, with its checkpoint
    assert np.array_equal(avg.load_checkpoint(3)[1], state["learner"]["average_weights"])
    assert np.abs(state["learner"]["average_weights"] - state["weights"]).max() > 1e-4
    assert np.array_equal(live.load_checkpoint(3)[1], live.load_state()["weights"])


def test_the_recipe_key_reaches_the_agent():
    agent, _ = make_learner(load_recipe(None, ["agent.average_tau=300"]), Seeds(0), 2, 10)
    assert agent.average_tau == 300 and agent.acting_weights is not agent.weights
    with pytest.raises(RecipeError, match="average_tau"):
        load_recipe(None, ["agent.average_tau=300", "agent.update=fqi"])
