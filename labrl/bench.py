"""``labrl bench``: timing figures, each a median over repeats after a warm-up.

Figures come from the core (agent update) and from every package that
declares a function in the entry-point group ``labrl.benchmarks``::

    def figures(backend: str | None, quick: bool) -> dict[str, Figure]

A figure is ``{"median": x, "min": x, "max": x, "unit": "..."}`` (DESIGN.md,
"Benchmarks"). Functions return only the figures they can measure here.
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
    results: dict[str, Figure] = {}
    for ep in sorted(entry_points(group=BENCH_GROUP), key=lambda e: e.name):
        try:
            fn = ep.load()
        except Exception:  # a package that is not there yet contributes nothing
            continue
        results.update(fn(backend, quick))
    return dict(sorted(results.items()))
