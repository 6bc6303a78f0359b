"""The ``awg-osc`` waveform: layout in the AWG, location in the scope record, node extraction.

Pure numpy, no instrument: unit-tested on synthetic traces
(tests/test_awg_osc_extraction.py). The layout is described in
:mod:`drivers.awg_osc`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from drivers.awg70002a import marker_bytes
from labrl.errors import InstrumentError

#: Barker-13: a preamble whose autocorrelation has sidelobes of at most 1/13.
BARKER13 = np.array([1, 1, 1, 1, 1, -1, -1, 1, 1, -1, 1, -1, 1], dtype=np.float64)


@dataclass(frozen=True)
class Layout:
    """Where everything sits in the AWG waveform and the scope record.

    Time-multiplexed inputs: ``segments`` inputs of N nodes each follow the
    preamble, one after another, ``guard_nodes`` node intervals of zero
    apart (so the detector settles between them)::

        | lead | preamble | seg 0 | guard | seg 1 | ... | seg B-1 | tail |

    Attributes:
        n_nodes: N.
        awg_spn: AWG samples per node interval (10 at 25 GS/s).
        scope_spn: scope samples per node interval (20 at 50 GS/s).
        lead: idle AWG samples before the preamble.
        marker_edge: AWG sample where marker 1 rises.
        length: total AWG samples (padded to the AWG's granularity).
        preamble_level: chip amplitude, AWG units.
        segments: input segments B the waveform holds.
        guard_nodes: node intervals of zero between consecutive segments.
    """

    n_nodes: int
    awg_spn: int
    scope_spn: int
    lead: int
    marker_edge: int
    length: int
    preamble_level: float
    segments: int = 1
    guard_nodes: int = 0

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
        segments: int = 1,
        guard_nodes: int = 0,
    ) -> Layout:
        """Lay out lead, preamble, B segments and tail; pad to ``min_length``, ``granularity``."""
        if segments < 1 or guard_nodes < 0:
            raise ValueError(f"segments {segments} must be >= 1 and guard_nodes {guard_nodes} >= 0")
        length = cls.length_for(n_nodes, awg_spn, lead, segments, guard_nodes)
        length = max(length, min_length)
        length = int(math.ceil(length / granularity) * granularity)
        return cls(
            n_nodes,
            awg_spn,
            scope_spn,
            lead,
            lead // 2,
            length,
            preamble_level,
            segments,
            guard_nodes,
        )

    @staticmethod
    def length_for(n_nodes: int, awg_spn: int, lead: int, segments: int, guard_nodes: int) -> int:
        """AWG samples of lead, preamble, ``segments`` segments with their guards, and tail."""
        nodes = len(BARKER13) + segments * n_nodes + (segments - 1) * guard_nodes
        return lead + nodes * awg_spn + lead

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
        """AWG samples of the N nodes of one segment."""
        return self.n_nodes * self.awg_spn

    @property
    def stride(self) -> int:
        """AWG samples from one segment's first node to the next one's."""
        return (self.n_nodes + self.guard_nodes) * self.awg_spn

    def batch_len(self, k: int) -> int:
        """AWG samples from segment 0's start to segment ``k - 1``'s end (guards included)."""
        return (k - 1) * self.stride + self.data_len

    @property
    def scope_stride(self) -> int:
        """Scope samples from one segment's first node to the next one's."""
        return (self.n_nodes + self.guard_nodes) * self.scope_spn

    def segment_offset(self, i: int) -> int:
        """Scope samples from the preamble's start to node 0 of segment ``i``."""
        return self.data_offset + i * self.scope_stride

    def batch_samples(self, segments: np.ndarray) -> np.ndarray:
        """Segments ``(k, data_len)`` in AWG units laid out with zero guards (float32)."""
        seg = np.asarray(segments, dtype=np.float32)
        k = seg.shape[0]
        out = np.zeros((k, self.stride), dtype=np.float32)
        out[:, : self.data_len] = seg
        return out.reshape(-1)[: self.batch_len(k)]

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
        m1[self.marker_edge : self.data_start + self.batch_len(self.segments)] = True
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


def search_span(template: np.ndarray, offset: int, expected: int, window: int) -> tuple[int, int]:
    """The record samples [lo, hi) :func:`refine_start` reads for a preamble near ``expected``."""
    lo = expected - offset - window
    return lo, expected - offset + window + template.size


def refine_start(
    record: np.ndarray, template: np.ndarray, offset: int, expected: int, window: int
) -> int:
    """Preamble start near ``expected`` (+-``window`` samples) by correlation with ``template``.

    The template has zero mean, so a window's own mean needs no removal.
    """
    lo, hi = search_span(template, offset, expected, window)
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


def extract_segments(
    record: np.ndarray, start: int, stride: int, segments: int, n_nodes: int, spn: int, guard: int
) -> np.ndarray:
    """:func:`extract_nodes` of ``segments`` segments ``stride`` scope samples apart, at once.

    Segment i's nodes start at ``start + i stride``. Returns ``(segments, n_nodes)``
    float64 volts, each value the same mean as :func:`extract_nodes` gives.
    """
    block = _segment_block(record, start, stride, segments, n_nodes, spn)
    return block[:, :, guard : spn - guard].mean(axis=2)


def segment_code_sums(
    codes: np.ndarray, start: int, stride: int, segments: int, n_nodes: int, spn: int, guard: int
) -> np.ndarray:
    """The sum of each node's central ``spn - 2 guard`` ADC codes, laid out as
    :func:`extract_segments` reads them: ``(segments, n_nodes)`` int64, exact."""
    block = _segment_block(codes, start, stride, segments, n_nodes, spn)
    if codes.dtype.kind not in "iu":
        raise TypeError(f"segment_code_sums: integer ADC codes expected, got {codes.dtype}")
    if spn << (8 * codes.itemsize) > 1 << 24:  # sums could pass 2^24: exact in int64 only
        return block[:, :, guard : spn - guard].sum(axis=2, dtype=np.int64)
    # codes times a 0/1 mask of the central samples: whole numbers below 2^24 add up
    # exactly in float32 in any order, and the product is one BLAS call
    mask = np.zeros(spn, dtype=np.float32)
    mask[guard : spn - guard] = 1.0
    return np.rint(block.astype(np.float32) @ mask).astype(np.int64)


def _segment_block(
    record: np.ndarray, start: int, stride: int, segments: int, n_nodes: int, spn: int
) -> np.ndarray:
    """``record``'s segments as a read-only (segments, n_nodes, spn) view; raises if they run
    past its end."""
    span = n_nodes * spn
    stop = start + (segments - 1) * stride + span
    if start < 0 or stop > record.size or stride < span:
        raise InstrumentError(
            f"{segments} segments of nodes span samples {start} to {stop} but the record has "
            f"{record.size}; raise scope.record_length or recalibrate"
        )
    r = np.ascontiguousarray(record)
    return np.lib.stride_tricks.as_strided(
        r[start:],
        shape=(segments, n_nodes, spn),
        strides=(stride * r.itemsize, spn * r.itemsize, r.itemsize),
        writeable=False,
    )


def settle_time(
    response: np.ndarray,
    final: float,
    tolerance: float,
    window: int,
) -> int | None:
    """Samples after a step until ``response`` has settled within ``tolerance`` of ``final``.

    ``response`` starts at the step; it is smoothed with a running mean of
    ``window`` samples (one node's average, as node extraction sees it). The
    settled point is the first window start from which the smoothed response
    stays within ``tolerance`` for two windows, provided nothing later
    leaves twice the tolerance (a ringing or slowly creeping tail is not
    settled; a lone noise excursion does not postpone it). None when it does
    not settle so within ``response``.
    """
    r = np.asarray(response, dtype=np.float64)
    hold = 2 * window
    if r.size < window + hold:
        return None
    dev = np.abs(np.convolve(r - final, np.ones(window) / window, mode="valid"))
    inside = dev <= tolerance
    run = np.convolve(inside.astype(np.int64), np.ones(hold, dtype=np.int64), mode="valid")
    starts = np.flatnonzero(run == hold)
    if starts.size == 0:
        return None
    k = int(starts[0])
    if dev[k:].max() > 2 * tolerance:
        return None
    return k


class StepResponse(NamedTuple):
    """The detector's measured settling after a full-scale step (``measure_step_response``).

    Attributes:
        settle_ns: time after an edge until a node's average is settled, ns.
        guard_nodes: node intervals of zero that time needs between segments.
        node_noise: rms noise of one node state (fraction of peak transmission).
        step_fraction: mean step height measured (fraction of peak transmission).
        edges: edges averaged.
    """

    settle_ns: float
    guard_nodes: int
    node_noise: float
    step_fraction: float
    edges: int


def analyse_steps(
    records: np.ndarray,
    half: int,
    spn: int,
    window: int,
    full_scale_v: float,
    noise_fraction: float,
    plateau_nodes: int = 4,
    resolution_v: float = 0.0,
) -> tuple[int, float, float] | None:
    """Settling of a square wave's edges: (settle samples, node noise V, step V), or None.

    ``records`` ``(R, 2 P half)`` are R aligned captures of P periods, each
    level held ``half`` scope samples. Each level's plateau is the mean of
    its last ``plateau_nodes`` nodes; the node noise is the rms spread of
    those nodes' means (``window`` central samples) across the captures.
    The response after every edge is normalised to its step (1 at the edge,
    0 when settled) and averaged over edges and captures; it is settled
    (:func:`settle_time`) where it stays within ``noise_fraction`` x noise /
    ``full_scale_v``, so that a full-scale step leaks less than that much
    noise (but no finer than ``resolution_v``, half the ADC's step: without
    noise the quantisation is the limit). None when no step is seen or it
    does not settle before the plateau.
    """
    r = np.asarray(records, dtype=np.float64)
    n_rec, length = r.shape
    levels = length // half
    if n_rec < 2 or levels < 2:
        raise ValueError("analyse_steps: need >= 2 captures of >= 2 levels")
    blocks = r[:, : levels * half].reshape(n_rec, levels, half)
    edge = (spn - window) // 2
    tail = blocks[:, :, half - plateau_nodes * spn :].reshape(n_rec, levels, plateau_nodes, spn)
    node_means = tail[..., edge : edge + window].mean(axis=-1)  # (R, levels, plateau)
    noise_v = float(
        np.sqrt(
            np.sum((node_means - node_means.mean(axis=0)) ** 2)
            / ((n_rec - 1) * levels * plateau_nodes)
        )
    )
    plateau = node_means.mean(axis=(0, 2))  # (levels,)
    steps = plateau[:-1] - plateau[1:]
    if np.min(np.abs(steps)) < 0.2 * full_scale_v:
        return None
    after = blocks.mean(axis=0)[1:]  # (levels - 1, half): the response after each edge
    e = ((after - plateau[1:, None]) / steps[:, None]).mean(axis=0)
    tolerance = max(noise_fraction * noise_v, resolution_v) / full_scale_v
    settled = settle_time(e[: half - plateau_nodes * spn], 0.0, tolerance, window)
    if settled is None:
        return None
    return settled, noise_v, float(np.mean(np.abs(steps)))


def guard_samples(guard_fraction: float, spn: int) -> int:
    """Scope samples skipped at each end of a node (at least one kept)."""
    return min(int(round(guard_fraction * spn)), (spn - 1) // 2)
