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
 inputs U    (B, N)   one row per trial (``respond_batch``)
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
from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, model_validator

from labrl.backend import ReservoirBackend
from labrl.errors import InputError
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


#: Significant bits of the ADC step (:func:`adc_grid`): a level is an integer
#: of up to 24 - 16 = 8 bits times the step, exact in float32.
ADC_STEP_BITS = 16


def adc_grid(adc_levels: int, adc_low: float, adc_high: float) -> tuple[float, float]:
    """The ADC's full-scale (low, high) moved onto a grid exact in float32.

    The step (high - low) / levels is rounded to :data:`ADC_STEP_BITS`
    significant bits and low to an integer multiple k of it, so level q is
    (q + k) step: exact in float32 while |q + k| < 2^(24 - ADC_STEP_BITS)
    (an 8-bit ADC whose range holds 0), and float32(q) * step + low gives
    it exactly however it is evaluated (with or without FMA). Each end moves
    by less than one step. Otherwise (more bits, a range far from 0) the
    ends are returned as given.
    """
    step = (adc_high - adc_low) / adc_levels
    mantissa, exponent = math.frexp(step)
    step = math.ldexp(round(mantissa * 2**ADC_STEP_BITS), exponent - ADC_STEP_BITS)
    k = round(adc_low / step)
    if max(abs(k), abs(k + adc_levels)) >= 2 ** (24 - ADC_STEP_BITS):
        return adc_low, adc_high
    return k * step, (k + adc_levels) * step


@njit(cache=True, fastmath=False, nogil=True)
def _adc_output_levels(adc_levels: int, adc_low: float, adc_high: float, out: np.ndarray) -> None:
    """Every value the ADC step of :func:`_elm_kernel` can give, as it computes them."""
    step = (adc_high - adc_low) / adc_levels
    for q in range(adc_levels + 1):
        out[q] = q * step + adc_low


def adc_output_levels(adc_bits: int, adc_low: float = -0.1, adc_high: float = 1.1) -> np.ndarray:
    """The float32 values (2^bits,) an ADC of ``adc_bits`` gives (``SimBackend.node_levels``)."""
    n = (1 << adc_bits) - 1
    low, high = adc_grid(n, adc_low, adc_high)
    out = np.empty(n + 1, np.float32)
    _adc_output_levels(n, low, high, out)
    return out


class SimBackend(ReservoirBackend):
    """No-feedback MZM extreme learning machine with measurement noise (the experiment).

    Runs any number of trials: each has its own noise generator and noise
    block, and one compiled call answers every trial's input. The kernel
    treats rows independently, so trial i's row is what a one-trial backend
    with trial i's generator returns.
    """

    name = "sim"
    Settings = SimSettings
    max_trials = None
    #: Noise is drawn this many inputs at a time per trial (one generator call
    #: instead of one per step); the unused rows are part of the resumable state.
    NOISE_BLOCK = 64

    def __init__(self, recipe, settings: SimSettings, rng):
        super().__init__(recipe, settings, rng)
        theta_s = recipe.reservoir.node_interval_ns * 1e-9
        if settings.detector_bandwidth_hz is None:
            self._pole, self._leak = 0.0, 0.0
        else:
            tau = 1.0 / (2 * math.pi * settings.detector_bandwidth_hz)
            self._pole = math.exp(-theta_s / tau)
            self._leak = (tau / theta_s) * (1.0 - self._pole)
        self._levels = (1 << settings.adc_bits) - 1 if settings.adc_bits else 0
        shape = (self.n_trials, self.NOISE_BLOCK, self.n_nodes)
        self._noise_block = np.zeros(shape, dtype=np.float32)
        self._noisy = settings.noise_std > 0
        # Next unused row of each trial's block; a full block is drawn when it is used up.
        self._noise_row = [self.NOISE_BLOCK if self._noisy else 0] * self.n_trials
        self._noise = np.zeros((self.n_trials, self.n_nodes), dtype=np.float32)
        self._shape = (self.n_trials, self.n_nodes)
        self._adc_low, self._adc_high = settings.adc_low, settings.adc_high
        if self._levels:  # node states are ADC codes: the replay memory may store them
            self._adc_low, self._adc_high = adc_grid(self._levels, self._adc_low, self._adc_high)
            self.node_levels = adc_output_levels(settings.adc_bits, settings.adc_low,
                                                 settings.adc_high)  # fmt: skip

    def _next_noise(self, trial: int) -> np.ndarray:
        """Noise for trial ``trial``'s next input, (N,): the next row of its block."""
        row = self._noise_row[trial]
        block = self._noise_block[trial]
        if row == self.NOISE_BLOCK:
            self.rngs[trial].standard_normal(dtype=np.float32, out=block)
            block *= np.float32(self.settings.noise_std)
            row = 0
        if self._noisy:
            self._noise_row[trial] = row + 1
        return block[row]

    def _run(self, U: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Node values (B, N) float32 for inputs U (B, N) float64 and their noise (B, N)."""
        s = self.settings
        out = np.empty(U.shape, dtype=np.float32)
        _elm_kernel(
            U,
            noise,
            out,
            s.phase_offset_rad,
            self._leak,
            self._pole,
            s.detector_offset,
            self._levels,
            self._adc_low,
            self._adc_high,
        )
        return out

    def respond(self, u: np.ndarray) -> np.ndarray:
        """Node values (N,) float32 for one masked input u (N,) of a one-trial backend."""
        if self.n_trials != 1:
            raise InputError(f"sim: respond() serves one trial; this backend runs {self.n_trials}")
        return self.respond_batch(np.reshape(u, (1, -1)))[0]

    def respond_batch(self, U: np.ndarray, active: Sequence[int] | None = None) -> np.ndarray:
        """Node values (B, N) float32, row i for trial i's input U[i], in one compiled call.

        ``active``: only those trials (see :meth:`ReservoirBackend.respond_batch`).
        """
        U = np.ascontiguousarray(U, dtype=np.float64)
        if U.shape != self._shape:
            raise InputError(
                f"sim: inputs must have shape (B, N) = ({self.n_trials}, {self.n_nodes}),"
                f" got {U.shape}"
            )
        if self.n_trials == 1:
            return self._run(U, self._next_noise(0)[None])
        noise = self._noise
        if active is None:
            for i in range(self.n_trials):
                noise[i] = self._next_noise(i)
            return self._run(U, noise)
        rows = np.asarray(active, dtype=np.int64)
        for j, i in enumerate(rows):
            noise[j] = self._next_noise(int(i))
        out = np.zeros(U.shape, dtype=np.float32)
        out[rows] = self._run(np.ascontiguousarray(U[rows]), noise[: len(rows)])
        return out

    def get_state(self, trial: int = 0) -> dict[str, Any]:
        """Trial ``trial``'s RNG state plus its drawn, unused noise rows."""
        return {**super().get_state(trial), "noise_block": self._noise_block[trial].copy(),
                "noise_row": self._noise_row[trial]}  # fmt: skip

    def set_state(self, state: dict[str, Any], trial: int = 0) -> None:
        super().set_state(state, trial)
        self._noise_block[trial] = state["noise_block"]
        self._noise_row[trial] = int(state["noise_row"])

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["model"] = "MZM extreme learning machine, cos^2((pi/4) u + phi0), no feedback"
        d["node_interval_ns"] = self.recipe.reservoir.node_interval_ns
        return d
