"""A plain float64 numpy version of the compiled Eq. (4) kernels of
:mod:`labrl.update_kernel`, for tests: the same updates sample by sample, in
float64, on decoded node rows (with the defaults: the paper's
``sequential_update``)."""

from __future__ import annotations

import numpy as np


def reference_update(
    weights: np.ndarray,
    v: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    v_next: np.ndarray,
    terminated: np.ndarray,
    index: np.ndarray,
    alpha: float,
    gamma: float,
    target_weights: np.ndarray | None = None,
    center: np.ndarray | None = None,
    scale: np.ndarray | None = None,
    bias: bool = False,
    max_from: str = "live",
    nlms: bool = False,
    nlms_eps: float = 1.0,
) -> np.ndarray:
    """Plain float64 numpy version of :func:`general_update` (for tests), returns new weights."""
    w = weights.astype(np.float64)
    wt = w.copy() if target_weights is None else target_weights.astype(np.float64)
    c = 0.0 if center is None else center.astype(np.float64)
    s = 1.0 if scale is None else scale.astype(np.float64)

    def feat(u: np.ndarray) -> np.ndarray:
        x = (u.astype(np.float64) - c) * s
        return np.append(x, 1.0) if bias else x

    for k in index:
        target = float(reward[k])
        if not terminated[k]:
            xn = feat(v_next[k])
            if max_from == "live":
                m = np.max(w @ xn)
            elif max_from == "target":
                m = np.max(wt @ xn)
            else:
                m = wt[int(np.argmax(w @ xn))] @ xn
            target += gamma * float(m)
        x = feat(v[k])
        a = int(action[k])
        step = alpha / (nlms_eps + x @ x) if nlms else alpha
        w[a] += step * (target - w[a] @ x) * x
    return w
