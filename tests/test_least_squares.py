"""The least-squares readouts (LSTD-Q, fitted Q iteration) against per-sample float64 sums.

The reference builds phi(s, a) = e_a (x) x for every stored transition in a
Python loop and solves the equations of labrl/least_squares.py's docstring
with numpy; the learner must agree with it, read the memory in chunks,
solve on schedule and resume from its state.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from labrl import least_squares as ls
from labrl import state_file
from labrl.agent import LinearQAgent, Readouts
from labrl.features import NodeFeatures
from labrl.recipe import load_recipe
from labrl.replay import ReplayMemory
from labrl.runs import RunDirectory
from labrl.trial import Seeds, make_learner
from tests.test_loop import train_run

N, A = 6, 3


def wrapped_memory(rng, capacity=90, adds=130, n=N, n_actions=A, p_term=0.15):
    """A memory that has wrapped around (older transitions overwritten), some of whose
    transitions share a node vector (v_n = the previous v_{n+1})."""
    m = ReplayMemory(capacity, n)
    v = rng.random(n, dtype=np.float32)
    for _ in range(adds):
        v_next = rng.random(n, dtype=np.float32)
        m.add(v, int(rng.integers(n_actions)), float(rng.choice([0.0, -1.0])), v_next,
              bool(rng.random() < p_term))  # fmt: skip
        v = v_next if rng.random() < 0.7 else rng.random(n, dtype=np.float32)
    return m


def features_of(f: NodeFeatures, v):
    return np.array([f.transform(row) for row in v], dtype=np.float64)


def reference_lstdq(x, act, r, xn, term, w, gamma, ridge):
    """One LSTD-Q solve with explicit phi vectors, one transition at a time."""
    n_act, f = w.shape
    big = ridge * np.eye(n_act * f)
    b = np.zeros(n_act * f)
    for j in range(len(r)):
        phi = np.zeros(n_act * f)
        phi[act[j] * f : (act[j] + 1) * f] = x[j]
        phi_next = np.zeros(n_act * f)
        if not term[j]:
            p = int(np.argmax(w @ xn[j]))
            phi_next[p * f : (p + 1) * f] = xn[j]
        big += np.outer(phi, phi - gamma * phi_next)
        b += r[j] * phi
    return np.linalg.solve(big, b).reshape(n_act, f)


def reference_fqi(x, act, r, xn, term, w, gamma, ridge, rounds):
    n_act, f = w.shape
    for _ in range(rounds):
        y = np.array([r[j] + (0.0 if term[j] else gamma * np.max(w @ xn[j]))
                      for j in range(len(r))])  # fmt: skip
        rows = [act == a for a in range(n_act)]
        w = np.stack([np.linalg.solve(x[k].T @ x[k] + ridge * np.eye(f), x[k].T @ y[k])
                      for k in rows])  # fmt: skip
    return w


def stored(m: ReplayMemory, f: NodeFeatures):
    n = m.size
    return (features_of(f, m.v[:n]), m.action[:n], m.reward[:n].astype(np.float64),
            features_of(f, m.v_next[:n]), m.terminated[:n])  # fmt: skip


@pytest.mark.parametrize("bias", [True, False])
def test_lstdq_equals_the_per_sample_float64_reference(bias):
    rng = np.random.default_rng(0)
    m = wrapped_memory(rng)
    assert m.size == 90 and m.count == 130
    f = NodeFeatures(center=rng.random(N, dtype=np.float32) * 0.5,
                     scale=rng.random(N, dtype=np.float32) + 0.5, bias=bias)  # fmt: skip
    c, s = f.kernel_arrays(N)
    w0 = rng.uniform(-1, 1, (A, N + bias))
    x, act, r, xn, term = stored(m, f)
    expected = w0
    for _ in range(2):  # two LSPI rounds: the second takes pi from the first's solution
        expected = reference_lstdq(x, act, r, xn, term, expected, 0.9, 0.5)
    settings = ls.LeastSquaresSettings("lstdq", every=1, ridge=0.5, rounds=2)
    got = ls.solve(m, w0, settings, 0.9, c, s, bias)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-10)
    # the policy changed between rounds, so the second round mattered
    one = reference_lstdq(x, act, r, xn, term, w0, 0.9, 0.5)
    assert not np.allclose(one, expected)
    # chunks of 7 transitions give the same sums
    chunks = ls.memory_chunks(m, c, s, bias, chunk=7)
    assert len(chunks) == 13 and sum(len(t.reward) for t in chunks) == 90
    g, b = ls.gram(chunks, A)
    np.testing.assert_allclose(ls.lstdq_solve(chunks, g, b, w0, 0.9, 0.5), one, rtol=1e-9,
                               atol=1e-10)  # fmt: skip


def test_fqi_equals_the_per_sample_float64_reference():
    rng = np.random.default_rng(1)
    m = wrapped_memory(rng)
    f = NodeFeatures(center=np.full(N, 0.5, np.float32), bias=True)
    c, s = f.kernel_arrays(N)
    w0 = rng.uniform(-1, 1, (A, N + 1))
    x, act, r, xn, term = stored(m, f)
    expected = reference_fqi(x, act, r, xn, term, w0, 0.95, 2.0, 4)
    settings = ls.LeastSquaresSettings("fqi", every=1, ridge=2.0, rounds=4)
    np.testing.assert_allclose(ls.solve(m, w0, settings, 0.95, c, s, True), expected,
                               rtol=1e-9, atol=1e-10)  # fmt: skip


def test_lstdq_recovers_a_tabular_q_function():
    """One-hot features of a 3-state chain: LSTD-Q's fixed point is Q of the greedy policy."""
    # states 0 -> 1 -> 2 (terminal after 2); action 0 moves on with reward -1, action 1
    # stays with reward -2; every (state, action) is stored once
    m = ReplayMemory(16, 3)
    eye = np.eye(3, dtype=np.float32)
    for s_ in range(3):
        m.add(eye[s_], 0, -1.0, eye[min(s_ + 1, 2)], s_ == 2)
        m.add(eye[s_], 1, -2.0, eye[s_], False)
    gamma = 0.9
    w = ls.solve(m, np.zeros((2, 3)), ls.LeastSquaresSettings("lstdq", 1, 1e-9, 5), gamma,
                 np.zeros(3, np.float32), np.ones(3, np.float32), False)  # fmt: skip
    v2, v1 = -1.0, -1.0 - gamma * 1.0
    v0 = -1.0 + gamma * v1
    np.testing.assert_allclose(w[0], [v0, v1, v2], atol=1e-6)  # move on: the greedy policy
    np.testing.assert_allclose(w[1], [-2 + gamma * v0, -2 + gamma * v1, -2 + gamma * v2],
                               atol=1e-6)  # fmt: skip


def test_the_agent_solves_every_k_transitions_and_resumes_from_its_state():
    rng = np.random.default_rng(2)
    m = wrapped_memory(rng, capacity=200, adds=60)
    f = NodeFeatures(center=np.full(N, 0.5, np.float32), bias=True)
    settings = ls.LeastSquaresSettings("lstdq", every=50, ridge=1.0, rounds=2)
    w0 = rng.uniform(-0.1, 0.1, (A, N + 1)).astype(np.float32)
    a = LinearQAgent(w0.copy(), 0.0, 0.9, np.random.default_rng(3), "least_squares", f,
                     least_squares=settings)  # fmt: skip
    state_before = a.rng.bit_generator.state
    assert a.learn(m, 32) and a.solver.solves == 1 and a.solver.next_at == 110
    c, s = f.kernel_arrays(N)
    expected = ls.solve(m, w0, settings, 0.9, c, s, True).astype(np.float32)
    assert np.array_equal(a.weights, expected)
    assert a.rng.bit_generator.state == state_before  # no minibatch drawn
    solved = a.weights.copy()
    for _ in range(49):  # 109 stored: no solve yet
        m.add(rng.random(N, dtype=np.float32), 1, -1.0, rng.random(N, dtype=np.float32), False)
        a.learn(m, 32)
    assert np.array_equal(a.weights, solved) and a.solver.solves == 1
    buf = io.BytesIO()
    state_file.write(buf, {"w": a.weights, "learner": a.learner_state()})
    buf.seek(0)
    saved = state_file.read(buf)
    b = LinearQAgent(np.zeros_like(w0), 0.0, 0.9, np.random.default_rng(3), "least_squares",
                     NodeFeatures(bias=True), least_squares=settings)  # fmt: skip
    b.weights[:] = saved["w"]
    b.load_learner_state(saved["learner"])
    assert b.solver.state() == {"next_at": 110, "solves": 1} and b.features == f
    m.add(rng.random(N, dtype=np.float32), 2, 0.0, rng.random(N, dtype=np.float32), True)
    assert a.learn(m, 32) and b.learn(m, 32)
    assert a.solver.solves == b.solver.solves == 2
    assert np.array_equal(a.weights, b.weights) and not np.array_equal(a.weights, solved)


def test_readouts_solve_each_trial_as_alone():
    rngs = [np.random.default_rng(10 + i) for i in range(2)]
    feats = [NodeFeatures(center=np.full(N, 0.1 * (i + 1), np.float32), bias=True)
             for i in range(2)]  # fmt: skip
    settings = ls.LeastSquaresSettings("fqi", every=40, ridge=1.0, rounds=3)
    w0 = np.random.default_rng(0).uniform(-0.1, 0.1, (2, A, N + 1)).astype(np.float32)
    group = Readouts(w0.copy(), [np.random.default_rng(i) for i in range(2)], 0.0, 0.9,
                     "least_squares", 100, 8, feats, least_squares=settings)  # fmt: skip
    alone = [LinearQAgent(w0[i].copy(), 0.0, 0.9, np.random.default_rng(i), "least_squares",
                          feats[i], least_squares=settings) for i in range(2)]  # fmt: skip
    memories = [ReplayMemory(100, N) for _ in range(2)]
    for _ in range(45):
        for i in range(2):
            t = (rngs[i].random(N, dtype=np.float32), int(rngs[i].integers(A)), -1.0,
                 rngs[i].random(N, dtype=np.float32), False)  # fmt: skip
            group.memories[i].add(*t)
            memories[i].add(*t)
        assert group.learn([0, 1]) == []
        for i in range(2):
            alone[i].learn(memories[i], 8)
    for i in range(2):
        assert group.agents[i].solver.solves == 1
        assert np.array_equal(group.weights[i], alone[i].weights)


def test_the_recipe_makes_a_least_squares_learner():
    recipe = load_recipe(None, ["agent.update=lstdq", "agent.solve_every=500",
                                "agent.ridge=3", "agent.solve_rounds=2"])  # fmt: skip
    agent, _ = make_learner(recipe, Seeds(0), 2, 10)
    assert agent.update_rule == "least_squares"
    assert agent.solver.settings == ls.LeastSquaresSettings("lstdq", 500, 3.0, 2)
    with pytest.raises(ValueError, match="method"):
        ls.LeastSquaresSettings("ridge")
    with pytest.raises(ValueError, match="go together"):
        LinearQAgent(np.zeros((2, 4), np.float32), 0.1, 0.9, np.random.default_rng(0),
                     "least_squares")  # fmt: skip


def test_an_interrupted_lstdq_run_resumes_bit_for_bit(tmp_path):
    overrides = ["run.episodes=10", "run.state_interval_s=0", "agent.update=lstdq",
                 "agent.readout=centered", "agent.solve_every=60", "agent.batch=32"]  # fmt: skip

    def stop_at_6(row):
        if row["episode"] == 6:
            raise KeyboardInterrupt

    rd = RunDirectory.create(tmp_path, "resumed")
    with pytest.raises(KeyboardInterrupt):
        train_run(tmp_path, overrides, on_episode=stop_at_6, run_dir=rd)
    saved = rd.load_state()
    assert saved["learner"]["least_squares"]["solves"] >= 1
    train_run(tmp_path, overrides, resume=True, run_dir=rd)
    whole, _ = train_run(tmp_path, overrides, name="whole")
    cols = ["episode", "return", "steps", "total_steps"]
    assert [[r[c] for c in cols] for r in rd.read_episodes()] == [
        [r[c] for c in cols] for r in whole.read_episodes()
    ]
    assert np.array_equal(rd.load_checkpoint(10)[1], whole.load_checkpoint(10)[1])
    assert whole.load_state()["learner"]["least_squares"]["solves"] >= 2
