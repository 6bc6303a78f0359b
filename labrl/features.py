"""The readout's features of a node vector: x = (v - c) * s, then a constant 1 if ``bias``.

Eq. (3) with features reads ``Q(s_n, a) = w_a . x(v_n)``, weights (A, N + bias).
:class:`NodeFeatures` () is the paper's readout, x = v. The compiled update
(:mod:`labrl.update_kernel`) computes the same x from the stored node vectors
with :func:`apply_features`; :meth:`NodeFeatures.transform` calls that same
function, so acting and learning see bit-identical float32 features.

Shapes and dtypes:

==========  ===========  ======================================
 v           (N,)         float32 node states
 center c    (N,)         float32, or None (no centering)
 scale s     (N,)         float32, or None (no scaling)
 x           (N + bias,)  float32 features
==========  ===========  ======================================

>>> import numpy as np
>>> f = NodeFeatures(center=np.full(3, 0.5, np.float32), bias=True)
>>> f.transform(np.array([1.0, 0.5, 0.0], np.float32)).tolist()
[0.5, 0.0, -0.5, 1.0]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit


@njit(cache=True, fastmath=False, nogil=True)
def apply_features(
    v: np.ndarray, center: np.ndarray, scale: np.ndarray, bias: bool, out: np.ndarray
) -> None:
    """out[:N] = (v - center) * scale in float32, out[N] = 1 if ``bias``.

    Strict IEEE arithmetic (no fastmath), one rounding per operation, so the
    result is the same wherever it is inlined. ``center`` 0 and ``scale`` 1
    leave v unchanged bit for bit.
    """
    n = v.shape[0]
    for i in range(n):
        out[i] = (v[i] - center[i]) * scale[i]
    if bias:
        out[n] = np.float32(1.0)


@dataclass(frozen=True, eq=False)
class NodeFeatures:
    """The feature map of the readout (module docstring).

    Args:
        center: c, subtracted from every node vector, (N,) float32; None: 0.
        scale: s, multiplied after centering, (N,) float32; None: 1.
        bias: append a constant 1, so each action has an offset weight w_a0.
    """

    center: np.ndarray | None = None
    scale: np.ndarray | None = None
    bias: bool = False

    def __post_init__(self) -> None:
        for name in ("center", "scale"):
            a = getattr(self, name)
            if a is not None:
                a = np.ascontiguousarray(a, dtype=np.float32)
                if a.ndim != 1:
                    raise ValueError(f"NodeFeatures.{name} must be one-dimensional, got {a.shape}")
                a.setflags(write=False)
                object.__setattr__(self, name, a)
        if (
            self.center is not None
            and self.scale is not None
            and self.center.shape != self.scale.shape
        ):
            raise ValueError(
                f"NodeFeatures: center {self.center.shape} and scale {self.scale.shape} differ"
            )

    @property
    def is_identity(self) -> bool:
        """True for the paper's readout, x = v."""
        return self.center is None and self.scale is None and not self.bias

    def n_features(self, n_nodes: int) -> int:
        """Length of x for ``n_nodes`` node states: N, plus one with ``bias``."""
        for a in (self.center, self.scale):
            if a is not None and a.shape[0] != n_nodes:
                raise ValueError(f"NodeFeatures: {a.shape[0]} node values, N is {n_nodes}")
        return n_nodes + int(self.bias)

    def kernel_arrays(self, n_nodes: int) -> tuple[np.ndarray, np.ndarray]:
        """(center, scale) as (N,) float32 arrays for the kernel: 0 and 1 where None."""
        self.n_features(n_nodes)
        c = np.zeros(n_nodes, np.float32) if self.center is None else self.center
        s = np.ones(n_nodes, np.float32) if self.scale is None else self.scale
        return c, s

    def transform(self, v: np.ndarray) -> np.ndarray:
        """x(v) for one node vector (N,), float32 (N + bias,): what the kernel computes."""
        v = np.asarray(v, dtype=np.float32)
        if self.is_identity:
            return v
        n = v.shape[0]
        c, s = self.kernel_arrays(n)
        out = np.empty(n + int(self.bias), np.float32)
        apply_features(v, c, s, self.bias, out)
        return out

    def state(self) -> dict[str, Any]:
        """Plain arrays and a bool, for ``labrl.state_file`` (no pickle)."""
        return {"center": self.center, "scale": self.scale, "bias": bool(self.bias)}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> NodeFeatures:
        """The features that :meth:`state` returned."""
        return cls(state.get("center"), state.get("scale"), bool(state.get("bias", False)))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, NodeFeatures):
            return NotImplemented

        def same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
            return (a is None and b is None) or (
                a is not None and b is not None and np.array_equal(a, b)
            )

        return (
            self.bias == other.bias
            and same(self.center, other.center)
            and same(self.scale, other.scale)
        )

    __hash__ = None  # type: ignore[assignment]
