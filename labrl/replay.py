"""Replay memory: a ring buffer of node-vector transitions (Methods, experience replay).

It stores the node states v_n and v_{n+1}, not the environment states: on
hardware a state cannot be re-measured for free, and the reservoir's answer
is what the readout learns from.

Each node vector is stored once. Within an episode v_{n+1} of one
transition is v_n of the next, so transition n keeps only indices into a
table of node vectors (``nodes``): ``next_index`` to the slot where its
v_{n+1} was written, ``v_index`` to the previous transition's v_{n+1} slot,
or to a slot of its own for the first transition of an episode. Slots
0..M hold the v_{n+1} of transition n at n mod (M + 1) (M + 1 slots: the
oldest transition still reads the slot before its own); slots from M + 1 on
hold episode starts, reused first in, first out once their transition is
overwritten (and added when more episodes than that are stored).

Node states as the instrument gave them: a backend whose node states take
only a few values (an ADC's levels, ``ReservoirBackend.node_levels``) has
each vector stored as codes (uint8 up to 256 levels, uint16 up to 65,536)
into the float32 level table ``levels``, which the compiled update reads
back (``labrl.update_kernel``): with one multiply-add where the levels are
exactly affine in float32 (:func:`affine_levels`), else through the table.
A vector is encoded only if every value is exactly (bit for bit) a level;
otherwise the whole memory turns back to float32 (decoded exactly) and logs
why. Storage is contiguous, so a minibatch is gathered by index inside the
compiled update.
"""

from __future__ import annotations

import logging
from collections import deque
from typing import Any

import numpy as np
from numba import njit

log = logging.getLogger(__name__)


@njit(cache=True, nogil=True)
def _encode(v: np.ndarray, levels: np.ndarray, out: np.ndarray) -> int:
    """Codes of ``v`` into ``out`` (levels sorted ascending): -1, or the index of the
    first value that is not bit for bit a level (``out`` then partly written)."""
    v_bits, level_bits = v.view(np.int32), levels.view(np.int32)
    n_levels = levels.shape[0]
    lo = np.float64(levels[0])
    per = (n_levels - 1) / (np.float64(levels[n_levels - 1]) - lo)
    for i in range(v.shape[0]):
        x = v[i]
        g = (x - lo) * per  # a guess for an even spacing, then exact search
        if not g >= 0.0:  # also NaN
            c = 0
        elif g >= n_levels - 1:
            c = n_levels - 1
        else:
            c = int(g + 0.5)
        while c > 0 and levels[c] > x:
            c -= 1
        while c < n_levels - 1 and levels[c] < x:
            c += 1
        if level_bits[c] != v_bits[i]:
            return i
        out[i] = c
    return -1


@njit(cache=True, nogil=True)
def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """a and b (float32) hold the same bits (NaN equals itself, -0.0 differs from 0.0)."""
    x, y = a.view(np.int32), b.view(np.int32)
    for i in range(x.shape[0]):  # noqa: SIM110 - a loop numba compiles
        if x[i] != y[i]:
            return False
    return True


@njit(cache=True, nogil=True)
def _write(nodes: np.ndarray, slot: int, v: np.ndarray, last: np.ndarray) -> None:
    """nodes[slot] = v and last[:] = v (float32 storage)."""
    for i in range(v.shape[0]):
        nodes[slot, i] = v[i]
        last[i] = v[i]


def code_dtype(levels: np.ndarray | None) -> np.dtype | None:
    """uint8 or uint16 codes for a table of ``levels`` (None: too many, or none)."""
    if levels is None:
        return None
    if len(levels) <= 256:
        return np.dtype(np.uint8)
    if len(levels) <= 65536:
        return np.dtype(np.uint16)
    return None


def usable_levels(levels: np.ndarray | None) -> np.ndarray | None:
    """``levels`` as float32 if they can key codes (finite, strictly increasing, at most
    65,536, at least 2), else None."""
    if levels is None:
        return None
    lv = np.ascontiguousarray(levels, dtype=np.float32)
    if lv.ndim != 1 or not 2 <= lv.size <= 65536 or not np.all(np.isfinite(lv)):
        return None
    if not np.all(lv[1:] > lv[:-1]):
        return None
    return lv


def affine_levels(levels: np.ndarray) -> np.ndarray | None:
    """[[low, step]] (1, 2) float32 if level c is exactly float32(c) * step + low for
    every code c, both with one rounding (FMA) and with two, else None.

    The compiled update then decodes a code with one multiply-add instead of
    a table look-up (:func:`labrl.update_kernel.node_row`).
    """
    low, step = levels[0], np.float32(levels[1] - levels[0])
    c = np.arange(levels.size, dtype=np.float32)
    fused = (c.astype(np.float64) * np.float64(step) + np.float64(low)).astype(np.float32)
    rounded = c * step + low  # float32: product rounded, then sum rounded
    if np.array_equal(fused.view(np.int32), levels.view(np.int32)) and np.array_equal(
        rounded.view(np.int32), levels.view(np.int32)
    ):
        return np.array([[low, step]], np.float32)
    return None


def stored_levels(storage: str, node_levels: np.ndarray | None) -> np.ndarray | None:
    """The level table a replay memory stores codes into for ``agent.replay_storage``
    (``auto``, ``float32`` or ``codes``), or None: float32.

    ``auto`` stores codes only where :func:`affine_levels` holds (one multiply-add
    decodes them, faster than float32 rows from cache); ``codes`` also through a table.
    """
    if storage == "float32" or node_levels is None:
        return None
    levels = usable_levels(node_levels)
    if storage == "auto" and (levels is None or affine_levels(levels) is None):
        return None
    return node_levels


class ReplayBank:
    """Stacked storage for the memories of several lockstep trials (module docstring).

    ``nodes`` (T, S, N) float32, or uint8/uint16 codes into ``levels`` (L,)
    float32; ``v_index``/``next_index`` (T, M) int32 slots; ``action``,
    ``reward``, ``terminated`` (T, M). ``ReplayMemory(capacity, n, bank, row)``
    is trial ``row``'s view, so one compiled call can update every trial from
    its own memory.

    Args:
        node_levels: the values node states can take (sorted float32), or None.
    """

    def __init__(
        self, n_trials: int, capacity: int, n_nodes: int, node_levels: np.ndarray | None = None
    ):
        self.n_trials, self.capacity, self.n_nodes = n_trials, capacity, n_nodes
        self.levels = usable_levels(node_levels)
        dtype = code_dtype(self.levels) or np.dtype(np.float32)
        if self.levels is None:
            self.levels = np.zeros(1, np.float32)  # unused; the kernel takes an array
        self.level_bits = self.levels.view(np.int32)
        self.kernel_levels = affine_levels(self.levels) if dtype != np.float32 else None
        if self.kernel_levels is None:
            self.kernel_levels = self.levels
        self.n_chain = capacity + 1
        n_slots = self.n_chain + capacity // 8 + 1
        shape = (n_trials, capacity)
        self.nodes = np.zeros((n_trials, n_slots, n_nodes), dtype=dtype)
        self.v_index = np.zeros(shape, dtype=np.int32)
        self.next_index = np.zeros(shape, dtype=np.int32)
        self.action = np.zeros(shape, dtype=np.int64)
        self.reward = np.zeros(shape, dtype=np.float32)
        self.terminated = np.zeros(shape, dtype=np.bool_)
        self._memories: list[ReplayMemory] = []
        self._arrays: tuple | None = None

    def arrays(self) -> tuple:
        """The kernel's ``memory`` tuple (nodes, levels, v_index, next_index, action,
        reward, terminated), stacked over trials (:mod:`labrl.update_kernel`)."""
        if self._arrays is None:
            self._arrays = (self.nodes, self.kernel_levels, self.v_index, self.next_index,
                            self.action, self.reward, self.terminated)  # fmt: skip
        return self._arrays

    @property
    def codes(self) -> bool:
        """True while node vectors are stored as codes into ``levels``."""
        return self.nodes.dtype != np.float32

    @property
    def n_slots(self) -> int:
        return self.nodes.shape[1]

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored transitions and node vectors."""
        arrays = (self.nodes, self.v_index, self.next_index, self.action, self.reward,
                  self.terminated, self.levels)  # fmt: skip
        return sum(a.nbytes for a in arrays)

    def memories(self) -> list[ReplayMemory]:
        """One ReplayMemory view per trial."""
        return [ReplayMemory(self.capacity, self.n_nodes, self, i) for i in range(self.n_trials)]

    def grow(self, extra: int) -> None:
        """Add ``extra`` episode-start slots to every trial (slots keep their numbers)."""
        t, s, n = self.nodes.shape
        nodes = np.zeros((t, s + extra, n), dtype=self.nodes.dtype)
        nodes[:, :s] = self.nodes
        self.nodes, self._arrays = nodes, None
        for m in self._memories:  # handed out after the slots each memory still has
            m._unused[:0] = range(s + extra - 1, s - 1, -1)

    def to_float32(self, reason: str) -> None:
        """Store node vectors as float32 from now on (the codes decoded exactly)."""
        if not self.codes:
            return
        log.warning("replay memory: node states stored as float32, not codes: %s", reason)
        self.nodes = self.levels[self.nodes]
        self.levels = self.kernel_levels = np.zeros(1, np.float32)
        self.level_bits = self.levels.view(np.int32)
        self._arrays = None

    def put(self, row: int, slot: int, v: np.ndarray) -> None:
        """Store node vector ``v`` (float32) in ``slot`` of trial ``row``."""
        if self.codes:
            bad = _encode(v, self.levels, self.nodes[row, slot])
            if bad < 0:
                return
            value = float(v[bad])
            self.to_float32(f"node {bad} value {value!r} is not one of the backend's levels")
        self.nodes[row, slot] = v

    def decoded(self, row: int, slots: np.ndarray) -> np.ndarray:
        """Node vectors of ``slots`` of trial ``row`` as float32, (len(slots), N)."""
        stored = self.nodes[row, slots]
        return self.levels[stored] if self.codes else stored


class ReplayMemory:
    """Fixed-capacity ring buffer of (v, a, r, v_next, terminated), each node vector once.

    Args:
        capacity: number of transitions kept (the paper's 4,000).
        n_nodes: length of a node vector, N.
        bank, row: the :class:`ReplayBank` and trial this memory is a view of
            (None: a bank of its own).
        node_levels: with no bank, the values node states can take, or None.
    """

    def __init__(
        self,
        capacity: int,
        n_nodes: int,
        bank: ReplayBank | None = None,
        row: int = 0,
        node_levels: np.ndarray | None = None,
    ):
        self.capacity = capacity
        if bank is None:
            bank = ReplayBank(1, capacity, n_nodes, node_levels)
        self.bank, self.row = bank, row
        bank._memories.append(self)
        self.v_index = bank.v_index[row]
        self.next_index = bank.next_index[row]
        self.action = bank.action[row]
        self.reward = bank.reward[row]
        self.terminated = bank.terminated[row]
        self._last_next = np.zeros(n_nodes, np.float32)  # v_{n+1} of the newest transition
        self._reset()

    def _reset(self) -> None:
        self.size = 0
        self.cursor = 0
        self.count = 0  # transitions added since the memory was empty
        #: position of the transition whose v_{n+1} is not written yet (add_pending), or -1
        self.pending = -1
        self._open = False  # the newest transition's v_{n+1} may be the next one's v_n
        self._starts: deque[tuple[int, int]] = deque()  # (slot, transition), oldest first
        self._unused = list(range(self.bank.n_slots - 1, self.bank.n_chain - 1, -1))

    def arrays(self) -> tuple:
        """The kernel's ``memory`` tuple for this trial alone, stacked as one trial (T = 1)."""
        bank, r = self.bank, self.row
        if bank.n_trials == 1:
            return bank.arrays()
        return tuple(a if i == 1 else a[r : r + 1] for i, a in enumerate(bank.arrays()))

    def trial_arrays(self) -> tuple:
        """The kernel's ``memory`` tuple of this trial (not stacked)."""
        return tuple(a if i == 1 else a[self.row] for i, a in enumerate(self.bank.arrays()))

    @property
    def nodes(self) -> np.ndarray:
        """This trial's node-vector table (S, N), as stored (float32 or codes)."""
        return self.bank.nodes[self.row]

    @property
    def v(self) -> np.ndarray:
        """v_n of every stored transition, float32 (M, N) (a copy; for tests and tools)."""
        return self.bank.decoded(self.row, self.v_index)

    @property
    def v_next(self) -> np.ndarray:
        """v_{n+1} of every stored transition, float32 (M, N) (a copy)."""
        return self.bank.decoded(self.row, self.next_index)

    def __len__(self) -> int:
        return self.size

    def _start_slot(self, n: int) -> int:
        """A slot for transition ``n``'s own v_n: the oldest episode start no stored
        transition reads any more, else an unused one (growing the bank if none)."""
        starts = self._starts
        if starts and starts[0][1] <= n - self.capacity:
            slot = starts.popleft()[0]
        else:
            if not self._unused:
                self.bank.grow(max(16, self.bank.n_slots - self.bank.n_chain))
            slot = self._unused.pop()
        starts.append((slot, n))
        return slot

    def add(
        self, v: np.ndarray, action: int, reward: float, v_next: np.ndarray, terminated: bool
    ) -> None:
        """Store one transition, overwriting the oldest when full.

        ``v`` equal (bit for bit) to the previous transition's ``v_next`` is not
        stored again: the transition points at that slot.
        """
        self.add_pending(v, action, reward, terminated)
        self.complete(v_next)

    def add_pending(self, v: np.ndarray, action: int, reward: float, terminated: bool) -> int:
        """:meth:`add` before v_{n+1} is measured: everything but v_{n+1}, which
        :meth:`complete` writes; returns the transition's position (:attr:`pending`).

        Meanwhile every other stored transition can be learned from: none reads
        the slot v_{n+1} goes to (it held a transition already overwritten).
        """
        v = np.ascontiguousarray(v, dtype=np.float32)
        bank, i, n = self.bank, self.cursor, self.count
        if self._open and _same_bits(v, self._last_next):
            vslot = (n - 1) % bank.n_chain
        else:
            vslot = self._start_slot(n)
            bank.put(self.row, vslot, v)
        self.v_index[i] = vslot
        self.next_index[i] = n % bank.n_chain
        self.action[i] = action
        self.reward[i] = reward
        self.terminated[i] = terminated
        self.cursor = (i + 1) % self.capacity
        self.count = n + 1
        if self.size < self.capacity:
            self.size += 1
        self.pending = i
        return i

    def complete(self, v_next: np.ndarray) -> None:
        """Write v_{n+1} of the transition :meth:`add_pending` stored."""
        if self.pending < 0:
            raise RuntimeError("replay memory: complete() without a pending transition")
        v_next = np.ascontiguousarray(v_next, dtype=np.float32)
        bank, nslot = self.bank, self.next_index[self.pending]
        if bank.codes:
            bank.put(self.row, nslot, v_next)
            self._last_next[:] = v_next
        else:
            _write(bank.nodes[self.row], nslot, v_next, self._last_next)
        self._open = True
        self.pending = -1

    def sample_indices(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """``batch`` indices drawn uniformly with replacement from what is stored."""
        return rng.integers(0, self.size, size=batch)

    def state(self) -> dict[str, Any]:
        """The filled part of the memory, for a resumable checkpoint (views: the caller
        serialises them at once)."""
        n, chain = self.size, self.bank.n_chain
        first_unused = min(self._unused) if self._unused else self.bank.n_slots
        return {
            "layout": "nodes-once",
            "chain_nodes": self.nodes[: min(self.count, chain)],
            "start_nodes": self.nodes[chain:first_unused],
            "levels": self.bank.levels if self.bank.codes else None,
            "v_index": self.v_index[:n],
            "next_index": self.next_index[:n],
            "action": self.action[:n],
            "reward": self.reward[:n],
            "terminated": self.terminated[:n],
            "size": n,
            "cursor": self.cursor,
            "count": self.count,
            "open": self._open,
            "last_next": self._last_next,
            "starts": np.array(list(self._starts), dtype=np.int64).reshape(-1, 2),
        }

    def load_state(self, state: dict) -> None:
        """Restore what ``state`` returned (also a state of the float32 v / v_next layout)."""
        if "layout" not in state:
            self._load_pairs(state)
            return
        bank = self.bank
        chain, starts = np.asarray(state["chain_nodes"]), np.asarray(state["start_nodes"])
        if bank.n_chain + len(starts) > bank.n_slots:
            bank.grow(bank.n_chain + len(starts) - bank.n_slots)
        saved_levels = state["levels"]
        if saved_levels is not None:
            lv = np.asarray(saved_levels, np.float32)
            if not (bank.codes and np.array_equal(lv.view(np.int32), bank.level_bits)):
                chain, starts = lv[chain], lv[starts]  # decoded exactly
        for first, rows in ((0, chain), (bank.n_chain, starts)):
            if rows.dtype == np.float32 and bank.codes:
                for j in range(len(rows)):
                    bank.put(self.row, first + j, rows[j])
            else:
                self.nodes[first : first + len(rows)] = rows
        n = int(state["size"])
        for key in ("v_index", "next_index", "action", "reward", "terminated"):
            getattr(self, key)[:n] = state[key]
        self.size, self.cursor, self.count = n, int(state["cursor"]), int(state["count"])
        self._open = bool(state["open"])
        self._last_next[:] = state["last_next"]
        self._starts = deque((int(s), int(t)) for s, t in np.asarray(state["starts"]))
        self._unused = list(range(bank.n_slots - 1, bank.n_chain + len(starts) - 1, -1))

    def _load_pairs(self, state: dict) -> None:
        """A state that stored v and v_next per transition: re-add them oldest first at
        their positions (shared vectors found again by :meth:`add`)."""
        self._reset()
        n, cursor = int(state["size"]), int(state["cursor"])
        first = cursor if n == self.capacity else 0
        self.cursor = first
        for j in range(n):
            k = (first + j) % self.capacity
            self.add(state["v"][k], int(state["action"][k]), float(state["reward"][k]),
                     state["v_next"][k], bool(state["terminated"][k]))  # fmt: skip
        self.cursor = cursor
