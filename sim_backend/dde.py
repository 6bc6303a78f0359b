"""``dde``: the paper's optoelectronic delay reservoir, Eq. (5)-(6), with feedback.

The model (Kanno & Uchida 2022, Methods, Table 2)::

    tau_L dx/dt = -(1 + tau_L/tau_H) x - y
                  + beta cos^2[kappa x(t - tau) + (pi/4) u(t) + phi0] + xi(t)      (5)
    tau_H dy/dt = x                                                              (6)

with (2 pi tau_L)^-1 = 12.5 GHz, (2 pi tau_H)^-1 = 0.625 MHz, tau = 239.6 ns
(= T_m - theta), beta = 1, kappa = 0.9, phi0 = -pi/4, and white Gaussian
noise <xi(t) xi(t')> = D delta(t - t') whose strength D the paper leaves
open (default 0). The input u(t) is Eq. (2): node i's masked value u_i held
for one node interval theta.

Integration. A node interval is split into ``samples_per_node`` steps. Over
each step the linear band-pass is advanced exactly (matrix exponential) for a
forcing that varies linearly between its values at the step's ends; those
values need x one delay earlier, which is already known because the delay is
at least one step. The node mean is the exact integral of x over its steps.
The noise is integrated exactly too (its covariance over a step, Van Loan's
method), so its effect does not depend on the step size. What remains is the
first-order hold of the delayed forcing, second order in the step: where the
delayed x jumps (within tau_L = theta / 31 of a node boundary) the hold
smooths the jump over one step. At 8 samples per node, against 64, x at a
node's end is within 1e-3 (node states are about +-0.5), while the node
mean, which sees that first step, is within 0.03 (0.006 on average);
tests/test_dde.py states the tolerances. The loop over steps is compiled
(:mod:`sim_backend.dde_kernels`).

State. The reservoir runs on from one input to the next, as the fibre loop
does: x's history over the last delay and the high-pass state y carry over.
``reset_mode: rest`` instead restarts it from rest at every ``reset()``
(episode start). Rest is the fixed point with u = 0: x = 0 throughout the
delay line and y = beta cos^2(phi0).

Node states are x of Eq. (5), not normalised (DESIGN.md): the node's mean
over its interval (``node_sampling: mean``, the default, as a scope
averaging its 20 samples per node would give) or x at its end (``end``).

Trials. A backend built with B generators runs B independent reservoirs,
one per trial, all starting at rest; ``respond_batch(U)`` advances them by one
input each in one compiled call. Trial i's noise comes from its own
generator, drawn as a one-trial backend draws it, and the kernel computes
B = 1 and B > 1 alike, so trial i's column is what a backend built for it
alone gives. The reservoirs share one time line (one ring index): a trial
left out of a call (finished) runs on with zero input and no noise.

Example:
    >>> from labrl.recipe import validate_recipe
    >>> import numpy as np
    >>> recipe = validate_recipe({"backend": {"kind": "dde"}})
    >>> be = DdeBackend.from_recipe(recipe, np.random.default_rng(0))
    >>> v = be.respond(np.zeros(600))
    >>> v.shape, bool(abs(v).max() < 1e-12)  # rest is the u = 0 fixed point
    ((600,), True)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator
from scipy import linalg

from labrl.backend import ReservoirBackend
from labrl.errors import InputError, RecipeError
from sim_backend.dde_kernels import COEF_NAMES, advance


class DdeSettings(BaseModel):
    """Recipe section ``backend.dde``: the parameters of Eq. (5)-(6) (Table 2)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    lowpass_hz: float = Field(
        12.5e9,
        gt=0,
        le=1e15,
        description="(2 pi tau_L)^-1, low-pass cutoff, Hz (Table 2: 12.5 GHz)",
    )
    highpass_hz: float = Field(
        0.625e6, gt=0, description="(2 pi tau_H)^-1, high-pass cutoff, Hz (Table 2: 0.625 MHz)"
    )
    samples_per_node: int = Field(
        8, ge=1, le=4096, description="integration steps per node interval theta"
    )
    delay_ns: float = Field(
        239.6,
        gt=0,
        description="feedback delay tau, ns; at most T_m = N theta (Table 2: T_m - theta)",
    )
    feedback_strength: float = Field(
        0.9, ge=-100, le=100, description="kappa, dimensionless (Table 2: 0.9; oscillates above ~1)"
    )
    gain: float = Field(1.0, ge=0, le=100, description="beta, dimensionless (Table 2: 1.0)")
    phase_offset_rad: float = Field(
        -math.pi / 4, ge=-10, le=10, description="phi0, MZM offset phase, rad (Table 2: -pi/4)"
    )
    noise_strength: float = Field(
        0.0,
        ge=0,
        le=1e3,
        description=(
            "D of <xi(t) xi(t')> = D delta(t - t'), ns; x's noise std is about sqrt(D / 2 tau_L)"
        ),
    )
    node_sampling: Literal["mean", "end"] = Field(
        "mean",
        description="node state: mean of x over each node interval, or x at the interval's end",
    )
    reset_mode: Literal["keep", "rest"] = Field(
        "keep", description="at reset(): keep running (fibre loop) or restart from rest"
    )

    @field_validator("highpass_hz")
    @classmethod
    def _band_pass(cls, v: float, info: ValidationInfo) -> float:
        low = info.data.get("lowpass_hz")
        if low is not None and v >= low:
            raise ValueError(f"highpass_hz must be below lowpass_hz ({low:g} Hz), got {v:g} Hz")
        return v

    @field_validator("delay_ns")
    @classmethod
    def _delay_fits(cls, v: float, info: ValidationInfo) -> float:
        # Cross-check against the reservoir section (recipe.reservoir in the context).
        reservoir = (info.context or {}).get("reservoir")
        spn = info.data.get("samples_per_node")
        if reservoir is None or spn is None:
            return v
        t_m = reservoir.nodes * reservoir.node_interval_ns
        step = reservoir.node_interval_ns / spn
        if v > t_m * (1 + 1e-12):
            raise ValueError(
                "delay_ns must be at most T_m = nodes x node_interval_ns"
                f" = {t_m:g} ns, got {v:g} ns"
            )
        if v < step * (1 - 1e-12):
            raise ValueError(
                "delay_ns must be at least one integration step,"
                f" node_interval_ns / samples_per_node = {step:g} ns, got {v:g} ns"
            )
        return v


def _cholesky3(q: np.ndarray) -> np.ndarray:
    """Lower-triangular L with L L^T = q for a 3x3 covariance that may be near singular.

    (The step's y and step-mean noise are almost fully correlated with x's, so
    np.linalg.cholesky can fail on rounding; negative pivots are taken as 0.)
    """
    n = q.shape[0]
    chol = np.zeros_like(q)
    for i in range(n):
        for k in range(i + 1):
            s = q[i, k] - chol[i, :k] @ chol[k, :k]
            if i == k:
                chol[i, i] = math.sqrt(max(s, 0.0))
            elif chol[k, k] > 0:
                chol[i, k] = s / chol[k, k]
    return chol


class _Reservoirs:
    """B reservoirs' dynamic state: x's ring buffer (shared index) and y."""

    __slots__ = ("hist", "pos", "y")

    def __init__(self, hist: np.ndarray, pos: int, y: np.ndarray):
        self.hist, self.pos, self.y = hist, pos, y

    def order(self) -> np.ndarray:
        """Ring slots of x over the last ``H - 1`` samples, oldest first, x now last."""
        size = self.hist.shape[0]
        return (self.pos + 2 + np.arange(size - 1)) % size


class DdeBackend(ReservoirBackend):
    """The delay-differential-equation reservoir of Eq. (5)-(6) (the paper's numerical model).

    Shapes and units:
        ``respond(u)``: u of Eq. (1), ``(N,)`` float, model units (MZM phase
        ``(pi/4) u``) -> node states, ``(N,)`` float64, x of Eq. (5)
        (dimensionless; 0 at rest, roughly in [-1, 1]); one trial.
        ``respond_batch(U)``: ``(B, N) -> (B, N)``, row i for trial i.

    Args:
        recipe: the run's validated recipe (reservoir.nodes, node_interval_ns).
        settings: :class:`DdeSettings`.
        rng: the run's generator for xi(t), or one per trial; saved in ``get_state``.
    """

    name: ClassVar[str] = "dde"
    Settings: ClassVar[type[BaseModel]] = DdeSettings
    deterministic: ClassVar[bool] = True  # the noise is seeded: same seed, same run
    max_trials: ClassVar[int | None] = None

    def __init__(self, recipe: Any, settings: BaseModel, rng: np.random.Generator):
        super().__init__(recipe, settings, rng)
        res = recipe.reservoir
        try:  # Settings built without the recipe's context: check them against it now.
            settings = DdeSettings.model_validate(settings.model_dump(), context={"reservoir": res})
        except ValidationError as exc:
            err = exc.errors()[0]
            key = "backend.dde." + ".".join(str(p) for p in err["loc"])
            raise RecipeError(recipe.source, key, err["msg"]) from None
        self.settings = settings
        s = settings
        self.theta_ns = res.node_interval_ns
        self.spn = s.samples_per_node
        self.dt_ns = self.theta_ns / self.spn
        self.steps_per_input = self.n_nodes * self.spn
        self.tau_l_ns = 1e9 / (2 * math.pi * s.lowpass_hz)
        self.tau_h_ns = 1e9 / (2 * math.pi * s.highpass_hz)
        delay_steps = s.delay_ns / self.dt_ns
        self.di = int(math.floor(delay_steps + 1e-9))
        frac = delay_steps - self.di
        self.frac = 0.0 if frac < 1e-9 else frac
        self.mean = s.node_sampling == "mean"
        self.y_rest = s.gain * math.cos(s.phase_offset_rad) ** 2
        self._coef, self._noise_x_std = self._coefficients()
        self._noisy = s.noise_strength > 0
        self._no_noise = np.empty((0, 3, 1))
        self._res = self._rest(self.n_trials)
        self._noise = np.zeros((self.steps_per_input, 3, self.n_trials)) if self._noisy else None

    # -- the exact step ----------------------------------------------------
    def _coefficients(self) -> tuple[np.ndarray, float]:
        """Exact step coefficients for a first-order-hold forcing, and the noise's.

        Returns the ``coef`` vector of :func:`sim_backend.dde_kernels.advance`
        and the stationary standard deviation of x from the noise alone.
        """
        s = self.settings
        tl, th, dt = self.tau_l_ns, self.tau_h_ns, self.dt_ns
        a = np.array([[-(1 + tl / th) / tl, -1 / tl], [1 / th, 0.0]])
        bvec = np.array([1 / tl, 0.0])
        # Augmented state (x, y, q, f, g) over the step in tau = t / dt in [0, 1]:
        # d(x, y)/dtau = dt (A (x, y) + b f), dq/dtau = x (q(1) = the step's mean
        # of x), df/dtau = g, dg/dtau = 0, so f goes linearly from F0 to F0 + g = F1.
        m = np.zeros((5, 5))
        m[:2, :2] = a * dt
        m[:2, 3] = bvec * dt
        m[2, 0] = 1.0
        m[3, 4] = 1.0
        e = linalg.expm(m)
        phi, g0, g1 = e[:2, :2], e[:2, 3], e[:2, 4]
        qrow = e[2, [0, 1, 3, 4]]
        # Noise over one step for (x, y, q): Q = D int_0^dt e^{Cs} c c^T e^{C^T s} ds,
        # C the generator of (x, y, q) in time (dq/dt = x / dt), by Van Loan's method.
        d = s.noise_strength
        gen = np.zeros((3, 3))
        gen[:2, :2] = a
        gen[2, 0] = 1 / dt
        cvec = np.array([1 / tl, 0.0, 0.0])
        vl = np.zeros((6, 6))
        vl[:3, :3] = -gen * dt
        vl[:3, 3:] = d * np.outer(cvec, cvec) * dt
        vl[3:, 3:] = gen.T * dt
        ev = linalg.expm(vl)
        q = ev[3:, 3:].T @ ev[:3, 3:]
        chol = _cholesky3(0.5 * (q + q.T))
        values = {
            "phi00": phi[0, 0],
            "phi01": phi[0, 1],
            "phi10": phi[1, 0],
            "phi11": phi[1, 1],
            "g0x": g0[0],
            "g0y": g0[1],
            "g1x": g1[0],
            "g1y": g1[1],
            "q_x": qrow[0],
            "q_y": qrow[1],
            "q_f": qrow[2],
            "q_g": qrow[3],
            "l00": chol[0, 0],
            "l10": chol[1, 0],
            "l11": chol[1, 1],
            "l20": chol[2, 0],
            "l21": chol[2, 1],
            "l22": chol[2, 2],
            "kappa": s.feedback_strength,
            "beta": s.gain,
            "frac": self.frac,
            "phi0": s.phase_offset_rad,
        }
        coef = np.array([values[k] for k in COEF_NAMES], dtype=np.float64)
        # Stationary covariance of the noisy band-pass alone: A P + P A^T + D b b^T = 0.
        p = linalg.solve_continuous_lyapunov(a, -d * np.outer(bvec, bvec))
        return coef, math.sqrt(max(p[0, 0], 0.0))

    def _rest(self, n_res: int) -> _Reservoirs:
        """B reservoirs at the u = 0 fixed point: x = 0 over the delay, y = beta cos^2(phi0)."""
        size = self.di + 3
        return _Reservoirs(np.zeros((size, n_res)), size - 1, np.full(n_res, self.y_rest))

    def _noise_for(self, active: np.ndarray | None) -> np.ndarray:
        """Standard normals (steps, 3, B) for one input: trial i's column from its generator."""
        if not self._noisy:
            return self._no_noise
        steps = self.steps_per_input
        if self.n_trials == 1:
            return self.rng.standard_normal((steps, 3, 1))
        noise = self._noise
        if active is None:
            trials = range(self.n_trials)
        else:
            noise[:] = 0.0
            trials = active
        for i in trials:
            noise[:, :, i] = self.rngs[i].standard_normal((steps, 3))
        return noise

    def _check(self, u: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        if u.shape != shape:
            want = "(N,)" if len(shape) == 1 else "(B, N)"
            raise InputError(f"dde: input must have shape {want} = {shape}, got {u.shape}")
        return u

    # -- ReservoirBackend ----------------------------------------------------
    def reset(self, trials: Sequence[int] | None = None) -> None:
        """Episode start of ``trials`` (None: all): back to rest if ``reset_mode`` is ``rest``,
        else keep running."""
        if self.settings.reset_mode != "rest":
            return
        if trials is None:
            self._res = self._rest(self.n_trials)
        else:
            # the other reservoirs' histories stay at the shared ring index
            self._res.hist[:, trials] = 0.0
            self._res.y[trials] = self.y_rest

    def respond(self, u: np.ndarray) -> np.ndarray:
        """Run one input period T_m with node i's u_i held for theta (Eq. 2); x per node (Eq. 5).

        One-trial backends only.
        """
        if self.n_trials != 1:
            raise InputError(f"dde: respond() serves one trial; this backend runs {self.n_trials}")
        return self.respond_batch(self._check(u, (self.n_nodes,))[None])[0]

    def respond_batch(self, U: np.ndarray, active: Sequence[int] | None = None) -> np.ndarray:
        """Advance every trial's reservoir by its input, in one compiled call: (B, N) -> (B, N).

        ``active``: only those trials read their input and draw noise; the
        others run on with u = 0 (see :meth:`ReservoirBackend.respond_batch`).
        """
        U = self._check(U, (self.n_trials, self.n_nodes))
        if active is None:
            u = np.ascontiguousarray(U.T)
        else:
            active = np.asarray(active, dtype=np.int64)
            u = np.zeros((self.n_nodes, self.n_trials))
            u[:, active] = U[active].T
        res = self._res
        out = np.empty((self.n_nodes, self.n_trials))
        res.pos = advance(
            res.hist, res.pos, res.y, u, self.spn, self.di, self._coef,
            self._noise_for(active), self.mean, out,
        )  # fmt: skip
        return np.ascontiguousarray(out.T)

    def describe(self) -> dict[str, Any]:
        """Identity, settings and the physics derived from them."""
        d = super().describe()
        s = self.settings
        d["physics"] = {
            "equations": "Kanno & Uchida 2022, Eq. (5)-(6)",
            "tau_l_ns": self.tau_l_ns,
            "tau_h_ns": self.tau_h_ns,
            "delay_ns": s.delay_ns,
            "input_period_ns": self.n_nodes * self.theta_ns,
            "delay_mismatch_ns": self.n_nodes * self.theta_ns - s.delay_ns,
            "kappa": s.feedback_strength,
            "beta": s.gain,
            "loop_gain_beta_kappa": s.gain * s.feedback_strength,
            "phi0_rad": s.phase_offset_rad,
            "noise_strength_ns": s.noise_strength,
            "noise_x_std": self._noise_x_std,
            "step_ns": self.dt_ns,
            "steps_per_input": self.steps_per_input,
            "delay_steps": self.di + self.frac,
            "integrator": "exact band-pass step, first-order hold of the delayed forcing",
            "node_sampling": s.node_sampling,
            "reset_mode": s.reset_mode,
        }
        return d

    def get_state(self, trial: int = 0) -> dict[str, Any]:
        """Trial ``trial``'s RNG, its x over the last delay (oldest first) and its y."""
        res = self._res
        return {
            **super().get_state(trial),
            "x_history": res.hist[res.order(), trial].copy(),
            "y": float(res.y[trial]),
        }

    def set_state(self, state: dict[str, Any], trial: int = 0) -> None:
        """Restore trial ``trial`` from what :meth:`get_state` returned (same settings)."""
        x = np.asarray(state["x_history"], dtype=np.float64)
        res = self._res
        if x.shape != (res.hist.shape[0] - 1,):
            raise InputError(
                f"dde: saved history has shape {x.shape}, expected ({res.hist.shape[0] - 1},);"
                " was it saved with other settings?"
            )
        super().set_state(state, trial)
        res.hist[res.order(), trial] = x
        res.y[trial] = float(state["y"])
