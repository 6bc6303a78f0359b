"""Eq. (4) while the reservoir answers: ``Readouts.learn_ahead`` on memories whose newest
transition still lacks v_{n+1} (``ReplayMemory.add_pending``) ends bit for bit as
``Readouts.learn`` after the whole transition was stored, for every learner."""

from __future__ import annotations

import numpy as np
import pytest

from labrl.agent import Readouts
from labrl.features import NodeFeatures
from labrl.least_squares import LeastSquaresSettings
from labrl.replay import ReplayMemory

N_NODES, N_TRIALS = 24, 3
LEVELS = np.linspace(-0.2, 1.1, 301).astype(np.float32)  # node states on an ADC's grid

LEARNERS = {
    "paper": {},
    "mean": {"update": "mean"},
    "target": {"target": "target", "target_every": 3},
    "double": {"target": "double", "target_every": 2},
    "centred, NLMS": {
        "features": NodeFeatures(center=np.full(N_NODES, 0.4, np.float32), bias=True),
        "nlms": True,
    },
    "decaying step": {"alpha_decay": 40},
    "least squares": {
        "update": "least_squares",
        "least_squares": LeastSquaresSettings(method="lstdq", every=7, ridge=1.0, rounds=1),
    },
}


def group(options: dict, levels: np.ndarray | None, capacity: int) -> Readouts:
    opts = {"update": "sequential", **options}
    bias = opts.get("features", NodeFeatures()).bias
    w0 = np.random.default_rng(1).uniform(-0.1, 0.1, (N_TRIALS, 2, N_NODES + int(bias)))
    return Readouts(
        w0.astype(np.float32), [np.random.default_rng(50 + i) for i in range(N_TRIALS)],
        5e-3, 0.9, capacity=capacity, batch=16, node_levels=levels, **opts,
    )  # fmt: skip


@pytest.mark.parametrize("levels", [None, LEVELS], ids=["float32", "codes"])
@pytest.mark.parametrize("learner", list(LEARNERS))
def test_learning_ahead_of_the_answer_gives_the_same_weights(learner, levels):
    capacity = 30  # small: minibatches of 16 often hold the pending transition
    after, ahead = (
        group(LEARNERS[learner], levels, capacity),
        group(LEARNERS[learner], levels, capacity),
    )
    rng = np.random.default_rng(3)
    v = [LEVELS[rng.integers(0, LEVELS.size, N_NODES)] for _ in range(N_TRIALS)]
    early = deferred_total = 0
    for step in range(120):
        learners = [i for i in range(N_TRIALS) if not (i == 1 and step % 5 == 0)]
        moves = []
        for _ in range(N_TRIALS):
            v_next = LEVELS[rng.integers(0, LEVELS.size, N_NODES)]
            over = bool(rng.random() < 0.15)
            moves.append((int(rng.integers(2)), float(rng.normal()), v_next, over))
        for i, (a, r, v_next, over) in enumerate(moves):
            after.memories[i].add(v[i], a, r, v_next, over)
            ahead.memories[i].add_pending(v[i], a, r, over)
        assert after.learn(learners) == []
        diverged, deferred = ahead.learn_ahead(learners)
        assert diverged == []
        for i, (_, _, v_next, _) in enumerate(moves):
            ahead.memories[i].complete(v_next)
        assert ahead.learn_deferred(deferred) == []
        early += len(learners) - len(deferred)
        deferred_total += len(deferred)
        for i, (_, _, v_next, over) in enumerate(moves):
            v[i] = LEVELS[rng.integers(0, LEVELS.size, N_NODES)] if over else v_next
        assert np.array_equal(after.weights.view(np.int32), ahead.weights.view(np.int32)), step
        for x, y in zip(after.agents, ahead.agents, strict=True):
            assert x.rng.bit_generator.state == y.rng.bit_generator.state, step
    assert np.abs(after.weights).max() > 0.11  # it learned
    if learner == "least squares":  # the solver reads every transition: all after
        assert early == 0
    else:
        assert early > 50 and deferred_total > 20, (early, deferred_total)
    for x, y in zip(after.memories, ahead.memories, strict=True):
        assert np.array_equal(x.v_next, y.v_next) and np.array_equal(x.v, y.v)


def test_complete_without_a_pending_transition_is_refused():
    m = ReplayMemory(4, 3)
    m.add_pending(np.zeros(3), 0, 1.0, False)
    assert m.pending == 0
    m.complete(np.ones(3))
    assert m.pending == -1
    with pytest.raises(RuntimeError, match="without a pending transition"):
        m.complete(np.ones(3))
