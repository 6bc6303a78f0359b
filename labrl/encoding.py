"""Input layer of the reservoir, Eq. (1): state normalisation and the input mask.

``u_n = (mu * s_n, b) M``: the state ``s_n`` (N_s elements) is mapped to
[-1, 1] per element, scaled by ``input_scale`` (mu), extended by the
``input_bias`` (b) and multiplied by the mask M of shape (N_s + 1) x N with
entries uniform in [-1, 1]. Node i thus gets
``mu * sum_p m_{p,i} s_p + b * m_{N_s+1,i}``: the bias gives every node its
own operating point on the MZM's cos^2 (the paper's key finding).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from labrl.errors import InputError, RecipeError

#: Normalisation bounds (state units) of the tasks the paper solves.
#: CartPole: position and angle are the episode limits (2.4, 12 degrees); the
#: velocities are unbounded and the paper does not say how it scaled them, so
#: they are clipped to +-3.0 (cart, m/s) and +-3.5 (pole tip, rad/s), which
#: covers what a balancing policy sees. MountainCar: the observation space.
TASK_BOUNDS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "CartPole": ((-2.4, -3.0, -0.2095, -3.5), (2.4, 3.0, 0.2095, 3.5)),
    "MountainCar": ((-1.2, -0.07), (0.6, 0.07)),
}


def task_family(env_id: str) -> str:
    """``CartPole-v0`` -> ``CartPole`` (the id without namespace and version)."""
    return env_id.split("/")[-1].split("-v")[0]


def observation_bounds(
    env_id: str,
    space_low: np.ndarray,
    space_high: np.ndarray,
    recipe_low: list[float] | None = None,
    recipe_high: list[float] | None = None,
    source: str = "<recipe>",
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds that map each observation element to [-1, 1].

    Order of precedence: the recipe's ``env.obs_low``/``env.obs_high``, the
    built-in bounds of CartPole and MountainCar, the observation space where
    it is finite.

    Raises:
        RecipeError: (naming ``source`` and ``env.obs_low``) a bound is unknown
            (unbounded space, no recipe bounds), not finite, not above its low
            bound, or the recipe's bounds do not match the observation's size.
    """
    n = int(np.prod(np.shape(space_low)))
    if recipe_low is not None:
        low, high = np.asarray(recipe_low, float), np.asarray(recipe_high, float)
        if low.size != n or high.size != n:
            raise RecipeError(
                source,
                "env.obs_low",
                f"{env_id} has {n} observation elements, the recipe gives {low.size} bounds",
            )
        _check_ranges(source, "env.obs_low", low, high, "the recipe's")
        return low, high
    family = task_family(env_id)
    if family in TASK_BOUNDS:
        low, high = (np.asarray(b, float) for b in TASK_BOUNDS[family])
        if low.size == n:
            return low, high
    low = np.asarray(space_low, float).ravel()
    high = np.asarray(space_high, float).ravel()
    unbounded = np.flatnonzero(~(np.isfinite(low) & np.isfinite(high)))
    if unbounded.size:
        raise RecipeError(
            source,
            "env.obs_low",
            f"{env_id} has unbounded observation elements {unbounded.tolist()}; "
            "give normalisation bounds in the recipe (env.obs_low, env.obs_high)",
        )
    _check_ranges(source, "env.obs_low", low, high, f"{env_id}'s observation space")
    return low, high


def _check_ranges(source: str, key: str, low: np.ndarray, high: np.ndarray, whose: str) -> None:
    """Refuse bounds that are not finite or whose high is not above their low (a zero
    range would divide by zero in the normalisation)."""
    bad = np.flatnonzero(~(np.isfinite(low) & np.isfinite(high) & (high > low)))
    if bad.size:
        i = int(bad[0])
        raise RecipeError(
            source,
            key,
            f"{whose} bounds of element {i} must be finite with high > low, "
            f"got low {low[i]:g}, high {high[i]:g}",
        )


def make_mask(n_state: int, n_nodes: int, seed: int) -> np.ndarray:
    """The (N_s + 1) x N input mask of Eq. (1), entries uniform in [-1, 1], from ``seed``."""
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n_state + 1, n_nodes))


class InputEncoder:
    """Eq. (1): observation -> masked input u (N,) in the model's units.

    Args:
        mask: (N_s + 1, N) input mask; the last row multiplies the bias.
        input_scale: mu.
        input_bias: b.
        low, high: normalisation bounds per observation element.
    """

    def __init__(
        self,
        mask: np.ndarray,
        input_scale: float,
        input_bias: float,
        low: np.ndarray,
        high: np.ndarray,
    ):
        self.mask = np.asarray(mask, dtype=np.float64)
        n_state = self.mask.shape[0] - 1
        low, high = np.asarray(low, float), np.asarray(high, float)
        if low.shape != (n_state,) or high.shape != (n_state,):
            raise InputError(f"normalisation bounds must have {n_state} elements")
        # s_norm = s * gain + shift, clipped; fold mu into the mask rows once.
        self._gain = 2.0 / (high - low)
        self._shift = -1.0 - low * self._gain
        self._weights = np.ascontiguousarray(input_scale * self.mask[:n_state])
        self._offset = input_bias * self.mask[n_state]

    def normalise(self, obs: np.ndarray) -> np.ndarray:
        """Map an observation to [-1, 1] per element (clipped)."""
        return np.clip(np.asarray(obs, dtype=np.float64) * self._gain + self._shift, -1.0, 1.0)

    def encode(self, obs: np.ndarray) -> np.ndarray:
        """u = (mu s, b) M for one observation (N_s,) -> (N,) float64."""
        out = np.empty(self._offset.shape[0])
        _encode_kernel(
            np.asarray(obs, dtype=np.float64).ravel(),
            self._gain,
            self._shift,
            self._weights,
            self._offset,
            out,
        )
        return out

    def encode_batch(self, obs: np.ndarray) -> np.ndarray:
        """u for a batch of observations (B, N_s) -> (B, N)."""
        return self.normalise(obs) @ self._weights + self._offset


@njit(cache=True, nogil=True)
def _encode_kernel(
    obs: np.ndarray,
    gain: np.ndarray,
    shift: np.ndarray,
    weights: np.ndarray,
    offset: np.ndarray,
    out: np.ndarray,
) -> None:
    """out = clip(obs * gain + shift, -1, 1) @ weights + offset, without temporaries."""
    out[:] = offset
    for p in range(obs.shape[0]):
        s = min(max(obs[p] * gain[p] + shift[p], -1.0), 1.0)
        row = weights[p]
        for i in range(out.shape[0]):
            out[i] += s * row[i]
