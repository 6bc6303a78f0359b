"""``labrl bench``: timing figures, each a median over repeats after a warm-up.

The harness: :func:`figure` and :func:`time_per_call` summarise timings,
:func:`collect` gathers the core's own figure (:func:`agent_update_figure`)
and those of every function declared in the entry-point group
``labrl.benchmarks`` (the ``benchmarks`` package declares one per backend)::

    def figures(backend: str | None, quick: bool) -> dict[str, Figure]

A figure is ``{"median": x, "min": x, "max": x, "unit": "..."}``; the names
are listed in docs/benchmarks.md. Functions return only the figures they can
measure here.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

import numpy as np

BENCH_GROUP = "labrl.benchmarks"

Figure = dict[str, Any]


def figure(values: list[float] | np.ndarray, unit: str) -> Figure:
    """Summarise repeated measurements as median, min and max."""
    v = np.asarray(values, dtype=np.float64)
    return {
        "median": float(np.median(v)),
        "min": float(v.min()),
        "max": float(v.max()),
        "unit": unit,
    }


def time_per_call(
    fn: Callable[[], object],
    *,
    calls: int,
    repeats: int = 7,
    warmup: int = 1,
    scale: float = 1e6,
    unit: str = "us",
) -> Figure:
    """Time ``fn`` ``calls`` times per repeat; report the per-call time (default in us)."""
    for _ in range(warmup):
        for _ in range(calls):
            fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - t0) / calls * scale)
    return figure(samples, unit)


def collect(backend: str | None = None, quick: bool = False) -> dict[str, Figure]:
    """Run every registered benchmark function (optionally only one backend's)."""
    results: dict[str, Figure] = dict(core_figures(backend, quick))
    for ep in sorted(entry_points(group=BENCH_GROUP), key=lambda e: e.name):
        try:
            fn = ep.load()
        except ImportError:  # a package that is not installed contributes nothing
            continue
        results.update(fn(backend, quick))
    return dict(sorted(results.items()))


def agent_update_figure(
    quick: bool = False, n_actions: int = 2, n_nodes: int = 600, codes: bool = False
) -> Figure:
    """``agent.update_us``: Eq. (4) over one 256-transition minibatch, full 4,000 memory.

    The memory holds episodes of 20 steps of random node vectors, each stored
    once: float32 (as ``dde`` stores them) or, with ``codes``, uint8 codes of
    an 8-bit ADC's 256 levels (as ``sim`` does: ``agent.update_us.codes``).
    """
    from labrl.agent import LinearQAgent, initial_weights
    from labrl.recipe import load_recipe
    from labrl.replay import ReplayMemory
    from labrl.trial import make_backend

    rng = np.random.default_rng(0)
    with make_backend(load_recipe(None, [])) as sim:
        levels = sim.node_levels  # sim's 8-bit ADC, exactly affine in float32
    memory = ReplayMemory(4000, n_nodes, node_levels=levels if codes else None)

    def vector() -> np.ndarray:
        return levels[rng.integers(0, 256, n_nodes)] if codes else rng.random(n_nodes, np.float32)

    v = vector()
    for k in range(memory.capacity):
        v_next, done = vector(), rng.random() < 0.05
        memory.add(v, int(rng.integers(0, n_actions)), -float(done), v_next, done)
        v = vector() if (k + 1) % 20 == 0 else v_next
    agent = LinearQAgent(initial_weights(rng, n_actions, n_nodes), 4e-4, 0.995, rng)
    return time_per_call(
        lambda: agent.learn(memory, 256), calls=200 if quick else 2000, repeats=3 if quick else 7
    )


def core_figures(backend: str | None, quick: bool) -> dict[str, Figure]:
    """The core's own figures (not tied to a backend)."""
    if backend is not None:
        return {}
    return {
        "agent.update_us": agent_update_figure(quick),
        "agent.update_us.codes": agent_update_figure(quick, codes=True),
    }
