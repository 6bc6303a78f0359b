"""Lockstep ``dde`` reservoirs: one compiled call advances the reservoirs of T trials.

Used by :func:`labrl.lockstep.train_many` through ``DdeBackend.lockstep``.
Trial i's column gives exactly what a single :class:`~sim_backend.dde.DdeBackend`
built with ``rngs[i]`` gives for the same inputs: the kernel treats columns
independently and computes B = 1 and B > 1 alike, and each trial's noise is
drawn from its own generator in the single backend's order.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from labrl.backend import LockstepReservoirs
from sim_backend.dde import DdeBackend
from sim_backend.dde_kernels import advance


class DdeLockstep(LockstepReservoirs):
    """T delay reservoirs of one recipe (one per trial), advanced together.

    Every call advances all T columns (a finished trial's column gets u = 0
    and is never read again), so the ring buffers keep one shared index.
    """

    def __init__(self, recipe: Any, rngs: list[np.random.Generator]):
        self.model = DdeBackend(recipe, recipe.backend_settings("dde"), rngs[0])
        self.rngs = rngs
        self.n_nodes = self.model.n_nodes
        self.n_trials = len(rngs)
        self.res = self.model._rest(self.n_trials)
        self._u = np.zeros((self.n_nodes, self.n_trials))
        self._out = np.empty((self.n_nodes, self.n_trials))
        steps = self.model.steps_per_input
        self._noise = (
            np.zeros((steps, 3, self.n_trials)) if self.model._noisy else self.model._no_noise
        )

    def __len__(self) -> int:
        return self.n_trials

    def open(self) -> None:
        """Nothing to connect."""

    def close(self) -> None:
        """Nothing to release."""

    def reset_rows(self, rows: np.ndarray) -> None:
        """Episode start: columns ``rows`` back to rest if ``reset_mode`` is ``rest``."""
        if self.model.settings.reset_mode == "rest":
            self.res.hist[:, rows] = 0.0
            self.res.y[rows] = self.model.y_rest

    def respond_rows(self, U: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Node states x (len(rows), N) float32 of trials ``rows`` for their inputs U."""
        m = self.model
        self._u[:] = 0.0
        self._u[:, rows] = np.asarray(U, dtype=np.float64).T
        if m._noisy:
            steps = m.steps_per_input
            self._noise[:] = 0.0
            for i in rows:
                self._noise[:, :, i] = self.rngs[i].standard_normal((steps, 3))
        self.res.pos = advance(
            self.res.hist, self.res.pos, self.res.y, self._u, m.spn, m.di, m._coef,
            self._noise, m.mean, self._out,
        )  # fmt: skip
        return self._out[:, rows].T.astype(np.float32)

    def member_state(self, i: int) -> dict[str, Any]:
        """Trial i's state in :meth:`DdeBackend.get_state`'s form (for ``--resume``)."""
        hist = self.res.history()
        return {
            "rng": self.rngs[i].bit_generator.state,
            "single": {"x_history": hist[:, i : i + 1], "y": self.res.y[i : i + 1].copy()},
            "batch": None,
        }

    def describe(self) -> dict[str, Any]:
        return {**self.model.describe(), "lockstep_trials": self.n_trials}
