"""Lockstep ``sim`` reservoirs: one compiled call answers the inputs of T trials.

Used by :func:`labrl.lockstep.train_many` through ``SimBackend.lockstep``.
Each trial keeps its own :class:`~sim_backend.elm.SimBackend` for its noise
(drawn from its own generator, in blocks, as alone) and its resumable state;
only the detection kernel runs once for all rows. The kernel treats rows
independently, so trial i's row is exactly what its backend alone returns.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from labrl.backend import LockstepReservoirs
from sim_backend.elm import SimBackend


class SimLockstep(LockstepReservoirs):
    """T extreme learning machines of one recipe (one per trial), answered together."""

    def __init__(self, recipe: Any, rngs: list[np.random.Generator]):
        super().__init__([SimBackend(recipe, recipe.backend_settings("sim"), g) for g in rngs])
        self._noise = np.empty((len(rngs), self.n_nodes), dtype=np.float32)
        self._out = np.empty((len(rngs), self.n_nodes), dtype=np.float32)

    def respond_rows(self, U: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Node values (len(rows), N) float32 of trials ``rows`` for their inputs U."""
        n = len(rows)
        noise = self._noise[:n]
        for j, i in enumerate(rows):
            noise[j] = self.members[i]._next_noise()[0]
        U = np.ascontiguousarray(U, dtype=np.float64)
        return self.members[0]._run(U, self._out[:n], noise).copy()

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "lockstep_trials": len(self.members)}
