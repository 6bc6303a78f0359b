"""Eq. (4) update time per trial against the replay memory's size, storage and trials.

``python -m benchmarks.update_memory`` prints the per-trial time of one
256-sample minibatch (600 nodes, 2 actions) of ``sequential_update_many`` for
1 or 16 trials with 300 or 4,000 stored transitions each (episodes of 20
steps, each node vector stored once), with float32 node vectors (as ``dde``
stores them), with uint8 codes of ``sim``'s 8-bit ADC (decoded with one
multiply-add) and with codes into a level table that is not affine, and for
16 trials on numba's threads and with the rows touched first: whether the update is bound by memory
bandwidth or by arithmetic (docs/benchmarks.md).
"""

from __future__ import annotations

import time

import numba
import numpy as np

from labrl.replay import ReplayBank
from labrl.update_kernel import options, sequential_update_many, sequential_update_many_parallel
from sim_backend.elm import adc_output_levels

#: The 8-bit ADC of ``sim``'s default settings: 256 levels over [-0.1, 1.1],
#: exactly affine in float32 (decoded with one multiply-add).
ADC_LEVELS = adc_output_levels(8)
#: The same range as float32(c * step + low) computed in float64: not affine in
#: float32, decoded through the table.
TABLE_LEVELS = (np.arange(256) * (1.2 / 255) - 0.1).astype(np.float32)


def filled_bank(
    n_trials: int, memory: int, n_nodes: int = 600, codes: bool | str = False, episode: int = 20
) -> ReplayBank:
    """A bank of ``n_trials`` full memories of random node vectors in episodes of ``episode``:
    float32, codes of ``ADC_LEVELS`` (``codes`` True) or of ``TABLE_LEVELS`` ("table")."""
    rng = np.random.default_rng(0)
    levels = TABLE_LEVELS if codes == "table" else ADC_LEVELS
    bank = ReplayBank(n_trials, memory, n_nodes, levels if codes else None)

    def vector() -> np.ndarray:
        if codes:
            return levels[rng.integers(0, 256, n_nodes)]
        return rng.random(n_nodes, dtype=np.float32)

    for m in bank.memories():
        v = vector()
        for k in range(memory):
            v_next = vector()
            m.add(v, int(rng.integers(0, 2)), 0.0, v_next, False)
            v = vector() if (k + 1) % episode == 0 else v_next
    return bank


def per_trial_update_us(
    n_trials: int,
    memory: int,
    n_nodes: int = 600,
    repeats: int = 7,
    codes: bool | str = False,
    parallel: bool = False,
    touch: bool = False,
) -> tuple[float, int]:
    """(median over ``repeats`` of the per-trial time of one minibatch in us, bank bytes);
    ``touch``: each minibatch's rows loaded first (``update_kernel.touch_minibatch``)."""
    rng = np.random.default_rng(0)
    bank = filled_bank(n_trials, memory, n_nodes, codes)
    weights = rng.uniform(-1e-4, 1e-4, (n_trials, 2, n_nodes)).astype(np.float32)
    learners = np.arange(n_trials)
    index = [rng.integers(0, memory, (n_trials, 256)) for _ in range(20)]
    opts = options(weights)
    arrays = bank.arrays()
    update = sequential_update_many_parallel if parallel else sequential_update_many
    update(weights, arrays, index[0], learners, 4e-4, 0.995, opts, touch)  # compile, warm up
    calls = max(1, 400 // n_trials)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(calls):
            update(weights, arrays, index[i % 20], learners, 4e-4, 0.995, opts, touch)
        times.append((time.perf_counter() - t0) / calls / n_trials * 1e6)
    return float(np.median(times)), bank.nbytes


@numba.njit(cache=True, fastmath=True, nogil=True)
def _read_rows(memory: tuple, index: np.ndarray) -> float:
    """What the update reads and nothing else: the sum of each sample's two node rows."""
    nodes, _, v_index, next_index, _, _, _ = memory
    acc = np.float32(0.0)
    for j in range(index.shape[0]):
        k = index[j]
        a, b = nodes[v_index[k]], nodes[next_index[k]]
        for i in range(a.shape[0]):
            acc += a[i] + b[i]
    return acc


def read_only_us(memory: int, n_nodes: int = 600, repeats: int = 7) -> float:
    """Median time to read one minibatch's 2 x 256 float32 rows from a full memory, us."""
    rng = np.random.default_rng(0)
    arrays = filled_bank(1, memory, n_nodes).arrays()
    mem = tuple(a[0] if a.ndim > 1 else a for a in arrays)
    index = [rng.integers(0, memory, 256) for _ in range(20)]
    _read_rows(mem, index[0])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(400):
            _read_rows(mem, index[i % 20])
        times.append((time.perf_counter() - t0) / 400 * 1e6)
    return float(np.median(times))


if __name__ == "__main__":
    for memory in (8, 300, 4000):
        us, _ = per_trial_update_us(1, memory)
        read = read_only_us(memory)
        print(
            f"float32      1 trial  x {memory:4d} transitions: {us:6.1f} us/update, of which "
            f"reading the 512 rows alone {read:6.1f} us ({256 * 2 * 2400 / read / 1e3:.1f} GB/s)"
        )
    cases = [(t, m, False, False) for t in (1, 16) for m in (300, 4000)]
    cases.append((16, 4000, False, True))
    if numba.get_num_threads() > 1:
        cases += [(16, 4000, True, False), (16, 4000, True, True)]
    for codes in (False, True, "table"):
        for n_trials, memory, parallel, touch in cases:
            us, nbytes = per_trial_update_us(n_trials, memory, codes=codes, parallel=parallel,
                                             touch=touch)  # fmt: skip
            kind = {False: "float32    ", True: "uint8 codes", "table": "codes table"}[codes]
            how = f", {numba.get_num_threads()} threads" if parallel else ""
            how += ", rows touched first" if touch else ""
            print(
                f"{kind} {n_trials:2d} trials x {memory:4d} transitions "
                f"({nbytes / 2**20:6.1f} MiB{how}): {us:6.1f} us/trial"
            )
