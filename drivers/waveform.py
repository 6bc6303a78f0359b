"""The ``awg-osc`` waveform: layout in the AWG, location in the scope record, node extraction.

Pure numpy, no instrument: unit-tested on synthetic traces
(tests/test_awg_osc_extraction.py). The layout is described in
:mod:`drivers.awg_osc`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from drivers.awg70002a import marker_bytes
from labrl.errors import InstrumentError

#: Barker-13: a preamble whose autocorrelation has sidelobes of at most 1/13.
BARKER13 = np.array([1, 1, 1, 1, 1, -1, -1, 1, 1, -1, 1, -1, 1], dtype=np.float64)


@dataclass(frozen=True)
class Layout:
    """Where everything sits in the AWG waveform and the scope record.

    Attributes:
        n_nodes: N.
        awg_spn: AWG samples per node interval (10 at 25 GS/s).
        scope_spn: scope samples per node interval (20 at 50 GS/s).
        lead: idle AWG samples before the preamble.
        marker_edge: AWG sample where marker 1 rises.
        length: total AWG samples (padded to the AWG's granularity).
        preamble_level: chip amplitude, AWG units.
    """

    n_nodes: int
    awg_spn: int
    scope_spn: int
    lead: int
    marker_edge: int
    length: int
    preamble_level: float

    @classmethod
    def build(
        cls,
        n_nodes: int,
        awg_spn: int,
        scope_spn: int,
        lead: int = 32,
        preamble_level: float = 0.35,
        min_length: int = 1,
        granularity: int = 1,
    ) -> Layout:
        """Lay out lead, preamble, data and tail; pad to ``min_length`` and ``granularity``."""
        body = lead + (len(BARKER13) + n_nodes) * awg_spn + lead
        length = max(body, min_length)
        length = int(math.ceil(length / granularity) * granularity)
        return cls(n_nodes, awg_spn, scope_spn, lead, lead // 2, length, preamble_level)

    @property
    def preamble_len(self) -> int:
        """Preamble length, AWG samples."""
        return len(BARKER13) * self.awg_spn

    @property
    def data_start(self) -> int:
        """First AWG sample of node 0."""
        return self.lead + self.preamble_len

    @property
    def data_len(self) -> int:
        """AWG samples of the N nodes."""
        return self.n_nodes * self.awg_spn

    @property
    def ratio(self) -> float:
        """Scope samples per AWG sample (2 at 50 / 25 GS/s)."""
        return self.scope_spn / self.awg_spn

    def base_samples(self) -> np.ndarray:
        """The whole waveform with zero data: lead, preamble, zeros, tail (float32)."""
        x = np.zeros(self.length, dtype=np.float32)
        x[self.lead : self.data_start] = np.repeat(BARKER13 * self.preamble_level, self.awg_spn)
        return x

    def markers(self) -> np.ndarray:
        """Marker bytes: marker 1 low, rising at ``marker_edge``, high until the tail."""
        m1 = np.zeros(self.length, dtype=bool)
        m1[self.marker_edge : self.data_start + self.data_len] = True
        return marker_bytes(m1)

    def preamble_template(self, transfer: Any | None = None) -> np.ndarray:
        """Expected scope trace of the preamble and half a node of lead before it, zero mean.

        ``transfer(s)`` maps AWG units to detector volts; None uses the chip
        levels themselves (for a search that must not assume the slope).
        """
        ctx = self.scope_spn // 2
        chips = np.repeat(BARKER13 * self.preamble_level, self.scope_spn)
        s = np.concatenate([np.zeros(ctx), chips])
        t = np.asarray(transfer(s), dtype=np.float64) if transfer is not None else s
        return t - t.mean()

    @property
    def template_offset(self) -> int:
        """Scope samples of lead inside :meth:`preamble_template` before the preamble."""
        return self.scope_spn // 2

    @property
    def data_offset(self) -> int:
        """Scope samples from the preamble's start to node 0."""
        return int(round(self.preamble_len * self.ratio))


def find_preamble(
    record: np.ndarray, template: np.ndarray, offset: int, signed: bool = False
) -> tuple[int, float]:
    """Search the whole record for the preamble; return (start index, normalised score).

    The start index is where the preamble (not the template's lead) begins.
    ``signed=False`` accepts an inverted response (bias on the other slope).
    """
    r = np.asarray(record, dtype=np.float64)
    if r.size < template.size:
        raise InstrumentError(f"record of {r.size} samples is shorter than the preamble")
    c = np.correlate(r - r.mean(), template, mode="valid")
    k = int(np.argmax(c if signed else np.abs(c)))
    win = r[k : k + template.size]
    norm = float(np.linalg.norm(template) * np.linalg.norm(win - win.mean())) or 1.0
    return k + offset, float(c[k] / norm)


def refine_start(
    record: np.ndarray, template: np.ndarray, offset: int, expected: int, window: int
) -> int:
    """Preamble start near ``expected`` (+-``window`` samples) by correlation with ``template``.

    The template has zero mean, so a window's own mean needs no removal.
    """
    lo = expected - offset - window
    hi = expected - offset + window + template.size
    if lo < 0 or hi > record.size:
        raise InstrumentError(
            f"preamble expected at sample {expected} +- {window} lies outside the "
            f"{record.size}-sample record; recalibrate (labrl calibrate) or raise max_delay_ns"
        )
    if window == 0:
        return expected
    scores = sliding_window_view(record[lo:hi], template.size) @ template
    return lo + int(np.argmax(scores)) + offset


def extract_nodes(record: np.ndarray, start: int, n_nodes: int, spn: int, guard: int) -> np.ndarray:
    """Mean of each node's central ``spn - 2 guard`` scope samples, from index ``start``.

    Returns ``(n_nodes,)`` float64 volts.
    """
    stop = start + n_nodes * spn
    if start < 0 or stop > record.size:
        raise InstrumentError(
            f"nodes span samples {start} to {stop} but the record has {record.size}; "
            "raise scope.record_length or recalibrate"
        )
    block = record[start:stop].reshape(n_nodes, spn)
    return block[:, guard : spn - guard].mean(axis=1)


def guard_samples(guard_fraction: float, spn: int) -> int:
    """Scope samples skipped at each end of a node (at least one kept)."""
    return min(int(round(guard_fraction * spn)), (spn - 1) // 2)
