"""Eq. (3)-(4): the readout, the compiled sequential update and the epsilon schedule."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from labrl.agent import LinearQAgent, Readouts, epsilon_at, initial_weights
from labrl.replay import ReplayMemory
from labrl.update_kernel import (
    all_finite,
    mean_update,
    options,
    sequential_update,
    sequential_update_many,
)
from labrl.update_reference import reference_update

SCRATCH = np.zeros((2, 600), np.float32)  # the kernels' decoded rows (unused for float32)


def memory_with(rng, size=500, n=600, n_actions=2, p_term=0.1):
    m = ReplayMemory(size, n)
    for _ in range(size):
        m.add(
            rng.random(n, dtype=np.float32),
            int(rng.integers(n_actions)),
            float(rng.choice([0.0, -1.0])),
            rng.random(n, dtype=np.float32),
            bool(rng.random() < p_term),
        )
    return m


def test_epsilon_schedule():
    assert epsilon_at(0, 0.01, 0.04) == 1.0
    assert epsilon_at(25, 0.01, 0.04) == pytest.approx(0.01 + 0.99 * np.exp(-1.0))
    assert epsilon_at(10_000, 0.01, 0.04) == pytest.approx(0.01)


def test_initial_weights_in_range():
    w = initial_weights(np.random.default_rng(0), 3, 600, 0.1)
    assert w.dtype == np.float32 and w.shape == (3, 600)
    assert w.min() >= -0.1 and w.max() <= 0.1 and w.std() > 0.05


@pytest.mark.parametrize("n_actions", [2, 3, 4])
def test_compiled_sequential_update_equals_plain_sequential(n_actions):
    rng = np.random.default_rng(1)
    m = memory_with(rng, n_actions=n_actions)
    w = initial_weights(rng, n_actions, 600)
    idx = rng.integers(0, m.size, 256)
    args = (m.v, m.action, m.reward, m.v_next, m.terminated, idx, 4e-4, 0.995)
    ref = reference_update(w, *args)  # the paper's Eq. (4) with its defaults
    got = w.copy()
    sequential_update(got, m.trial_arrays(), idx, 4e-4, 0.995, SCRATCH)  # the generic kernel
    assert np.abs(got - w).max() > 1e-3  # it did move
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=2e-6)
    got = w.copy()  # the fused 2- and 3-action kernels, as LinearQAgent.learn calls them
    sequential_update_many(got[None], m.arrays(), idx[None], np.zeros(1, np.int64), 4e-4, 0.995,
                           options(got[None]))  # fmt: skip
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=2e-6)


def test_sequential_differs_from_one_averaged_step():
    rng = np.random.default_rng(2)
    m = memory_with(rng)
    w = initial_weights(rng, 2, 600)
    idx = rng.integers(0, m.size, 256)
    seq, mean = w.copy(), w.copy()
    sequential_update(seq, m.trial_arrays(), idx, 4e-4, 0.995, SCRATCH)
    mean_update(mean, m.trial_arrays(), idx, 4e-4, 0.995, SCRATCH, np.zeros_like(w))
    # the averaged step: alpha/B sum_j delta_j v_j, all deltas from the same weights
    expected = w.astype(np.float64)
    grad = np.zeros_like(expected)
    v, v_next = m.v, m.v_next
    for k in idx:
        target = m.reward[k] + (0 if m.terminated[k] else 0.995 * np.max(w @ v_next[k]))
        grad[m.action[k]] += (target - w[m.action[k]] @ v[k]) * v[k]
    np.testing.assert_allclose(mean, expected + 4e-4 / 256 * grad, rtol=1e-4, atol=2e-6)
    assert np.abs(seq - mean).max() > 1e-4


def test_terminated_transitions_do_not_bootstrap():
    n = 4
    m = ReplayMemory(2, n)
    v = np.ones(n, np.float32)
    m.add(v, 0, -1.0, 10 * v, terminated=True)
    m.add(v, 0, -1.0, 10 * v, terminated=False)
    w = np.zeros((2, n), np.float32)
    w[1] = 1.0  # max_a w_a . v' = 40 if bootstrapped
    for k, bootstrap in ((0, 0.0), (1, 40.0)):
        got = w.copy()
        sequential_update(got, m.trial_arrays(), np.array([k]), 0.1, 0.5, SCRATCH)
        delta = -1.0 + 0.5 * bootstrap
        np.testing.assert_allclose(got[0], 0.1 * delta * v)


def test_divergence_is_reported():
    n = 4
    m = ReplayMemory(1, n)
    m.add(np.full(n, 1e30, np.float32), 0, 1.0, np.full(n, 1e30, np.float32), False)
    w = np.ones((2, n), np.float32)
    assert all_finite(w)
    sequential_update(w, m.trial_arrays(), np.zeros(4, np.int64), 1.0, 0.9, SCRATCH)
    assert not all_finite(w)
    agent = LinearQAgent(np.ones((2, n), np.float32), 1.0, 0.9, np.random.default_rng(0))
    assert not agent.learn(m, 4)


def test_act_is_greedy_at_zero_epsilon_and_random_at_one():
    rng = np.random.default_rng(0)
    w = np.zeros((3, 5), np.float32)
    w[2] = 1
    agent = LinearQAgent(w, 1e-3, 0.9, rng)
    v = np.ones(5, np.float32)
    assert agent.q_values(v).tolist() == [0, 0, 5]
    assert {agent.act(v, 0.0) for _ in range(50)} == {2}
    assert {agent.act(v, 1.0) for _ in range(200)} == {0, 1, 2}


def test_learn_moves_q_toward_target():
    rng = np.random.default_rng(3)
    n = 20
    m = ReplayMemory(10, n)
    v = rng.random(n, dtype=np.float32)
    for _ in range(10):
        m.add(v, 0, -1.0, v, True)
    agent = LinearQAgent(np.zeros((2, n), np.float32), 0.05, 0.9, rng)
    for _ in range(20):
        agent.learn(m, 8)
    assert agent.q_values(v)[0] == pytest.approx(-1.0, abs=1e-3)
    assert agent.q_values(v)[1] == 0.0


@pytest.mark.parametrize("update", ["sequential", "mean"])
@pytest.mark.parametrize("n_actions", [2, 3, 4])
def test_readouts_learn_each_trial_as_a_single_readout(update, n_actions):
    """B readouts in one call: each trial's weights as its own LinearQAgent's, bit for bit;
    a trial left out does not move; a trial whose weights blow up is reported."""
    n, b = 50, 16
    rng = np.random.default_rng(4)
    w0 = rng.uniform(-0.1, 0.1, (3, n_actions, n)).astype(np.float32)
    seeds = [7, 8, 9]
    group = Readouts(w0, [np.random.default_rng(s) for s in seeds], 1e-2, 0.9, update, 40, b)
    alone = [
        LinearQAgent(w0[i].copy(), 1e-2, 0.9, np.random.default_rng(s), update)
        for i, s in enumerate(seeds)
    ]
    memories = [memory_with(np.random.default_rng(20 + i), 40, n, n_actions) for i in range(3)]
    for i, m in enumerate(memories):
        group.memories[i].load_state(m.state())
    for step in range(5):
        trials = [0, 2] if step == 2 else [0, 1, 2]
        assert group.learn(trials) == []
        for i in trials:
            assert alone[i].learn(memories[i], b)
    for i in range(3):
        assert np.array_equal(group.weights[i], alone[i].weights), i
        assert group.agents[i].weights.base is not None  # a view of the stack: acts as trained
        assert np.array_equal(group.agents[i].weights, group.weights[i])
    group.bank.nodes[1] = 1e30
    assert group.learn([0, 1, 2]) == [1]


def test_the_group_update_runs_the_variant_measured_faster_and_measures_again():
    """FasterUpdate: each call runs exactly one variant with the caller's arguments; after
    the warm-ups and probes it keeps to the faster for ``keep`` calls, then measures again."""
    import time

    from labrl.update_choice import FasterUpdate

    calls = {"serial": [], "threaded": []}

    def slow(*args):
        calls["serial"].append(args)
        time.sleep(0.005)

    def fast(*args):
        calls["threaded"].append(args)

    choose = FasterUpdate(slow, fast, probes=3, keep=10)
    for j in range(2 + 2 * 3):  # warm-up of each, then three timed calls of each
        choose(j)
    assert choose.choice == 1 and len(calls["serial"]) == len(calls["threaded"]) == 4
    for j in range(10):
        choose(100 + j)
    assert calls["threaded"][-10:] == [(100 + j,) for j in range(10)]
    assert len(calls["serial"]) == 4 and choose.choice is None  # measuring again
    choose.variants = (fast, slow)  # what is faster changed: the serial call now
    for j in range(8):
        choose(j)
    assert choose.choice == 0


def test_the_group_update_picks_the_fastest_of_several_variants():
    """With four variants (serial or threaded, touching the rows or not) each gets a warm-up
    and the probes in turn, and the fastest is kept, wherever it is in the list."""
    import time

    from labrl.update_choice import FasterUpdate

    calls = [0, 0, 0, 0]

    def variant(k: int, pause_s: float):
        def run(*args):
            calls[k] += 1
            time.sleep(pause_s)

        return run

    choose = FasterUpdate(*(variant(k, p) for k, p in enumerate([0.004, 0.006, 0.0, 0.003])),
                          probes=2, keep=5)  # fmt: skip
    for j in range(4 + 4 * 2):
        choose(j)
    assert calls == [3, 3, 3, 3] and choose.choice == 2
    choose.measure_again()  # as Readouts does when its memories have doubled
    assert choose.choice is None
    for j in range(4 + 4 * 2):
        choose(j)
    assert calls == [6, 6, 6, 6] and choose.choice == 2
    with pytest.raises(ValueError, match="at least two"):
        FasterUpdate(variant(0, 0.0))


def test_a_group_of_trials_measures_each_way_to_run_its_update():
    """Readouts offers FasterUpdate the serial update and, with two numba threads, the
    threaded one, each plain and touching the rows first."""
    import functools

    from labrl.update_choice import group_updates
    from labrl.update_kernel import sequential_update_many, sequential_update_many_parallel

    before = numba.get_num_threads()
    try:
        both = [sequential_update_many, sequential_update_many_parallel]
        for threads, funcs in ((1, both[:1]), (2, both)):
            numba.set_num_threads(threads)
            ways = group_updates()
            assert [(w.func, w.keywords) for w in ways] == [
                (f, {"touch": t}) for f in funcs for t in (False, True)
            ]
            assert all(isinstance(w, functools.partial) for w in ways)
    finally:
        numba.set_num_threads(before)
