"""The optical bench between the emulated AWG and scope, wired as in the experiment.

AWG channel 1 analog out -> amplifier -> MZM -> photodetector -> scope CH1;
AWG channel 1 marker 1 (1.0 V high, 0 V low) -> scope CH2. The physics is
:class:`sim_backend.optics.OpticalChain`: the AWG's zero-order-hold samples
(at its sample rate and amplitude) drive the MZM through the amplifier gain,
the detected power goes through the detector's first-order low-pass, which is
evaluated exactly at the scope's sample instants (any rate, any sub-sample
shift), then the detector noise is added per scope sample.

Time origin: the first AWG sample of a play is output at t = 0. The scope
triggers on its edge source; the CH1 signal reaches the scope
``cable_delay_ns`` after the marker, and every trigger carries a Gaussian
jitter of ``trigger_jitter_ps`` rms (the record's time base moves with it).
Between plays the analog output rests at its offset voltage and the markers
are low, so a marker that is high at sample 0 gives a rising edge at t = 0.

Wiring faults (:class:`~.faults.BenchFaults`): ``no_trigger`` leaves marker 1
unconnected (CH2 sees 0 V), ``swapped_channels`` puts the detector on CH2 and
the marker on CH1.

Noise: :meth:`OpticalBench.reseed` restarts the generator from the seed (the
scope calls it when a session opens with no other open, so two runs against
one emulator draw the same noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_backend.optics import (
    OpticalChain,
    first_order_lowpass,
    lowpass_coefficient,
    zoh_lowpass_at,
)


@dataclass(frozen=True)
class Play:
    """One waveform play of AWG channel 1, as the bench sees it.

    Attributes:
        volts: analog output per AWG sample, V (amplitude and offset applied).
        marker1: marker 1 per sample (True = high).
        sample_rate_hz: AWG sample rate, Hz.
        idle_volts: analog output before and after the play, V.
        periodic: True for continuous play (the waveform repeats forever).
    """

    volts: np.ndarray
    marker1: np.ndarray
    sample_rate_hz: float
    idle_volts: float = 0.0
    periodic: bool = False


class OpticalBench:
    """Couples the instruments: plays from the AWG become signals at the scope inputs."""

    def __init__(
        self,
        chain: OpticalChain,
        cable_delay_ns: float = 12.0,
        trigger_jitter_ps: float = 20.0,
        marker_high_v: float = 1.0,
        scope_noise_v: float = 0.5e-3,
        seed: int | None = 0,
        marker_wired: bool = True,
        swapped_channels: bool = False,
    ):
        self.chain = chain
        self.cable_delay_s = cable_delay_ns * 1e-9
        self.trigger_jitter_s = trigger_jitter_ps * 1e-12
        self.marker_high_v = marker_high_v
        self.scope_noise_v = scope_noise_v
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.marker_wired = marker_wired
        self.swapped_channels = swapped_channels
        self.scope = None  # set by the emulator; must have on_play(play) / on_continuous()
        self.continuous: Play | None = None

    def reseed(self) -> None:
        """Restart the noise and jitter generator from the seed (fresh entropy if None)."""
        self.rng = np.random.default_rng(self.seed)

    def _source(self, channel: int) -> int:
        """What reaches scope input ``channel``: 1 the detector, 2 marker 1, 0 nothing."""
        if self.swapped_channels and channel in (1, 2):
            channel = 3 - channel
        if channel == 2 and not self.marker_wired:
            return 0
        return channel if channel in (1, 2) else 0

    # -- events from the AWG -------------------------------------------------
    def play(self, play: Play) -> None:
        """A triggered play has started now."""
        if self.scope is not None:
            self.scope.on_play(play)

    def set_continuous(self, play: Play | None) -> None:
        """The AWG started (or stopped, None) playing continuously."""
        self.continuous = play
        if self.scope is not None and play is not None:
            self.scope.on_continuous()

    # -- signals -------------------------------------------------------------
    def detector_volts(self, play: Play, times_s: np.ndarray) -> np.ndarray:
        """Noise-free detector output at the MZM output times ``times_s`` (play time), V."""
        levels = self.chain.detector_levels(play.volts)
        idle = float(self.chain.detector_levels(np.asarray(play.idle_volts)))
        return zoh_lowpass_at(
            levels,
            1.0 / play.sample_rate_hz,
            self.chain.detector_bandwidth_hz,
            times_s,
            idle,
            periodic=play.periodic,
        )

    def detector_volts_uniform(self, play: Play, t0_s: float, dt_s: float, n: int) -> np.ndarray:
        """:meth:`detector_volts` at ``t0_s + k dt_s``, k < n: the same values, computed faster.

        When the AWG's sample period is a whole number R of ``dt_s`` (2 for
        25 GS/s into 50 GS/s), every R-th scope sample has the same offset
        within its AWG sample, so each of the R phases is one slice of the
        filter's states times one exponential (no per-sample index or exp).
        Otherwise, or for a periodic play, it is :meth:`detector_volts`.
        """
        step = 1.0 / play.sample_rate_hz
        ratio = step / dt_s
        r = int(round(ratio))
        if play.periodic or r < 1 or abs(ratio - r) > 1e-9:
            return self.detector_volts(play, t0_s + np.arange(n) * dt_s)
        levels = self.chain.detector_levels(play.volts)
        idle = float(self.chain.detector_levels(np.asarray(play.idle_volts)))
        bw = self.chain.detector_bandwidth_hz
        tau = 1.0 / (2 * np.pi * bw)
        ends = first_order_lowpass(levels, step, bw, initial=idle)
        starts = np.concatenate([[idle], ends[:-1]])
        n_awg = levels.shape[0]
        out = np.full(n, idle)
        for phase in range(min(r, n)):
            view = out[phase::r]
            m = view.shape[0]
            t_first = t0_s + phase * dt_s
            u0 = t_first / step
            k0 = int(np.floor(u0))
            decay = float(np.exp(-((u0 - k0) * step) / tau))
            lo, hi = max(0, -k0), min(m, n_awg - k0)  # view indices inside the play
            if hi > lo:
                ks = slice(k0 + lo, k0 + hi)
                view[lo:hi] = levels[ks] + (starts[ks] - levels[ks]) * decay
            if hi < m:  # after the play: the output relaxes to idle
                first_after = max(hi, lo, 0)
                t_after = t_first + np.arange(first_after, m) * step - n_awg * step
                view[first_after:] = idle + (ends[-1] - idle) * np.exp(-t_after / tau)
        return out

    def detector_codes_uniform(
        self,
        play: Play,
        channel: int,
        t0_s: float,
        dt_s: float,
        noise: np.ndarray,
        sigma_v: float,
        gain: float,
        offset: float,
        n: int,
    ) -> np.ndarray | None:
        """ADC codes (int16) of ``rint((volts + sigma noise) gain + offset)`` at ``t0_s + k dt_s``.

        The detector's signal (:meth:`detector_volts_uniform`) with the scope's
        noise and quantisation in one pass (:mod:`.record_kernel`). None when
        ``channel`` does not carry the detector, the play is periodic, or the
        AWG's sample period is not a whole number of ``dt_s``: the caller
        then takes the general path.
        """
        step = 1.0 / play.sample_rate_hz
        ratio = step / dt_s
        r = int(round(ratio))
        if self._source(channel) != 1 or play.periodic or r < 1 or abs(ratio - r) > 1e-9:
            return None
        chain = self.chain
        idle = float(chain.detector_levels(np.asarray(play.idle_volts)))
        bw = chain.detector_bandwidth_hz
        tau = 1.0 / (2 * np.pi * bw)
        t0 = t0_s - self.cable_delay_s
        phases = min(r, n)
        first = np.empty(phases, dtype=np.int64)
        decay = np.empty(phases)
        t_first = np.empty(phases)
        for phase in range(phases):  # as detector_volts_uniform, phase by phase
            t_first[phase] = t0 + phase * dt_s
            u0 = t_first[phase] / step
            k0 = int(np.floor(u0))
            first[phase] = k0
            decay[phase] = float(np.exp(-((u0 - k0) * step) / tau))
        from .record_kernel import detector_codes  # numba: compiled at the emulator's start

        out = np.empty(n, dtype=np.int16)
        detector_codes(
            np.ascontiguousarray(play.volts, dtype=np.float64),
            chain.amplifier_gain,
            np.pi / (2 * chain.v_pi),
            chain.bias_phase_rad,
            chain.peak_volts,
            idle,
            lowpass_coefficient(step, bw),
            r,
            first,
            decay,
            t_first,
            step,
            tau,
            noise,
            sigma_v,
            gain,
            offset,
            out,
        )
        return out

    def channel_volts_uniform(
        self, play: Play, channel: int, t0_s: float, dt_s: float, n: int
    ) -> np.ndarray:
        """:meth:`channel_volts` at ``t0_s + k dt_s``, k < n (the scope's sample instants)."""
        source = self._source(channel)
        if source == 1:
            return self.detector_volts_uniform(play, t0_s - self.cable_delay_s, dt_s, n)
        return self.channel_volts(play, channel, t0_s + np.arange(n) * dt_s)

    def marker_volts(self, play: Play, times_s: np.ndarray) -> np.ndarray:
        """Marker 1 output at ``times_s``, V (ideal edges)."""
        n = play.marker1.shape[0]
        k = np.floor(np.asarray(times_s) * play.sample_rate_hz).astype(np.int64)
        if play.periodic:
            high = play.marker1[np.mod(k, n)]
        else:
            inside = (k >= 0) & (k < n)
            high = np.zeros(k.shape, dtype=bool)
            high[inside] = play.marker1[k[inside]]
        return high * self.marker_high_v

    def channel_volts(self, play: Play, channel: int, times_s: np.ndarray) -> np.ndarray:
        """Noise-free signal at scope input ``channel`` (1-4) at scope times ``times_s``, V."""
        channel = self._source(channel)
        if channel == 1:
            return self.detector_volts(play, times_s - self.cable_delay_s)
        if channel == 2:
            return self.marker_volts(play, times_s)
        return np.zeros_like(np.asarray(times_s, dtype=np.float64))

    def noise_volts(self, channel: int) -> float:
        """Rms noise at a scope input: the detector's plus the scope's own, V."""
        own = self.scope_noise_v
        if self._source(channel) == 1:
            return float(np.hypot(self.chain.noise_v, own))
        return own

    def find_edge(self, play: Play, channel: int, level_v: float, slope: str) -> float | None:
        """Time of the first trigger crossing on ``channel`` (play time, s), or None.

        ``slope`` is ``"RISe"``, ``"FALL"`` or ``"EITHer"``. Only CH1 and CH2
        carry signals; the others never trigger.
        """
        dt = 1.0 / play.sample_rate_hz
        channel = self._source(channel)
        if channel == 2:
            m = play.marker1.astype(bool)
            if not 0.0 < level_v < self.marker_high_v:
                return None
            prev = np.concatenate([[m[-1] if play.periodic else False], m[:-1]])
            rising = np.flatnonzero(m & ~prev)
            falling = np.flatnonzero(~m & prev)
            if not play.periodic and m[-1]:
                falling = np.append(falling, m.shape[0])
            return _first(rising, falling, slope, dt)
        if channel == 1:
            n = play.volts.shape[0]
            t = np.arange(n + 1) * dt + self.cable_delay_s
            v = self.detector_volts(play, t - self.cable_delay_s)
            above = v >= level_v
            up = np.flatnonzero(above[1:] & ~above[:-1]) + 1
            down = np.flatnonzero(~above[1:] & above[:-1]) + 1
            k = _first(up, down, slope, 1.0)
            if k is None:
                return None
            i = int(k)
            v0, v1 = v[i - 1], v[i]
            frac = 0.0 if v1 == v0 else (level_v - v0) / (v1 - v0)
            return float(t[i - 1] + frac * dt)
        return None


def _first(rising: np.ndarray, falling: np.ndarray, slope: str, scale: float) -> float | None:
    if slope == "RISe":
        idx = rising
    elif slope == "FALL":
        idx = falling
    else:
        idx = np.concatenate([rising, falling])
    if idx.size == 0:
        return None
    return float(idx.min()) * scale
