"""Which way to run a lockstep group's Eq. (4): measured where it runs.

The multi-trial update (:func:`labrl.update_kernel.sequential_update_many`)
can run serial or on numba's threads, each reading the minibatches' rows
in place or touching them first; all give the same weights bit for bit, and
which is fastest depends on the cores' other work and on where the memories
live (docs/benchmarks.md, "Touching the rows first").
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

import numba
import numpy as np

from labrl.update_kernel import sequential_update_many, sequential_update_many_parallel


def group_updates() -> list[Callable]:
    """The ways to run Eq. (4) for several trials, all bit for bit the same: serial,
    and on numba's threads if there are two; each plain and touching the rows first."""
    ways = [sequential_update_many]
    if numba.get_num_threads() > 1:
        ways.append(sequential_update_many_parallel)
    return [functools.partial(f, touch=t) for f in ways for t in (False, True)]


class FasterUpdate:
    """Picks the fastest of several calls that give the same result: the multi-trial Eq. (4)
    update serial or on numba's threads, each with or without loading the minibatches'
    rows first (``touch``; bit for bit the same weights every way).

    Which is fastest depends on what else the cores do (on 2 cores shared with an
    emulator or other runs the threaded update can be 3x slower, docs/benchmarks.md)
    and on where the memories live (touching the rows first cut the update of memories
    out of cache by a quarter to a half, and slowed one in cache and float32 rows), so
    the choice is measured where it runs: ``probes`` timed calls of each, in turn,
    after one untimed warm-up call of each (the thread pool's start), then the one
    with the lowest median for the next ``keep`` calls, then measured again (and
    whenever :meth:`measure_again` is called: :class:`Readouts` does so each time its
    memories have doubled).
    """

    def __init__(self, *variants: Callable, probes: int = 5, keep: int = 2000):
        if len(variants) < 2:
            raise ValueError("FasterUpdate: give at least two variants")
        self.variants = variants
        self.probes, self.keep = probes, keep
        self._times: list[list[float]] = [[] for _ in variants]
        self._calls = 0  # since the last measurement began
        self.choice: int | None = None  # the index of the variant in use; None while measuring

    def measure_again(self) -> None:
        """Start a new measurement at the next call (what is fastest may have changed)."""
        self.choice, self._calls = None, 0
        self._times = [[] for _ in self.variants]

    def __call__(self, *args: Any) -> None:
        if self.choice is not None:
            self.variants[self.choice](*args)
            self._calls += 1
            if self._calls >= self.keep:
                self.measure_again()
            return
        n = len(self.variants)
        k = self._calls % n
        t0 = time.perf_counter()
        self.variants[k](*args)
        if self._calls >= n:  # the first call of each is a warm-up
            self._times[k].append(time.perf_counter() - t0)
        self._calls += 1
        if len(self._times[-1]) >= self.probes:
            self.choice = int(np.argmin([np.median(t) for t in self._times]))
            self._calls = 0


__all__ = ["FasterUpdate", "group_updates"]
