"""Node features and the learners beyond Eq. (4): target readout, Double Q, NLMS.

Each option of the compiled update against the plain float64 numpy
reference, the features the agent acts on against the kernel's, and the
learner's resumable state.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from labrl import state_file
from labrl.agent import LinearQAgent, Readouts
from labrl.features import NodeFeatures, apply_features
from labrl.replay import ReplayMemory
from labrl.update_kernel import options, sequential_update_many
from labrl.update_reference import reference_update
from tests.test_agent import memory_with

N = 60


def filled_memory(rng, size=200, n=N, n_actions=2, p_term=0.1):
    return memory_with(rng, size, n, n_actions, p_term)


def some_features(rng, n=N, bias=True):
    return NodeFeatures(
        center=rng.random(n, dtype=np.float32) * 0.5 + 0.25,
        scale=(rng.random(n, dtype=np.float32) + 0.5) * 4,
        bias=bias,
    )


def test_transform_is_the_kernels_features_bit_for_bit():
    rng = np.random.default_rng(0)
    f = some_features(rng)
    v = rng.random(N, dtype=np.float32)
    x = f.transform(v)
    assert x.dtype == np.float32 and x.shape == (N + 1,) and f.n_features(N) == N + 1
    assert x[-1] == 1.0
    expected = (v - f.center) * f.scale  # numpy float32: one rounding per operation
    assert np.array_equal(x[:N].view(np.uint32), expected.view(np.uint32))
    out = np.empty(N + 1, np.float32)  # what the update computes from a stored vector
    c, s = f.kernel_arrays(N)
    apply_features(v, c, s, True, out)
    assert np.array_equal(out.view(np.uint32), x.view(np.uint32))
    # identity: x is v itself; c = 0, s = 1 leave it unchanged in the kernel too
    ident = NodeFeatures()
    assert ident.is_identity and ident.transform(v) is v and ident.n_features(N) == N
    v[3] = -0.0
    c, s = ident.kernel_arrays(N)
    apply_features(v, c, s, False, out[:N])
    assert np.array_equal(out[:N].view(np.uint32), v.view(np.uint32))


def test_features_validate_and_round_trip_through_the_state_file():
    rng = np.random.default_rng(1)
    f = some_features(rng)
    with pytest.raises(ValueError, match="node values"):
        f.n_features(N + 1)
    with pytest.raises(ValueError, match="differ"):
        NodeFeatures(center=np.zeros(3), scale=np.ones(4))
    buf = io.BytesIO()
    state_file.write(buf, {"f": f.state(), "g": NodeFeatures(scale=f.scale).state()})
    buf.seek(0)
    back = state_file.read(buf)
    assert NodeFeatures.from_state(back["f"]) == f
    g = NodeFeatures.from_state(back["g"])
    assert g.center is None and np.array_equal(g.scale, f.scale) and not g.bias
    assert g != f


CASES = [
    dict(features=False, target="live", nlms=False),  # the general kernel on x = v
    dict(features=True, target="live", nlms=False),
    dict(features=False, target="target", nlms=False),
    dict(features=True, target="double", nlms=False),
    dict(features=False, target="double", nlms=False),
    dict(features=False, target="live", nlms=True),
    dict(features=True, target="target", nlms=True),
]


@pytest.mark.parametrize("n_actions", [2, 3, 4])
@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(f"{k}={v}" for k, v in c.items()))
def test_each_option_equals_the_float64_reference(case, n_actions):
    rng = np.random.default_rng(2 + n_actions)
    m = filled_memory(rng, n_actions=n_actions)
    f = some_features(rng) if case["features"] else NodeFeatures()
    F = f.n_features(N)
    w = rng.uniform(-0.1, 0.1, (n_actions, F)).astype(np.float32)
    wt = rng.uniform(-0.1, 0.1, (n_actions, F)).astype(np.float32)  # w~ unlike w
    idx = rng.integers(0, m.size, 64)
    alpha = 0.5 if case["nlms"] else 2e-3
    c, s = f.kernel_arrays(N)
    opts = options(w[None], target_weights=wt[None].copy(), updates=np.ones(1, np.int64),
                   target_every=1000, center=c[None], scale=s[None], bias=f.bias,
                   max_from=case["target"], nlms=case["nlms"], nlms_eps=0.5)  # fmt: skip
    opts = (False, *opts[1:])  # the general kernel even for x = v
    got = w.copy()
    mem = (m.v, m.action, m.reward, m.v_next, m.terminated)
    sequential_update_many(got[None], m.arrays(), idx[None], np.zeros(1, np.int64), alpha, 0.95,
                           opts)  # fmt: skip
    ref = reference_update(w, *mem, idx, alpha, 0.95, target_weights=wt, center=f.center,
                           scale=f.scale, bias=f.bias, max_from=case["target"],
                           nlms=case["nlms"], nlms_eps=0.5)  # fmt: skip
    assert np.abs(got - w).max() > 1e-3  # it did move
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=2e-6)
    assert np.array_equal(opts[1][0], wt)  # w~ is read, never written, between refreshes
    if case["target"] != "live":  # the max term really came from w~
        plain = reference_update(w, *mem, idx, alpha, 0.95, center=f.center, scale=f.scale,
                                 bias=f.bias, nlms=case["nlms"], nlms_eps=0.5)  # fmt: skip
        assert np.abs(plain - ref).max() > 1e-4


def test_double_q_takes_the_argmax_from_the_live_weights_and_the_value_from_the_target():
    n = 2
    m = ReplayMemory(1, n)
    # v = e_0, w_0 = 0, r = 0, alpha = gamma = 1: w_0[0] becomes the max term M(x')
    m.add(np.array([1.0, 0.0], np.float32), 0, 0.0, np.ones(n, np.float32), False)
    w = np.array([[0.0, 0.0], [1.0, 1.0]], np.float32)  # live: action 1 best, Q' = 2
    wt = np.array([[5.0, 5.0], [-1.0, -1.0]], np.float32)  # target: action 0 best, Q' = 10
    expect = {"live": 2.0, "target": 10.0, "double": -2.0}
    for mode, m_next in expect.items():
        agent = LinearQAgent(w.copy(), 1.0, 1.0, np.random.default_rng(0), target=mode,
                             target_every=10**6)  # fmt: skip
        if mode != "live":
            agent._opts[2][0] = 1  # past the refresh of minibatch 0: keep this w~
            agent.target_weights[:] = wt
        agent.learn(m, 1)
        assert agent.weights[0, 0] == pytest.approx(m_next), mode


def test_nlms_step_reaches_the_target_in_one_step():
    """alpha 1, eps 0: w_a . x equals the TD target after one normalised step."""
    rng = np.random.default_rng(5)
    m = ReplayMemory(1, N)
    x = rng.random(N, dtype=np.float32) * 10
    m.add(x, 1, -3.0, x, True)
    w0 = rng.uniform(-0.1, 0.1, (2, N)).astype(np.float32)
    agent = LinearQAgent(w0.copy(), 1.0, 0.9, np.random.default_rng(0), nlms=True, nlms_eps=0.0)
    agent.learn(m, 1)
    assert agent.q_values(x)[1] == pytest.approx(-3.0, rel=1e-5)
    plain = LinearQAgent(w0.copy(), 1e-3, 0.9, np.random.default_rng(0))
    plain.learn(m, 1)
    assert plain.q_values(x)[1] != pytest.approx(-3.0, rel=1e-3)


def test_target_weights_refresh_every_k_minibatches():
    rng = np.random.default_rng(6)
    m = filled_memory(rng)
    w0 = rng.uniform(-0.1, 0.1, (2, N)).astype(np.float32)
    agent = LinearQAgent(w0.copy(), 2e-3, 0.95, np.random.default_rng(1), target="target",
                         target_every=3)  # fmt: skip
    ref_rng = np.random.default_rng(1)
    w, wt = w0.astype(np.float64), None
    for u in range(7):
        if u % 3 == 0:
            wt = w.copy()
        assert agent.learn(m, 32)
        idx = m.sample_indices(ref_rng, 32)
        w = reference_update(w, m.v, m.action, m.reward, m.v_next, m.terminated, idx, 2e-3, 0.95,
                             target_weights=wt, max_from="target")  # fmt: skip
        np.testing.assert_allclose(agent.weights, w, rtol=1e-4, atol=2e-6)
        np.testing.assert_allclose(agent.target_weights, wt, rtol=1e-4, atol=2e-6)
    assert agent.updates == 7


@pytest.mark.parametrize("target", ["live", "target", "double"])
def test_readouts_with_options_learn_each_trial_as_alone(target):
    rng = np.random.default_rng(7)
    feats = [some_features(np.random.default_rng(30 + i)) for i in range(3)]
    w0 = rng.uniform(-0.1, 0.1, (3, 3, N + 1)).astype(np.float32)
    kw = dict(target=target, target_every=2, nlms=target == "double", nlms_eps=2.0)
    group = Readouts(w0, [np.random.default_rng(s) for s in (1, 2, 3)], 1e-3, 0.9, "sequential",
                     200, 16, features=feats, **kw)  # fmt: skip
    alone = [LinearQAgent(w0[i].copy(), 1e-3, 0.9, np.random.default_rng(i + 1),
                          features=feats[i], **kw) for i in range(3)]  # fmt: skip
    mems = [filled_memory(np.random.default_rng(40 + i), n_actions=3) for i in range(3)]
    for i, mm in enumerate(mems):
        group.memories[i].load_state(mm.state())
    for step in range(5):
        trials = [0, 2] if step == 1 else [0, 1, 2]
        assert group.learn(trials) == []
        for i in trials:
            assert alone[i].learn(mems[i], 16)
    v = rng.random(N, dtype=np.float32)
    for i in range(3):
        assert np.array_equal(group.weights[i], alone[i].weights), i
        assert group.agents[i].updates == alone[i].updates
        assert group.agents[i].act(v, 0.0) == alone[i].act(v, 0.0)
        q = group.weights[i] @ feats[i].transform(v)
        assert np.array_equal(group.agents[i].q_values(v), q)
        if target != "live":
            assert np.array_equal(group.agents[i].target_weights, alone[i].target_weights)


def test_learner_state_resumes_bit_for_bit():
    """A readout saved mid-way (w, w~, the minibatch count, features) and restored into a
    fresh one continues exactly as the original."""
    rng = np.random.default_rng(8)
    f = some_features(rng)
    m = filled_memory(rng)
    w0 = rng.uniform(-0.1, 0.1, (2, N + 1)).astype(np.float32)
    kw = dict(features=f, target="double", target_every=3, nlms=True, nlms_eps=1.0)
    a = LinearQAgent(w0.copy(), 0.05, 0.95, np.random.default_rng(2), **kw)
    for _ in range(4):
        a.learn(m, 16)
    buf = io.BytesIO()
    state_file.write(buf, {"w": a.weights, "rng": a.rng.bit_generator.state,
                           "learner": a.learner_state()})  # fmt: skip
    buf.seek(0)
    saved = state_file.read(buf)
    b = LinearQAgent(np.zeros_like(w0), 0.05, 0.95, np.random.default_rng(99),
                     features=NodeFeatures(bias=True), target="double", target_every=3,
                     nlms=True)  # fmt: skip
    b.weights[:] = saved["w"]
    b.rng.bit_generator.state = saved["rng"]
    b.load_learner_state(saved["learner"])
    assert b.features == f and b.updates == 4
    for _ in range(4):  # the refresh at minibatch 6 must happen in both
        a.learn(m, 16)
        b.learn(m, 16)
    assert np.array_equal(a.weights, b.weights)
    assert np.array_equal(a.target_weights, b.target_weights)
    paper = LinearQAgent(np.zeros((2, N + 1), np.float32), 0.05, 0.95, rng)
    with pytest.raises(ValueError, match="do not fit"):  # x = v readout, centred state
        LinearQAgent(np.zeros((2, N), np.float32), 0.05, 0.95, rng).load_learner_state(
            {"updates": 0, "features": NodeFeatures(center=f.center).state()}
        )
    with pytest.raises(ValueError, match="do not fit"):
        paper.load_learner_state({"updates": 0, "features": f.state()})


def test_acting_sees_the_features_the_kernel_learns_from():
    rng = np.random.default_rng(7)
    feats = NodeFeatures(
        center=rng.random(N, dtype=np.float32), scale=rng.random(N, dtype=np.float32), bias=True
    )
    weights = rng.uniform(-1, 1, (3, N + 1)).astype(np.float32)
    agents = Readouts(weights[None], [rng], 1e-3, 0.9, "sequential", 10, 4, features=feats).agents
    for v in rng.random((3, N), dtype=np.float32):  # one buffer reused step after step
        assert np.array_equal(agents[0].q_values(v), weights @ feats.transform(v))
        assert agents[0].act(v, 0.0) == int(np.argmax(weights @ feats.transform(v)))
