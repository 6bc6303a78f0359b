"""Eq. (4) update time per trial against the replay memory's size and the number of trials.

``python -m benchmarks.update_memory`` prints the per-trial time of one
256-sample minibatch (600 nodes, 2 actions) of ``sequential_update_many`` for
1 or 16 trials with 300 or 4,000 stored transitions each: whether the update
is bound by memory bandwidth rather than arithmetic (docs/benchmarks.md).
"""

from __future__ import annotations

import time

import numpy as np

from labrl.update_kernel import options, sequential_update_many


def per_trial_update_us(n_trials: int, memory: int, n_nodes: int = 600, repeats: int = 7) -> float:
    """Median over ``repeats`` of the per-trial time of one minibatch, us."""
    rng = np.random.default_rng(0)
    shape = (n_trials, memory)
    v = rng.random((*shape, n_nodes), dtype=np.float32)
    v_next = rng.random((*shape, n_nodes), dtype=np.float32)
    action = rng.integers(0, 2, shape)
    reward = np.zeros(shape, np.float32)
    terminated = np.zeros(shape, bool)
    weights = rng.uniform(-1e-4, 1e-4, (n_trials, 2, n_nodes)).astype(np.float32)
    learners = np.arange(n_trials)
    index = [rng.integers(0, memory, (n_trials, 256)) for _ in range(20)]
    args = (v, action, reward, v_next, terminated)
    opts = options(weights)
    # compile, warm up
    sequential_update_many(weights, *args, index[0], learners, 4e-4, 0.995, opts)
    calls = max(1, 400 // n_trials)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(calls):
            sequential_update_many(weights, *args, index[i % 20], learners, 4e-4, 0.995, opts)
        times.append((time.perf_counter() - t0) / calls / n_trials * 1e6)
    return float(np.median(times))


if __name__ == "__main__":
    for n_trials, memory in ((1, 300), (1, 4000), (16, 300), (16, 4000)):
        mib = n_trials * memory * 600 * 4 * 2 / 2**20
        us = per_trial_update_us(n_trials, memory)
        print(
            f"{n_trials:2d} trials x {memory:4d} transitions ({mib:6.1f} MiB): {us:6.1f} us/trial"
        )
