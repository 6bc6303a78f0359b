"""The replay memory: a ring buffer storing each node vector once, as codes where exact."""

from __future__ import annotations

import io
import logging

import numpy as np
import pytest

from labrl import state_file
from labrl.agent import LinearQAgent, Readouts
from labrl.replay import ReplayBank, ReplayMemory
from labrl.update_kernel import options, sequential_update_many

LEVELS = (np.arange(256) * (1.2 / 255) - 0.1).astype(np.float32)  # an 8-bit ADC's outputs


def test_ring_buffer_overwrites_oldest():
    m = ReplayMemory(3, 2)
    for i in range(5):
        m.add(np.full(2, i), i % 2, float(i), np.full(2, i + 1), i == 4)
    assert len(m) == 3 and m.cursor == 2
    assert sorted(m.v[:, 0].tolist()) == [2, 3, 4]
    assert m.v.dtype == np.float32 and m.nodes.flags.c_contiguous
    assert m.terminated[1] and m.reward[1] == 4.0


def test_sampling_stays_in_filled_part():
    m = ReplayMemory(100, 2)
    for _i in range(10):
        m.add(np.zeros(2), 0, 0.0, np.zeros(2), False)
    idx = m.sample_indices(np.random.default_rng(0), 1000)
    assert idx.min() >= 0 and idx.max() == 9


def play(memory, rng, steps, n, levels=None, max_len=6):
    """Episodes of random length (1 to max_len steps) into ``memory`` and into a plain
    list of (v, a, r, v_next, terminated): what a memory storing pairs would hold."""
    pairs = []

    def node_vector():
        if levels is not None:
            return levels[rng.integers(0, len(levels), n)]
        return rng.random(n, dtype=np.float32)

    while len(pairs) < steps:
        v = node_vector()
        length = int(rng.integers(1, max_len + 1))
        for j in range(length):
            v_next = node_vector()
            t = (int(rng.integers(3)), float(rng.normal()), v_next, j == length - 1)
            memory.add(v, t[0], t[1], v_next, t[3])
            pairs.append((v, *t))
            v = v_next
    return pairs


def held(memory):
    """The stored transitions, oldest first, as (v, a, r, v_next, terminated) in float32."""
    n, first = memory.size, (memory.cursor if memory.size == memory.capacity else 0)
    order = [(first + j) % memory.capacity for j in range(n)]
    v, vn = memory.v, memory.v_next
    return [(v[k], int(memory.action[k]), float(memory.reward[k]), vn[k],
             bool(memory.terminated[k])) for k in order]  # fmt: skip


def same(got, pairs):
    assert len(got) == len(pairs)
    for g, p in zip(got, pairs, strict=True):
        assert np.array_equal(g[0].view(np.int32), np.asarray(p[0], np.float32).view(np.int32))
        assert g[1:3] == (p[1], np.float32(p[2])) and g[4] == p[4]
        assert np.array_equal(g[3].view(np.int32), np.asarray(p[3], np.float32).view(np.int32))


@pytest.mark.parametrize("levels", [None, LEVELS], ids=["float32", "codes"])
def test_each_vector_stored_once_holds_what_pairs_would(levels):
    """Episodes of 1-6 steps, the ring wrapped several times: the memory holds the last
    ``capacity`` transitions exactly, v_n of a continuing transition is the previous one's
    v_{n+1} slot, and more episode starts than slots make the table grow."""
    rng = np.random.default_rng(0)
    m = ReplayMemory(50, 7, node_levels=levels)
    starts_before = m.bank.n_slots - m.bank.n_chain
    pairs = play(m, rng, 400, 7, levels)
    same(held(m), pairs[-50:])
    assert m.bank.codes == (levels is not None)
    assert m.bank.n_slots - m.bank.n_chain > starts_before  # 1-step episodes: it grew
    # within an episode the vector is shared: v_index of the next transition = next_index
    k = (m.cursor - 1) % m.capacity
    prev = (k - 1) % m.capacity
    assert m.v_index[k] == m.next_index[prev] or m.terminated[prev]


def test_memory_is_halved_and_codes_quarter_it():
    n, cap = 600, 4000
    float_once = ReplayBank(1, cap, n)
    codes = ReplayBank(1, cap, n, LEVELS)
    old = 2 * cap * n * 4 + cap * (8 + 4 + 1)  # v and v_next per transition, float32
    assert float_once.nbytes < 0.6 * old
    assert codes.nodes.dtype == np.uint8
    assert codes.nbytes < 5 * 2**20 and codes.nbytes < 0.15 * old
    assert ReplayBank(1, 10, 3, np.arange(1000, dtype=np.float32)).nodes.dtype == np.uint16
    assert not ReplayBank(1, 10, 3, np.array([1.0, 1.0, 2.0], np.float32)).codes  # not sorted


def test_a_value_that_is_not_a_level_turns_the_memory_to_float32(caplog):
    rng = np.random.default_rng(1)
    m = ReplayMemory(30, 5, node_levels=LEVELS)
    pairs = play(m, rng, 20, 5, LEVELS)
    odd = LEVELS[rng.integers(0, 256, 5)]
    odd[2] = np.nextafter(odd[2], np.float32(2))  # one ulp off a level
    with caplog.at_level(logging.WARNING, logger="labrl.replay"):
        m.add(odd, 1, 0.5, odd, True)
    assert not m.bank.codes and m.nodes.dtype == np.float32
    assert "node 2 value" in caplog.text and "not one of the backend's levels" in caplog.text
    same(held(m), [*pairs, (odd, 1, 0.5, odd, True)][-30:])
    negative_zero = np.zeros(5, np.float32)  # -0.0 is not the level +0.0 (other bits)
    m2 = ReplayMemory(3, 5, node_levels=np.array([0.0, 1.0], np.float32))
    m2.add(negative_zero, 0, 0.0, -negative_zero, False)
    assert not m2.bank.codes and np.signbit(m2.v_next[0]).all()


@pytest.mark.parametrize("levels", [None, LEVELS], ids=["float32", "codes"])
def test_state_round_trip_and_the_pairs_layout(levels):
    rng = np.random.default_rng(2)
    m = ReplayMemory(40, 6, node_levels=levels)
    play(m, rng, 130, 6, levels)
    buf = io.BytesIO()
    state_file.write(buf, m.state())
    buf.seek(0)
    saved = state_file.read(buf)
    m2 = ReplayMemory(40, 6, node_levels=levels)
    m2.load_state(saved)
    before = held(m)
    same(held(m2), before)
    assert (m2.size, m2.cursor, m2.count) == (m.size, m.cursor, m.count)
    if levels is not None:
        assert saved["chain_nodes"].dtype == np.uint8
    # both continue alike (shared vectors, slots reused, growth)
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    pa, pb = play(m, rng_a, 60, 6, levels), play(m2, rng_b, 60, 6, levels)
    same(held(m2), held(m))
    same(held(m), pa[-40:])
    assert len(pb) == len(pa)
    # a state of the older layout (v and v_next per transition) loads to the same memory
    pairs_state = {"v": m.v[: m.size], "v_next": m.v_next[: m.size], "action": m.action.copy(),
                   "reward": m.reward.copy(), "terminated": m.terminated.copy(), "size": m.size,
                   "cursor": m.cursor}  # fmt: skip
    m3 = ReplayMemory(40, 6, node_levels=levels)
    m3.load_state(pairs_state)
    same(held(m3), held(m))
    assert m3.cursor == m.cursor and m3.bank.codes == (levels is not None)
    # a state stored as codes loads into a float32 memory (decoded exactly) and back
    m4 = ReplayMemory(40, 6)
    m4.load_state(saved)
    assert not m4.bank.codes
    same(held(m4), before)


def test_the_state_shrinks():
    rng = np.random.default_rng(4)
    m = ReplayMemory(400, 600, node_levels=LEVELS)
    play(m, rng, 400, 600, LEVELS, max_len=40)
    nbytes = sum(a.nbytes for a in m.state().values() if isinstance(a, np.ndarray))
    assert nbytes < 0.2 * 400 * 600 * 4 * 2


@pytest.mark.parametrize("n_actions", [2, 3, 4])
@pytest.mark.parametrize("general", [False, True], ids=["eq4", "general"])
def test_codes_and_float32_storage_learn_the_same_bits(n_actions, general):
    """The compiled update decodes codes to exactly the floats a float32 memory holds."""
    rng = np.random.default_rng(5)
    a, b = ReplayMemory(300, 600, node_levels=LEVELS), ReplayMemory(300, 600)
    seq = np.random.default_rng(6)
    pairs = play(a, seq, 300, 600, LEVELS, max_len=30)
    for p in pairs:
        b.add(p[0], p[1] % n_actions, p[2], p[3], p[4])
    a.action[:] %= n_actions
    assert a.bank.codes and not b.bank.codes
    w = rng.uniform(-0.1, 0.1, (1, n_actions, 600)).astype(np.float32)
    idx = rng.integers(0, 300, (1, 256))
    got = []
    for m in (a, b):
        weights = w.copy()
        opts = options(weights, max_from="double" if general else "live", target_every=5)
        sequential_update_many(weights, m.arrays(), idx, np.zeros(1, np.int64), 4e-4, 0.995,
                               opts)  # fmt: skip
        got.append(weights)
    assert np.abs(got[0] - w).max() > 1e-4
    assert np.array_equal(got[0], got[1])


def test_lockstep_memories_grow_together_and_learn_as_alone():
    rng = np.random.default_rng(7)
    w0 = rng.uniform(-0.1, 0.1, (3, 2, 8)).astype(np.float32)
    group = Readouts(w0, [np.random.default_rng(s) for s in (1, 2, 3)], 1e-2, 0.9, "sequential",
                     20, 8, node_levels=LEVELS)  # fmt: skip
    alone = [LinearQAgent(w0[i].copy(), 1e-2, 0.9, np.random.default_rng(i + 1))
             for i in range(3)]  # fmt: skip
    mems = [ReplayMemory(20, 8, node_levels=LEVELS) for _ in range(3)]
    for i in range(3):
        seq_a, seq_b = np.random.default_rng(10 + i), np.random.default_rng(10 + i)
        play(group.memories[i], seq_a, 80, 8, LEVELS, max_len=1 + 2 * i)
        play(mems[i], seq_b, 80, 8, LEVELS, max_len=1 + 2 * i)
        for m in (group.memories[i], mems[i]):
            m.action[:] %= 2
        same(held(group.memories[i]), held(mems[i]))
    assert group.bank.n_slots > group.bank.n_chain + 20 // 8 + 1  # trial 0's 1-step episodes
    for _ in range(4):
        assert group.learn([0, 1, 2]) == []
        for i in range(3):
            alone[i].learn(mems[i], 8)
    for i in range(3):
        assert np.array_equal(group.weights[i], alone[i].weights)
