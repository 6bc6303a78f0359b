"""The replay memory ring buffer."""

from __future__ import annotations

import numpy as np

from labrl.replay import ReplayMemory


def test_ring_buffer_overwrites_oldest():
    m = ReplayMemory(3, 2)
    for i in range(5):
        m.add(np.full(2, i), i % 2, float(i), np.full(2, i + 1), i == 4)
    assert len(m) == 3 and m.cursor == 2
    assert sorted(m.v[:, 0].tolist()) == [2, 3, 4]
    assert m.v.dtype == np.float32 and m.v.flags.c_contiguous
    assert m.terminated[1] and m.reward[1] == 4.0


def test_sampling_stays_in_filled_part():
    m = ReplayMemory(100, 2)
    for _i in range(10):
        m.add(np.zeros(2), 0, 0.0, np.zeros(2), False)
    idx = m.sample_indices(np.random.default_rng(0), 1000)
    assert idx.min() >= 0 and idx.max() == 9


def test_state_round_trip():
    m = ReplayMemory(5, 3)
    rng = np.random.default_rng(0)
    for _ in range(7):
        m.add(rng.random(3), 1, -1.0, rng.random(3), False)
    m2 = ReplayMemory(5, 3)
    m2.load_state({k: (v.copy() if hasattr(v, "copy") else v) for k, v in m.state().items()})
    for key in ("v", "v_next", "action", "reward", "terminated"):
        assert np.array_equal(getattr(m, key), getattr(m2, key))
    assert (m2.size, m2.cursor) == (5, 2)
