"""``sim``: the experiment's no-feedback MZM extreme learning machine (Fig. 2b).

Each node's drive u_i is held for one node interval theta (Eq. (2)); the
MZM transmits ``cos^2((pi/4) u_i + phi0)`` (the model's units, DESIGN.md);
the photodetector's finite bandwidth lets each node leak into the next
(first-order low-pass, exact node mean, :func:`sim_backend.optics.node_mean_lowpass`);
the scope adds measurement noise, a detector offset and ADC quantisation.
Node values are the detected power as a fraction of the modulator's peak
transmission: cos^2 in [0, 1], plus noise.

Shapes and units:

==========  =======  =========================================
 input u     (N,)     model units, MZM phase (pi/4) u + phi0
 output v    (N,)     float32, fraction of peak transmission
==========  =======  =========================================

>>> import numpy as np
>>> from labrl.recipe import validate_recipe
>>> recipe = validate_recipe({"backend": {"sim": {"noise_std": 0.0, "adc_bits": None}}})
>>> sim = SimBackend.from_recipe(recipe, np.random.default_rng(0))
>>> v = sim.respond(np.zeros(600))
>>> float(v.mean().round(3))  # quadrature: cos^2(-pi/4)
0.5
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, model_validator

from labrl.backend import ReservoirBackend
from sim_backend.optics import QUADRATURE_RAD


class SimSettings(BaseModel):
    """Recipe section ``backend.sim``: the simulated detection chain."""

    model_config = ConfigDict(extra="forbid")

    phase_offset_rad: float = Field(
        QUADRATURE_RAD, ge=-2 * math.pi, le=2 * math.pi, description="MZM bias phi0, rad"
    )
    detector_bandwidth_hz: float | None = Field(
        12e9, gt=0, description="photodetector 3 dB bandwidth, Hz (null: infinite)"
    )
    noise_std: float = Field(
        0.02, ge=0, le=1, description="additive measurement noise, rms, fraction of peak"
    )
    detector_offset: float = Field(
        0.0, ge=-1, le=1, description="DC offset of the detected level, fraction of peak"
    )
    adc_bits: int | None = Field(8, ge=1, le=16, description="scope ADC resolution (null: off)")
    adc_low: float = Field(-0.1, description="ADC full-scale low end, fraction of peak")
    adc_high: float = Field(1.1, description="ADC full-scale high end, fraction of peak")

    @model_validator(mode="after")
    def _adc_range(self) -> SimSettings:
        if self.adc_high <= self.adc_low:
            raise ValueError(f"adc_high ({self.adc_high}) must exceed adc_low ({self.adc_low})")
        return self


@njit(cache=True, fastmath=False, nogil=True)
def _elm_kernel(
    u: np.ndarray,
    noise: np.ndarray,
    out: np.ndarray,
    phase_offset: float,
    leak: float,
    pole: float,
    offset: float,
    adc_levels: int,
    adc_low: float,
    adc_high: float,
) -> None:
    """Rows of u (B, N) -> node values (B, N); noise (B, N) is pre-drawn standard normal scaled."""
    quarter_pi = math.pi / 4
    batch, n = u.shape
    for b in range(batch):
        p0 = math.cos(quarter_pi * u[b, 0] + phase_offset) ** 2
        state = p0  # the detector starts settled at the first level
        for i in range(n):
            p = math.cos(quarter_pi * u[b, i] + phase_offset) ** 2
            # exact mean over the node interval of a first-order low-pass
            # driven by p from the filter state left by the previous node
            mean = p + (state - p) * leak
            state = pole * state + (1.0 - pole) * p
            x = mean + offset + noise[b, i]
            if adc_levels > 0:
                x = min(max(x, adc_low), adc_high)
                step = (adc_high - adc_low) / adc_levels
                x = round((x - adc_low) / step) * step + adc_low
            out[b, i] = x


class SimBackend(ReservoirBackend):
    """No-feedback MZM extreme learning machine with measurement noise (the experiment)."""

    name = "sim"
    Settings = SimSettings

    def __init__(self, recipe, settings: SimSettings, rng: np.random.Generator):
        super().__init__(recipe, settings, rng)
        theta_s = recipe.reservoir.node_interval_ns * 1e-9
        if settings.detector_bandwidth_hz is None:
            self._pole, self._leak = 0.0, 0.0
        else:
            tau = 1.0 / (2 * math.pi * settings.detector_bandwidth_hz)
            self._pole = math.exp(-theta_s / tau)
            self._leak = (tau / theta_s) * (1.0 - self._pole)
        self._levels = (1 << settings.adc_bits) - 1 if settings.adc_bits else 0
        self._out = np.empty((1, self.n_nodes), dtype=np.float32)
        # Noise is drawn NOISE_BLOCK inputs at a time (one generator call instead
        # of one per step); the unused rows are part of the resumable state.
        self._noise_block = np.zeros((self.NOISE_BLOCK, self.n_nodes), dtype=np.float32)
        self._noise_row = self.NOISE_BLOCK if settings.noise_std > 0 else 0

    NOISE_BLOCK = 64

    def _next_noise(self) -> np.ndarray:
        """Noise for one input, (1, N): the next row of the current block."""
        if self._noise_row == self.NOISE_BLOCK:
            self.rng.standard_normal(dtype=np.float32, out=self._noise_block)
            self._noise_block *= np.float32(self.settings.noise_std)
            self._noise_row = 0
        row = self._noise_row
        if self.settings.noise_std > 0:
            self._noise_row += 1
        return self._noise_block[row : row + 1]

    def _run(self, U: np.ndarray, out: np.ndarray, noise: np.ndarray) -> np.ndarray:
        s = self.settings
        _elm_kernel(
            U,
            noise,
            out,
            s.phase_offset_rad,
            self._leak,
            self._pole,
            s.detector_offset,
            self._levels,
            s.adc_low,
            s.adc_high,
        )
        return out

    def respond(self, u: np.ndarray) -> np.ndarray:
        """Node values (N,) float32 for one masked input u (N,)."""
        U = np.ascontiguousarray(u, dtype=np.float64).reshape(1, -1)
        return self._run(U, self._out, self._next_noise())[0].copy()

    def respond_batch(self, U: np.ndarray) -> np.ndarray:
        """Node values (B, N) for B inputs, one compiled call."""
        U = np.ascontiguousarray(np.atleast_2d(U), dtype=np.float64)
        out = np.empty(U.shape, dtype=np.float32)
        noise = np.zeros(U.shape, dtype=np.float32)
        if self.settings.noise_std > 0:
            self.rng.standard_normal(dtype=np.float32, out=noise)
            noise *= np.float32(self.settings.noise_std)
        return self._run(U, out, noise)

    @classmethod
    def lockstep(cls, recipe: Any, rngs: list[np.random.Generator]) -> Any:
        """T machines of one recipe, one kernel call per step (:mod:`sim_backend.elm_lockstep`)."""
        from sim_backend.elm_lockstep import SimLockstep

        return SimLockstep(recipe, rngs)

    def get_state(self) -> dict[str, Any]:
        """RNG state plus the drawn, unused noise rows."""
        return {**super().get_state(), "noise_block": self._noise_block.copy(),
                "noise_row": self._noise_row}  # fmt: skip

    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        self._noise_block[:] = state["noise_block"]
        self._noise_row = int(state["noise_row"])

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["model"] = "MZM extreme learning machine, cos^2((pi/4) u + phi0), no feedback"
        d["node_interval_ns"] = self.recipe.reservoir.node_interval_ns
        return d
