"""awg-osc's node states as the scope gave them: sums of ADC codes, on a grid exact in float32.

A node state is the mean of ``count`` scope samples of one node slot,
normalised by the calibration (``(volts - dark) / peak``,
:meth:`drivers.awg_osc.AwgOscBackend.nodes_from_record`). With ``CURVe?``'s
scaling, volts = (code - YOFf) YMUlt + YZEro, it is affine in the sum S of the
node's codes: v = A S + B, with A = YMUlt / (count peak). So every node state
is one of count (c_max - c_min) + 1 values, q = S - count c_min the code, and
the replay memory can keep q (uint16) and the map instead of float32
(:mod:`labrl.replay`), decoding with one multiply-add, if that multiply-add is
exact in float32 however it is evaluated.

:func:`node_grid` makes it exact: v(q) = (q + k) step, with A rounded to the
most significant bits that keep every (q + k) step exact in float32 (at least
:data:`MIN_STEP_BITS`: a gain within 2^-9 = 0.2 % of the calibrated one; 10
bits for 8-bit codes summed over 16 samples, 0.05 %) and the offset rounded to
a whole number k of steps (within half a step, about 1e-4 of the cos^2 range).
Both are far inside what a calibration of peak and dark pins down. Where no
such grid exists (2-byte codes: too many values), node states stay float32.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Fewest significant bits of the rounded gain A (2^-(bits+1) relative error at most).
MIN_STEP_BITS = 8
#: Most codes a node state may take: labrl stores at most uint16 codes.
MAX_LEVELS = 65536


@dataclass(frozen=True)
class NodeGrid:
    """Node states v(q) = (q + k) step for codes q = S - count c_min, 0 <= q < levels.

    Attributes:
        count: scope samples averaged per node (the node slot minus its guards).
        code_min: the smallest ADC code, c_min.
        ymult, yoff, yzero: the ``WFMOutpre`` scaling the grid was made for.
        step: the rounded gain A, normalised units per code sum.
        k: the offset in steps: v(0) = k step.
        levels: number of codes, count (c_max - c_min) + 1.
    """

    count: int
    code_min: int
    ymult: float
    yoff: float
    yzero: float
    step: float
    k: int
    levels: int

    def node_levels(self) -> np.ndarray:
        """Every value a node state can take, ascending float32 (``node_levels``)."""
        return ((np.arange(self.levels) + self.k) * self.step).astype(np.float32)

    def codes(self, mean_volts: np.ndarray) -> np.ndarray:
        """The code q of each node from its mean of ``count`` samples in volts (int64).

        The sum of codes is recovered from the volts it was scaled to; float64's
        error there is some 1e-12 codes, so rounding gives the integer back.
        """
        sums = ((np.asarray(mean_volts) - self.yzero) / self.ymult + self.yoff) * self.count
        return np.rint(sums).astype(np.int64) - self.count * self.code_min

    def values(self, mean_volts: np.ndarray) -> np.ndarray:
        """Node states (float32) of nodes whose samples average ``mean_volts``."""
        return self._values(self.codes(mean_volts))

    def values_of_sums(self, sums: np.ndarray) -> np.ndarray:
        """Node states (float32) of nodes whose ``count`` ADC codes sum to ``sums``: the
        values :meth:`values` gives for their mean in volts."""
        return self._values(np.asarray(sums, dtype=np.int64) - self.count * self.code_min)

    def _values(self, q: np.ndarray) -> np.ndarray:
        q = np.clip(q, 0, self.levels - 1)
        return ((q + self.k) * self.step).astype(np.float32)


def node_grid(
    count: int,
    byte_width: int,
    signed: bool,
    ymult: float,
    yoff: float,
    yzero: float,
    dark_volts: float,
    peak_volts: float,
) -> NodeGrid | None:
    """The exact grid of node states averaged over ``count`` samples, or None if there is none.

    ``byte_width``/``signed``: the ``CURVe?`` code format (WFMOutpre:BYT_Nr, the
    encoding); ``ymult``, ``yoff``, ``yzero``: WFMOutpre:YMUlt/YOFf/YZEro;
    ``dark_volts``/``peak_volts``: the calibration's normalisation.
    """
    if count < 1 or ymult <= 0 or peak_volts <= 0:
        return None
    code_min = -(1 << (8 * byte_width - 1)) if signed else 0
    levels = count * ((1 << (8 * byte_width)) - 1) + 1
    if levels > MAX_LEVELS:
        return None
    gain = ymult / (count * peak_volts)
    first = ((code_min - yoff) * ymult + yzero - dark_volts) / peak_volts  # v at q = 0
    widest = max(abs(first), abs(first + gain * (levels - 1))) / gain + levels  # |q + k|, q
    bits = 24 - (int(widest) + 2).bit_length()
    while bits >= MIN_STEP_BITS:
        mantissa, exponent = math.frexp(gain)
        step = math.ldexp(round(mantissa * 2**bits), exponent - bits)
        k = round(first / step)
        # q step, k step and their sum all exact: one multiply-add, fused or not, is exact
        if max(abs(k), abs(k + levels - 1), levels - 1) < 2 ** (24 - bits):
            return NodeGrid(count, code_min, ymult, yoff, yzero, step, k, levels)
        bits -= 1
    return None
