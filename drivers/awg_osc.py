"""``awg-osc``: the paper's experiment (Fig. 2b) on a Tektronix AWG70002A and DPO72304SX.

Every step the masked input u of Eq. (1) is held for one node interval per
node, Eq. (2), played by the AWG through the amplifier into the MZM, detected,
captured by the scope and reduced to N node states.

Input scaling (u in the model's units, where the MZM phase is (pi/4) u;
see :mod:`labrl.backend`). An AWG sample s in [-1, 1] puts s * Vpp / 2 on the AWG's output
(Vpp: the channel amplitude), G s Vpp / 2 after an amplifier of voltage gain
G = 10^(gain_dB / 20), and the MZM phase pi V / (2 V_pi) =
pi G Vpp s / (4 V_pi). Asking for the phase (pi/4) u gives::

    s = u * V_pi / (G * Vpp)

With the experiment's V_pi 4 V, 30 dB (x31.6) and 0.30 Vpp, s = 0.42 u, so
|u| > 2.37 is beyond the AWG's range: such samples are clipped to +-1 and
counted (``episode_stats()["clipped_samples"]``). V_pi comes from the
calibration file (``labrl calibrate``) when one is given, else from the
nominal ``v_pi_v``; G is the nominal ``amplifier_gain_db`` (only V_pi / G is
observable, so the calibration folds the gain's error into V_pi).

Waveform layout, in AWG samples (theta = 0.4 ns is 10 samples at 25 GS/s)::

    | lead (0) | Barker-13 preamble, one chip per node | N nodes of u | tail (0) |
      marker 1 rises at sample 16 and stays high to the tail (scope trigger)

The AWG's waveform is created once; each step overwrites only the N-node
data region (``WLISt:WAVeform:DATA "labrl_u",<start>,<n>,#...``).

Locating the response. The optical signal lags the marker by the cable and
device delays, and the trigger jitters. The calibration stores where the
preamble starts in the scope record; each step refines that by correlating
the captured preamble with its expected shape within +-``search_window``
scope samples. Without a stored delay, ``open()`` measures it once over the
whole record (zero data, so only the preamble correlates).

Node states. Each node spans 20 scope samples (50 GS/s); the first and last
``guard_fraction`` of them are skipped (detector edges, jitter) and the rest
averaged, then normalised to the fraction of the MZM's peak transmission,
``(volts - dark) / peak`` (cos^2 in [0, 1] plus noise, the scale of
:mod:`labrl.backend`), with
``peak``/``dark`` from the calibration or the nominal ``peak_volts``/``dark_volts``.
That map is applied to the sum of the node's scope codes on a grid exact in
float32 (:mod:`drivers.node_grid`, within half a grid step and 0.2 % of it),
so the replay memory keeps each node state as a uint16 code (``node_levels``).

Limits. The settings (:mod:`drivers.awg_osc_settings`) refuse what the
instruments would; ``open()`` checks the amplitude again before anything is sent.

Traces. With ``trace_every: N`` every N-th one-trial step's scope record,
where the preamble and each node's averaged samples lie in it, and the node
states go to ``traces/`` in the run directory (:mod:`labrl.traces`).

Many trials per round trip. :meth:`AwgOscBackend.respond_batch` plays B
inputs as consecutive segments of one waveform, a guard of zero between
them long enough for the detector to settle (measured, see
:meth:`AwgOscBackend.measure_step_response`), with one upload, one trigger
and one capture (docs/instrument_timing.md). B is limited by
``max_trials``, the AWG's longest waveform and the scope's longest record,
checked before anything is played.

Faults. A timeout or a lost connection during a step is retried up to
``retries`` times (close, reconnect, reconfigure, repeat the step); then
:class:`labrl.errors.InstrumentError`. An error either instrument reports
raises at once with its message text. ``close()`` runs the AWG's safe
shutdown (:meth:`drivers.awg70002a.AWG70002A.safe_shutdown`: output OFF is
the first message, on a fresh session if need be, then stop and a read-back
within ``awg.off_verify_timeout_s``) and raises
:class:`~drivers.awg70002a.OutputNotVerified` when the read-back fails; it
is safe to call twice.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
from pydantic import (
    BaseModel,
)

from drivers.awg70002a import AMPLITUDE_VPP, AWG70002A
from drivers.awg_osc_settings import AwgOscSettings, step_half_period
from drivers.calibration import QUADRATURE_RAD, Calibration, bias_drift_rad
from drivers.dpo72304sx import DPO72304SX, WaveformPreamble, codes_to_volts
from drivers.node_grid import NodeGrid, node_grid
from drivers.scpi import ConnectionLost, InstrumentTimeout, ScpiError
from drivers.waveform import (
    Layout,
    StepResponse,
    analyse_steps,
    extract_segments,
    find_preamble,
    guard_samples,
    refine_start,
    search_span,
    segment_code_sums,
)
from labrl.backend import ReservoirBackend
from labrl.errors import InputError, InstrumentError, SafetyError
from labrl.signals import signals_held
from labrl.traces import write_trace

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------
# The backend
# ---------------------------------------------------------------------------
_TIMING_KEYS = (
    "upload_ms",
    "arm_ms",
    "trigger_ms",
    "capture_ms",
    "fetch_ms",
    "extract_ms",
    "step_ms",
)


class _PendingBatch:
    """A round trip :meth:`AwgOscBackend.start_batch` began, for ``finish_batch``."""

    def __init__(self, shape: tuple[int, ...], rows: np.ndarray):
        self.shape, self.rows = shape, rows
        self.data = np.zeros(0, np.float32)
        self.clipped = 0
        self.inputs = np.zeros((0, shape[1]))
        self.times: dict[str, float] = {}
        self.failure: Exception | None = None  # a timeout or lost link, retried when finished
        self.busy_s = 0.0  # the backend's own time in start_batch


class AwgOscBackend(ReservoirBackend):
    """The reservoir as the instruments see it: AWG70002A -> amplifier -> MZM -> PD -> DPO72304SX.

    Shapes and units:
        ``respond(u)``: u ``(N,)`` float in model units (MZM phase (pi/4) u);
        returns ``(N,)`` float64, fraction of peak transmission (about 0-1).

    Not deterministic: measurement noise and trigger jitter differ every step.
    """

    name: ClassVar[str] = "awg-osc"
    Settings: ClassVar[type[BaseModel]] = AwgOscSettings
    deterministic: ClassVar[bool] = False
    #: Trials per round trip: up to ``backend.awg_osc.max_trials`` and the instruments' limits.
    max_trials: ClassVar[int | None] = None

    def __init__(
        self,
        recipe: Any,
        settings: AwgOscSettings,
        rng: np.random.Generator | Sequence[np.random.Generator],
    ):
        super().__init__(recipe, settings, rng)
        s: AwgOscSettings = settings
        if self.n_trials > s.max_trials:
            raise InputError(
                f"awg-osc: {self.n_trials} trials in lockstep exceed backend.awg_osc.max_trials "
                f"{s.max_trials} (trials per round trip); nothing was sent to the instruments"
            )
        self.max_vpp = float(recipe.safety.max_awg_vpp)
        theta_s = recipe.reservoir.node_interval_ns * 1e-9
        self.awg_spn = int(round(theta_s * s.awg.sample_rate_hz))
        self.scope_spn = int(round(theta_s * s.scope.sample_rate_hz))
        self.guard = guard_samples(s.guard_fraction, self.scope_spn)
        self.calibration: Calibration | None = (
            Calibration.load(s.calibration_file) if s.calibration_file else None
        )
        self.awg: AWG70002A | None = None
        self.scope: DPO72304SX | None = None
        self.layout: Layout | None = None
        self.delay_samples: int | None = None
        self.record_length: int = 0
        self._opened = False
        self._closed = False
        self._buf = np.zeros(self.n_nodes * self.awg_spn, dtype=np.float32)
        self._batch_buf: np.ndarray | None = None  # encode_batch's (segments, stride) samples
        self._grid: NodeGrid | None = None  # node_grid(), for the scaling of _grid_key
        self._grid_key: tuple | None = None
        self._template = np.zeros(0)
        #: Input segments the waveform holds (B of the last layout).
        self.capacity = 1
        #: Node intervals of zero between segments (set when capacity > 1).
        self.guard_nodes = 0
        self.step_response: StepResponse | None = None
        #: AWG waveform length limits read at open: LMINimum, LMAXimum, GRANularity.
        self.awg_length_limits: tuple[int, int, int] | None = None
        self._reset_stats()
        # the last step's record as CURVe? gave it, and the scaling it came with
        self._last_codes: tuple[np.ndarray, WaveformPreamble] | None = None
        self.last_start: int | None = None
        # Step and episode counts of the run, for traces/ (kept in get_state for --resume).
        self._run_steps = 0
        self._run_episodes = 0
        self._episode_step = 0
        #: Warn at open() when running on nominal values (calibrate turns it off).
        self.warn_nominal = True

    # -- conversion --------------------------------------------------------
    @property
    def v_pi_v(self) -> float:
        """MZM half-wave voltage used, V (calibrated or nominal)."""
        return self.calibration.v_pi_v if self.calibration else self.settings.v_pi_v

    @property
    def amplifier_gain_db(self) -> float:
        """Amplifier gain used, dB (as assumed by the calibration, or nominal)."""
        if self.calibration:
            return self.calibration.amplifier_gain_db
        return self.settings.amplifier_gain_db

    @property
    def samples_per_u(self) -> float:
        """AWG sample per unit of u: ``V_pi / (G Vpp)`` (module docstring)."""
        gain = 10 ** (self.amplifier_gain_db / 20)
        return self.v_pi_v / (gain * self.settings.amplitude_vpp)

    @property
    def peak_volts(self) -> float:
        """Detector volts at full transmission above dark, V."""
        return self.calibration.peak_volts if self.calibration else self.settings.peak_volts

    @property
    def dark_volts(self) -> float:
        """Detector volts at zero transmission, V."""
        return self.calibration.dark_volts if self.calibration else self.settings.dark_volts

    @property
    def bias_phase_rad(self) -> float:
        """MZM phase at zero drive (calibrated, else quadrature -pi/4)."""
        return self.calibration.bias_phase_rad if self.calibration else QUADRATURE_RAD

    def transfer(self, s: np.ndarray) -> np.ndarray:
        """Expected detector volts for AWG units ``s`` (cos^2 with the calibration)."""
        k = math.pi / 4 / self.samples_per_u  # phase per AWG unit
        return (
            self.dark_volts + self.peak_volts * np.cos(k * np.asarray(s) + self.bias_phase_rad) ** 2
        )

    # -- safety -------------------------------------------------------------
    def check_safety(self) -> None:
        """Refuse an amplitude outside 0.25-0.5 Vpp or above safety.max_awg_vpp (nothing sent)."""
        vpp = self.settings.amplitude_vpp
        if not (AMPLITUDE_VPP[0] <= vpp <= AMPLITUDE_VPP[1]) or vpp > self.max_vpp:
            raise SafetyError(
                f"backend.awg_osc.amplitude_vpp {vpp:g} Vpp refused: allowed "
                f"{AMPLITUDE_VPP[0]} to {min(self.max_vpp, AMPLITUDE_VPP[1]):g} Vpp "
                f"(safety.max_awg_vpp {self.max_vpp:g}; AWG70002A {AMPLITUDE_VPP[0]} to "
                f"{AMPLITUDE_VPP[1]} Vpp); nothing was sent to the instruments"
            )

    # -- lifecycle -------------------------------------------------------------
    def resources(self) -> list[str]:
        """The VISA resource strings of the AWG and the scope (one lock each while in use)."""
        return [self.settings.awg.resource, self.settings.scope.resource]

    def open(self) -> None:
        """Check safety, connect both instruments, configure them, find the delay. Idempotent."""
        if self._opened:
            return
        self.check_safety()
        self._closed = False
        try:
            self._connect_and_configure()
            if self.delay_samples is None:
                self.delay_samples = self.measure_delay()
            self.ensure_capacity(self.n_trials)  # B trials per round trip: one waveform for all
        except BaseException:
            self.close()
            raise
        self._opened = True
        self._warn_bias()

    def _warn_bias(self) -> None:
        if self.calibration is None:
            if not self.warn_nominal:
                return
            log.warning(
                "awg-osc: no calibration file; nominal V_pi %.3g V, gain %.3g dB, peak %.3g V "
                "(run `labrl calibrate` for calibrated node states)",
                self.settings.v_pi_v,
                self.settings.amplifier_gain_db,
                self.settings.peak_volts,
            )
        elif abs(bias_drift_rad(self.calibration.bias_phase_rad)) > 0.1:
            log.warning(
                "awg-osc: calibrated MZM bias is %.3f rad off quadrature; check the bias control",
                bias_drift_rad(self.calibration.bias_phase_rad),
            )

    def _make_instruments(self) -> None:
        s = self.settings
        self.awg = AWG70002A(
            s.awg.resource,
            max_vpp=min(self.max_vpp, AMPLITUDE_VPP[1]),
            visa_library=s.awg.visa_library,
            timeout_s=s.awg.timeout_s,
        )
        self.scope = DPO72304SX(
            s.scope.resource, visa_library=s.scope.visa_library, timeout_s=s.scope.timeout_s
        )

    def _connect_and_configure(self) -> None:
        if self.awg is None or self.scope is None:
            self._make_instruments()
        self.awg.open()
        self.scope.open()
        self.read_awg_limits()
        if self.capacity > 1:  # a reconnect: the limits were checked when it was laid out
            self.check_trials(self.capacity)
        elif self.n_trials > 1:  # the group's B, refused before anything is played
            self.check_trials(self.n_trials, guard_nodes=0)
        self.configure_awg()
        self.configure_scope()

    # -- multiplexing: B inputs per waveform -----------------------------------
    def read_awg_limits(self) -> tuple[int, int, int]:
        """``WLISt:WAVeform:LMINimum?``, ``LMAXimum?``, ``GRANularity?`` (samples), kept."""
        awg = self.awg
        self.awg_length_limits = (
            awg.min_waveform_length,
            awg.max_waveform_length,
            max(1, awg.waveform_granularity),
        )
        return self.awg_length_limits

    def layout_for(self, segments: int, guard_nodes: int) -> Layout:
        """The waveform layout for ``segments`` inputs ``guard_nodes`` apart."""
        lmin, _, gran = self.awg_length_limits or (1, 0, 1)
        return Layout.build(
            self.n_nodes,
            self.awg_spn,
            self.scope_spn,
            lead=self.settings.lead_samples,
            preamble_level=self.settings.preamble_level,
            min_length=lmin,
            granularity=gran,
            segments=segments,
            guard_nodes=guard_nodes,
        )

    def record_length_for(self, layout: Layout) -> int:
        """Scope samples per record: the waveform, the largest delay and the search margin."""
        s = self.settings.scope
        if s.record_length is not None and layout.segments == 1:
            return s.record_length
        span = s.max_delay_ns * 1e-9 * s.sample_rate_hz + layout.length * layout.ratio
        n = int(math.ceil((span + 2 * self.settings.search_window + 100) / 1000) * 1000)
        return max(n, s.record_length or 0)

    def check_trials(
        self, trials: int, guard_nodes: int | None = None, probe_scope: bool = True
    ) -> Layout:
        """Refuse ``trials`` inputs per round trip beyond a limit, before anything is played.

        Limits: the recipe's ``backend.awg_osc.max_trials``; the AWG's longest
        waveform (``WLISt:WAVeform:LMAXimum?``, read at open); the scope's
        longest record (the record length needed is set and read back, and
        the scope's error queue read; the AWG is not touched). Returns the
        layout for ``trials`` segments.

        Raises:
            InputError: a limit is exceeded (the message names it).
        """
        s = self.settings
        if trials > s.max_trials:
            raise InputError(
                f"awg-osc: {trials} trials per round trip exceed backend.awg_osc.max_trials "
                f"{s.max_trials}; nothing was sent to the AWG output"
            )
        guard = self.guard_nodes if guard_nodes is None else guard_nodes
        if self.awg_length_limits is None:
            return self.layout_for(trials, guard)
        _, lmax, _ = self.awg_length_limits
        layout = self.layout_for(trials, guard)
        if layout.length > lmax:
            per = Layout.length_for(self.n_nodes, self.awg_spn, s.lead_samples, 2, guard)
            per -= Layout.length_for(self.n_nodes, self.awg_spn, s.lead_samples, 1, guard)
            most = max(0, (lmax - layout.length) // per + trials)
            raise InputError(
                f"awg-osc: {trials} trials need a waveform of {layout.length} samples; the AWG's "
                f"WLISt:WAVeform:LMAXimum? is {lmax} (at most {most} trials); nothing was sent "
                "to the AWG output"
            )
        if probe_scope and trials > 1 and self.scope is not None and self.scope.is_open:
            self._check_record_length(self.record_length_for(layout), trials)
        return layout

    def _check_record_length(self, n: int, trials: int) -> None:
        """Set a record of ``n`` points, read it back; refuse it (InputError) if not taken."""
        scope = self.scope
        try:
            scope.record_length = n
            got = scope.record_length
            scope.check_errors(context=f"a record of {n} points")
        except (ScpiError, ValueError) as exc:
            raise InputError(
                f"awg-osc: {trials} trials need a scope record of {n} points, which the "
                f"DPO72304SX refuses ({exc}); nothing was sent to the AWG output"
            ) from None
        if got < n:
            raise InputError(
                f"awg-osc: {trials} trials need a scope record of {n} points; the DPO72304SX "
                f"sets at most {got} (HORizontal:MODE:RECOrdlength?); nothing was sent to the "
                "AWG output"
            )

    def ensure_capacity(self, trials: int) -> None:
        """Lay the waveform out for ``trials`` inputs if it holds fewer (limits checked first).

        A larger B needs the guard between segments: from ``segment_guard_ns``,
        else measured once (:meth:`measure_step_response`) on the current
        waveform. Then the AWG and the scope are configured again (output off
        meanwhile).
        """
        if trials <= self.capacity:
            return
        self.check_trials(trials, guard_nodes=0)  # the lower bound, before anything is played
        if self.capacity == 1 and self.guard_nodes == 0:
            self.guard_nodes = self._guard_nodes()
        self.check_trials(trials)
        self.capacity = trials
        self.configure_awg()
        self.configure_scope()

    def _guard_nodes(self) -> int:
        s = self.settings
        theta_ns = self.recipe.reservoir.node_interval_ns
        if s.segment_guard_ns is not None:
            return int(math.ceil(s.segment_guard_ns / theta_ns - 1e-9))
        if self.step_response is None:
            self.step_response = self.measure_step_response()
        return self.step_response.guard_nodes

    def measure_step_response(self, repeats: int | None = None) -> StepResponse:
        """The detector's settling after full-scale steps, and the guard it needs.

        Plays segment 0 as a square wave between u = +1 and u = -1 (full
        transmission and none at quadrature), each level held for
        :func:`step_half_period` nodes, ``settle_repeats`` times; averages the
        normalised response after every edge (both directions) and takes the
        node-state noise from the plateaus' last nodes. The settling time is
        where a node's average of that response stays within
        ``settle_noise_fraction`` x noise of its final level, scaled to a
        full-scale (0 to 1) change: changing one trial's input then moves the
        next segment's nodes by less than that much noise. The guard is that
        time in whole node intervals.

        Raises:
            InstrumentError: no step seen, or no settling within ``max_settle_ns``.
        """
        s, lay = self.settings, self.layout
        repeats = repeats or s.settle_repeats
        theta_ns = self.recipe.reservoir.node_interval_ns
        half = step_half_period(theta_ns, s.max_settle_ns)
        level = min(1.0, self.samples_per_u)  # u = +-1: phase bias +- pi/4
        periods = self.n_nodes // (2 * half)
        nodes = np.zeros(self.n_nodes)
        for k in range(2 * periods):
            nodes[k * half : (k + 1) * half] = level if k % 2 == 0 else -level
        data = np.repeat(nodes, self.awg_spn).astype(np.float32)
        records = []
        for _ in range(repeats):
            record = self.play_and_capture(data)
            start = self._locate(record)
            seg0 = start + lay.data_offset
            records.append(record[seg0 : seg0 + 2 * periods * half * self.scope_spn])
        window = self.scope_spn - 2 * self.guard
        result = analyse_steps(
            np.stack(records),
            half * self.scope_spn,
            self.scope_spn,
            window,
            self.peak_volts,
            s.settle_noise_fraction,
            resolution_v=self.scope.preamble.ymult / 2,
        )
        if result is None:
            raise InstrumentError(
                f"awg-osc: the detector's step response does not settle within "
                f"backend.awg_osc.max_settle_ns {s.max_settle_ns:g} ns (or no step was seen); "
                "check the wiring and the amplifier, or set backend.awg_osc.segment_guard_ns"
            )
        settle_samples, noise_v, step_v = result
        settle_ns = settle_samples / s.scope.sample_rate_hz * 1e9
        guard_nodes = int(math.ceil(settle_samples / self.scope_spn))
        step = StepResponse(
            settle_ns=settle_ns,
            guard_nodes=guard_nodes,
            node_noise=noise_v / self.peak_volts,
            step_fraction=step_v / self.peak_volts,
            edges=repeats * (2 * periods - 1),
        )
        log.info(
            "awg-osc: step response settles in %.3f ns: guard %d nodes between segments", *step[:2]
        )
        return step

    def configure_awg(self) -> None:
        """Configure the AWG for triggered play of the step waveform (output on, running)."""
        s, awg = self.settings, self.awg
        ch = awg.channel(s.awg.channel)
        # Safe state first: whatever ran before, nothing plays while we reconfigure.
        ch.output_enabled = False
        awg.stop()
        awg.sample_rate_hz = s.awg.sample_rate_hz
        if self.awg_length_limits is None:
            self.read_awg_limits()
        self.layout = self.layout_for(self.capacity, self.guard_nodes)
        name = s.awg.waveform
        if name in awg.waveform_names():
            awg.delete_waveform(name)  # stopped above, so this cannot stop a play
        awg.new_waveform(name, self.layout.length)
        awg.upload_waveform(name, self.layout.base_samples(), self.layout.markers())
        ch.waveform = name
        ch.amplitude_vpp = s.amplitude_vpp
        ch.run_mode = "TRIGgered"
        ch.trigger_input = "ATRigger"
        ch.output_enabled = True
        awg.run()
        awg.check_errors(context="configuring the AWG")
        awg.poll("AWGControl:RSTate?", lambda r: r.strip() in ("1", "2"), s.awg.run_timeout_s)

    def configure_scope(self) -> None:
        """Configure the scope for one triggered record of the signal channel."""
        s, scope, lay = self.settings.scope, self.scope, self.layout
        n = self.record_length_for(lay)
        self.record_length = n
        scope.horizontal_mode = "MANual"
        scope.sample_rate_hz = s.sample_rate_hz
        scope.record_length = n
        scope.horizontal_position_pct = s.horizontal_position_pct
        sig, trg = scope.channel(s.signal_channel), scope.channel(s.trigger_channel)
        sig.scale_v_per_div = s.signal_scale_v_per_div
        sig.offset_v = s.signal_offset_v
        trg.scale_v_per_div = s.trigger_scale_v_per_div
        scope.trigger_source = f"CH{s.trigger_channel}"
        scope.trigger_slope = "RISe"
        trg.trigger_level_v = s.trigger_level_v
        scope.acquire_mode = "SAMple"
        scope.stop_after = "SEQuence"
        scope.data_source = f"CH{s.signal_channel}"
        scope.data_encoding = "SRIbinary"
        scope.byte_width = 1
        scope.data_start = 1
        scope.data_stop = n
        scope.check_errors(context="configuring the scope")
        scope.read_preamble()
        self._use_calibrated_delay()
        self._template = self.layout.preamble_template(self.transfer)

    def delay_context(self) -> dict[str, Any]:
        """The settings a stored delay is valid for."""
        s, lay = self.settings, self.layout
        return {
            "awg_sample_rate_hz": s.awg.sample_rate_hz,
            "scope_sample_rate_hz": s.scope.sample_rate_hz,
            "record_length": self.record_length,
            "horizontal_position_pct": s.scope.horizontal_position_pct,
            "lead_samples": lay.lead,
            "marker_edge": lay.marker_edge,
            "trigger_channel": s.scope.trigger_channel,
            "trigger_level_v": s.scope.trigger_level_v,
        }

    def _use_calibrated_delay(self) -> None:
        cal = self.calibration
        if self.delay_samples is not None or cal is None or cal.delay_samples is None:
            return
        if cal.context == self.delay_context():
            self.delay_samples = int(cal.delay_samples)
        else:
            log.warning(
                "awg-osc: the calibration's delay was measured with other settings (%s); "
                "measuring it again",
                {k: v for k, v in cal.context.items() if self.delay_context().get(k) != v},
            )

    def close(self) -> None:
        """AWG output off first, then stop and read back (the AWG's safe shutdown); disconnect.

        Idempotent. The safe shutdown runs when the AWG has a session or this
        backend switched an output on. Raises
        :class:`~drivers.awg70002a.OutputNotVerified` (an ``InstrumentError``)
        when the output cannot be read back as off; both sessions are
        released either way. Ctrl-C, SIGTERM and SIGHUP are held until then
        (:func:`labrl.signals.signals_held`), so none can land between marking
        the backend closed and the output off.
        """
        if self._closed:
            return
        with signals_held("awg-osc: closing (AWG outputs off)"):
            self._closed = True
            self._opened = False
            awg, scope = self.awg, self.scope
            try:
                if awg is not None and (awg.is_open or awg.enabled_channels):
                    awg.safe_shutdown(self.settings.awg.off_verify_timeout_s)
            finally:
                for inst in (awg, scope):
                    if inst is not None:
                        inst.close()

    def reset(self, trials: Sequence[int] | None = None) -> None:
        """Start of an episode of ``trials``: only counted, for trial 0's traces (no feedback)."""
        if trials is None or 0 in trials:
            self._run_episodes += 1
            self._episode_step = 0

    # -- one step ----------------------------------------------------------------
    def encode(self, u: np.ndarray) -> tuple[np.ndarray, int]:
        """u -> AWG data samples (Eq. (2): each node held ``awg_spn`` samples) and clip count.

        Returns the float32 buffer (reused between calls) and the number of
        AWG samples clipped to +-1.
        """
        x = np.asarray(u, dtype=np.float64) * self.samples_per_u
        if x.shape != (self.n_nodes,):
            raise ValueError(f"u: expected shape ({self.n_nodes},), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("u: contains NaN or infinity")
        over = int(np.count_nonzero(np.abs(x) > 1.0)) * self.awg_spn
        np.clip(x, -1.0, 1.0, out=x)
        self._buf.reshape(self.n_nodes, self.awg_spn)[:] = x[:, None]
        return self._buf, over

    def encode_batch(self, U: np.ndarray) -> tuple[np.ndarray, int]:
        """Inputs ``(k, N)`` -> the data of segments 0..k-1 with zero guards, and clip count.

        The samples are :meth:`Layout.batch_samples`'s, in a buffer reused between calls.
        """
        x = np.asarray(U, dtype=np.float64) * self.samples_per_u
        if x.ndim != 2 or x.shape[1] != self.n_nodes:
            raise ValueError(f"U: expected shape (B, {self.n_nodes}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("U: contains NaN or infinity")
        over = int(np.count_nonzero(np.abs(x) > 1.0)) * self.awg_spn
        np.clip(x, -1.0, 1.0, out=x)
        lay, k = self.layout, x.shape[0]
        rows = max(k, self.capacity)
        buf = self._batch_buf
        if buf is None or buf.shape[0] < rows or buf.shape[1] != lay.stride:
            # the layout's segments with their zero guards (Layout.batch_samples), reused
            buf = self._batch_buf = np.zeros((rows, lay.stride), dtype=np.float32)
        buf[:k, : lay.data_len].reshape(k, self.n_nodes, self.awg_spn)[:] = x[:, :, None]
        return buf.reshape(-1)[: lay.batch_len(k)], over

    def play_and_capture(self, data: np.ndarray, t: dict[str, float] | None = None) -> np.ndarray:
        """Upload the data region, arm, trigger, wait and fetch one record (volts)."""
        self.start_play(data, t)
        return self.finish_play(t)

    def start_play(self, data: np.ndarray, t: dict[str, float] | None = None) -> None:
        """Upload the data region, then start arming the scope (``ACQuire:STATE ON``);
        return while it re-arms. :meth:`finish_play` triggers once it is READY.

        The waveform is in play memory before the scope is armed, so no trigger can
        capture the step before. The re-arm (1 ms on the emulator, milliseconds on a
        DPO70000) is the window the caller's Eq. (4) fills (``start_batch``).
        """
        s, lay = self.settings, self.layout
        awg, scope = self._connected()
        t0 = time.perf_counter()
        awg.upload_waveform(s.awg.waveform, data, start=lay.data_start)
        t1 = time.perf_counter()
        scope.start_arming()
        t2 = time.perf_counter()
        if t is not None:
            t["upload_ms"] = (t1 - t0) * 1e3
            t["arm_ms"] = (t2 - t1) * 1e3

    def _connected(self) -> tuple[AWG70002A, DPO72304SX]:
        """Both instruments, their sessions open and the waveform laid out;
        :class:`ConnectionLost` otherwise (the step then reconnects)."""
        awg, scope = self.awg, self.scope
        if (awg is None or scope is None or self.layout is None or not awg.is_open
                or not scope.is_open):  # fmt: skip
            raise ConnectionLost("awg-osc: instruments are not connected")
        return awg, scope

    def finish_play(self, t: dict[str, float] | None = None) -> np.ndarray:
        """Wait until the scope :meth:`start_play` armed is READY, trigger the AWG, wait for
        the acquisition (``*OPC?``) and fetch it (volts)."""
        return self.scope.volts(self._finish_play_codes(t))

    def _finish_play_codes(self, t: dict[str, float] | None = None) -> np.ndarray:
        """:meth:`finish_play`, the record as ``CURVe?`` gave its codes."""
        s = self.settings
        awg, scope = self._connected()
        t1 = time.perf_counter()
        scope.wait_ready(s.scope.arm_timeout_s, s.scope.poll_interval_s)
        t2 = time.perf_counter()
        awg.trigger()
        t3 = time.perf_counter()
        if t is not None:
            t["arm_ms"] = t.get("arm_ms", 0.0) + (t2 - t1) * 1e3
            t["trigger_ms"] = (t3 - t2) * 1e3
        scope.wait(s.scope.capture_timeout_s)
        t4 = time.perf_counter()
        record = scope.fetch_codes()
        t5 = time.perf_counter()
        if t is not None:
            t["capture_ms"] = (t4 - t3) * 1e3
            t["fetch_ms"] = (t5 - t4) * 1e3
        return record

    def _locate(self, record: np.ndarray) -> int:
        """Preamble start in ``record`` (volts), refined near the stored delay."""
        lay = self.layout
        start = refine_start(
            record,
            self._template,
            lay.template_offset,
            self.delay_samples,
            self.settings.search_window,
        )
        self.last_start = start
        return start

    def nodes_from_record(self, record: np.ndarray, segments: int = 1) -> np.ndarray:
        """Locate the preamble, average each node of ``segments`` segments, normalise.

        Returns ``(N,)`` for one segment, else ``(segments, N)``.
        """
        lay = self.layout
        start = self._locate(record)
        out = extract_segments(
            record,
            start + lay.data_offset,
            lay.scope_stride,
            segments,
            self.n_nodes,
            self.scope_spn,
            self.guard,
        )
        grid = self.node_grid()
        if grid is not None:
            out = grid.values(out)
        else:
            out = (out - self.dark_volts) * (1.0 / self.peak_volts)
        return out[0] if segments == 1 else out

    def nodes_from_codes(self, codes: np.ndarray, segments: int = 1) -> np.ndarray:
        """:meth:`nodes_from_record` of the record ``CURVe?`` gave as ``codes``, the same values.

        On the node grid a node state is a function of its codes' integer sum
        (:mod:`drivers.node_grid`), so the sums are taken of the codes and only the
        samples the preamble search reads are scaled to volts (a B = 64 record is
        800,000 samples). Without a grid, :meth:`nodes_from_record` of the volts.
        """
        grid = self.node_grid()
        if grid is None:
            return self.nodes_from_record(self.scope.volts(codes), segments)
        lay = self.layout
        lo, hi = search_span(self._template, lay.template_offset, self.delay_samples,
                             self.settings.search_window)  # fmt: skip
        # only the samples the preamble search reads in volts (all if they do not fit:
        # refine_start then names the record's length)
        start = self._locate(
            self.scope.volts(codes[:hi] if lo >= 0 and hi <= codes.size else codes)
        )
        sums = segment_code_sums(codes, start + lay.data_offset, lay.scope_stride, segments,
                                 self.n_nodes, self.scope_spn, self.guard)  # fmt: skip
        out = grid.values_of_sums(sums)
        return out[0] if segments == 1 else out

    @property
    def last_record(self) -> np.ndarray | None:
        """The last step's record in volts (float64), None before the first step."""
        return None if self._last_codes is None else codes_to_volts(*self._last_codes)

    def node_grid(self) -> NodeGrid | None:
        """The exact float32 grid node states lie on (:mod:`drivers.node_grid`) for the
        scope's present ``WFMOutpre`` scaling and the calibration, None if there is none
        (2-byte codes) or the scope is not connected."""
        if self.scope is None or not self.scope.is_open:
            return None
        pre = self.scope.preamble
        key = (self.scope_spn - 2 * self.guard, pre.byte_width, pre.signed, pre.ymult,
               pre.yoff, pre.yzero, self.dark_volts, self.peak_volts)  # fmt: skip
        if key != self._grid_key:
            self._grid, self._grid_key = node_grid(*key), key
        return self._grid

    @property
    def node_levels(self) -> np.ndarray | None:  # type: ignore[override]
        """Every value a node state can take (the grid's levels), so the replay memory
        stores uint16 codes; None without a grid (float32)."""
        grid = self.node_grid() if self._opened else None
        return None if grid is None else grid.node_levels()

    def respond(self, u: np.ndarray) -> np.ndarray:
        """Node states for one input (retrying a step after a timeout or lost connection)."""
        if not self._opened:
            raise InstrumentError("awg-osc: respond() before open()")
        t0 = time.perf_counter()
        data, clipped = self.encode(u)
        encode_s = time.perf_counter() - t0
        return self._round_trip(data, clipped, np.asarray(u)[None], busy_s=encode_s)[0]

    def respond_batch(self, U: np.ndarray, active: Any = None) -> np.ndarray:
        """Node states ``(B, N)`` for B inputs ``(B, N)`` in one round trip.

        One waveform holds the preamble and the inputs of rows ``active``
        (all rows if None; the others are not played and answer zeros) as
        consecutive segments with guards between them: one upload of the
        data region, one arm, one trigger, one capture, and each row's
        nodes read from its segment. The first call with more rows than the
        waveform holds lays it out again (:meth:`ensure_capacity`), after
        checking the limits (:meth:`check_trials`).

        Raises:
            InputError: more rows than a limit allows (nothing is sent to the AWG output).
        """
        return self.finish_batch(self.start_batch(U, active))

    def start_batch(self, U: np.ndarray, active: Any = None) -> _PendingBatch:
        """:meth:`respond_batch` up to the trigger: upload, start arming the scope, then
        return while it re-arms; :meth:`finish_batch` waits until it is READY, triggers,
        waits for the acquisition, fetches and extracts.

        A timeout or lost link here is not raised: :meth:`finish_batch` retries it.
        """
        if not self._opened:
            raise InstrumentError("awg-osc: respond_batch() before open()")
        U = np.asarray(U, dtype=np.float64)
        if U.ndim != 2 or U.shape[1] != self.n_nodes:
            raise ValueError(f"U: expected shape (B, {self.n_nodes}), got {U.shape}")
        rows = np.arange(U.shape[0]) if active is None else np.asarray(active, dtype=np.int64)
        pending = _PendingBatch(U.shape, rows)
        if rows.size == 0:
            return pending
        self.ensure_capacity(int(rows.size))
        t0 = time.perf_counter()
        pending.data, pending.clipped = self.encode_batch(U[rows])
        pending.inputs = U[rows]
        try:
            self.start_play(pending.data, pending.times)
        except (ConnectionLost, InstrumentTimeout) as exc:
            pending.failure = exc
        pending.busy_s = time.perf_counter() - t0
        return pending

    def finish_batch(self, pending: _PendingBatch) -> np.ndarray:
        """The node states ``(B, N)`` of the round trip :meth:`start_batch` began (retried
        from the upload after a timeout or lost link)."""
        out = np.zeros(pending.shape)
        if pending.rows.size:
            out[pending.rows] = self._round_trip(
                pending.data, pending.clipped, pending.inputs, pending
            )
        return out

    def _round_trip(
        self,
        data: np.ndarray,
        clipped: int,
        inputs: np.ndarray,
        started: _PendingBatch | None = None,
        busy_s: float = 0.0,
    ) -> np.ndarray:
        """Play ``data`` (the k ``inputs``' segments), capture, extract ``(k, N)``; retried.

        ``started``: the play :meth:`start_batch` began, finished here as the
        first attempt. A timeout or lost link is retried after a reconnect; a
        one-trial step is kept in traces/ every ``trace_every`` steps.
        ``step_ms`` counts the backend's own time (``busy_s`` of it before this
        call, the encoding), not the caller's between :meth:`start_batch` and
        :meth:`finish_batch`.
        """
        t_start = time.perf_counter()
        segments = inputs.shape[0]
        times: dict[str, float] = {} if started is None else started.times
        reconnect_failure: Exception | None = None
        for attempt in range(self.settings.retries + 1):
            try:
                if attempt == 0 and started is not None:
                    if started.failure is not None:
                        raise started.failure
                else:
                    self.start_play(data, times)
                codes = self._finish_play_codes(times)
                break
            except (ConnectionLost, InstrumentTimeout) as exc:
                self._stats["retries"] += 1
                if attempt == self.settings.retries:
                    # after a failed reconnect the play only finds closed sessions: name why
                    cause = f"reconnect failed: {reconnect_failure}" if reconnect_failure else exc
                    raise InstrumentError(
                        f"awg-osc: step failed after {self.settings.retries} retries: {cause}"
                    ) from exc
                log.warning("awg-osc: %s; reconnecting (retry %d)", exc, attempt + 1)
                reconnect_failure = self._reconnect()
        t_ex = time.perf_counter()
        nodes = self.nodes_from_codes(codes, segments).reshape(segments, self.n_nodes)
        t_end = time.perf_counter()
        self._last_codes = (codes, self.scope.preamble)
        times["extract_ms"] = (t_end - t_ex) * 1e3
        busy_s += started.busy_s if started is not None else 0.0
        times["step_ms"] = (t_end - t_start + busy_s) * 1e3
        st = self._stats
        for k in _TIMING_KEYS:
            st[k] += times[k]
        st["steps"] += 1
        st["clipped_samples"] += clipped
        self._run_steps += 1
        every = self.settings.trace_every
        if every and segments == 1 and self.run_path is not None and self._run_steps % every == 0:
            self._save_trace(self.last_record, nodes[0], inputs[0], clipped)
        self._episode_step += 1
        return nodes

    def _save_trace(
        self, record: np.ndarray, nodes: np.ndarray, u: np.ndarray, clipped: int
    ) -> None:
        """This step's record, where the preamble and nodes lay in it, and its nodes (traces/)."""
        lay, spn, start = self.layout, self.scope_spn, self.last_start
        first = start + lay.data_offset + spn * np.arange(self.n_nodes)
        write_trace(
            self.run_path,
            self._run_steps,
            {
                "episode": self._run_episodes,
                "step_in_episode": self._episode_step,
                "record": np.asarray(record, dtype=np.float32),
                "sample_rate_hz": self.settings.scope.sample_rate_hz,
                "preamble": [start, start + lay.data_offset],
                "node_windows": np.stack([first + self.guard, first + spn - self.guard], axis=1),
                "nodes": nodes,
                "u": np.asarray(u, dtype=np.float64),
                "dark_volts": self.dark_volts,
                "peak_volts": self.peak_volts,
                "node_step": 0.0 if (grid := self.node_grid()) is None else grid.step,
                "clipped_samples": clipped,
            },
        )

    def _reconnect(self) -> Exception | None:
        """Fresh sessions, reconfigured; the timeout or lost link that stopped it, if any."""
        time.sleep(self.settings.retry_delay_s)
        for inst in (self.awg, self.scope):
            if inst is not None:
                inst.close()
        try:
            self._connect_and_configure()
        except (ConnectionLost, InstrumentTimeout) as exc:
            # Counted as a failed attempt: the next play sees the closed sessions.
            log.warning("awg-osc: reconnect failed: %s", exc)
            for inst in (self.awg, self.scope):
                if inst is not None:
                    inst.close()
            return exc
        return None

    # -- delay measurement (also used by `labrl calibrate`) ---------------------------
    def measure_delay(self, repeats: int = 3) -> int:
        """Find where the preamble starts in the record, over the whole record (zero data)."""
        lay = self.layout
        zeros = np.zeros(lay.data_len, dtype=np.float32)
        template = lay.preamble_template(None)
        found = []
        for _ in range(repeats):
            record = self.play_and_capture(zeros)
            start, score = find_preamble(record, template, lay.template_offset)
            if abs(score) < 0.5:
                raise InstrumentError(
                    f"awg-osc: no preamble found in the scope record (correlation {score:.2f}); "
                    "check the wiring (AWG ch1 -> MZM -> PD -> scope signal channel, marker 1 -> "
                    "trigger channel) and scope.max_delay_ns"
                )
            found.append(start)
        delay = int(np.median(found))
        log.info("awg-osc: preamble starts at scope sample %d (%s)", delay, found)
        return delay

    # -- records ------------------------------------------------------------------
    def get_state(self, trial: int = 0) -> dict[str, Any]:
        """Trial's RNG; trial 0's also the step and episode counts (traces keep numbering)."""
        state = super().get_state(trial)
        if trial == 0:
            state.update(steps=self._run_steps, episodes=self._run_episodes)
        return state

    def set_state(self, state: dict[str, Any], trial: int = 0) -> None:
        """Restore what ``get_state`` returned for ``trial``."""
        super().set_state(state, trial)
        if trial == 0:
            self._run_steps = int(state.get("steps", 0))
            self._run_episodes = int(state.get("episodes", 0))

    def _reset_stats(self) -> None:
        self._stats: dict[str, float] = dict.fromkeys(_TIMING_KEYS, 0.0)
        self._stats.update(steps=0, clipped_samples=0, retries=0)

    def episode_stats(self) -> dict[str, float]:
        """Mean per-step timings (ms), clipped AWG samples and retries since the last call."""
        st = self._stats
        n = max(1, int(st["steps"]))
        out = {k: round(st[k] / n, 4) for k in _TIMING_KEYS}
        out["clipped_samples"] = int(st["clipped_samples"])
        out["clipped_fraction"] = round(
            st["clipped_samples"] / (n * self.n_nodes * self.awg_spn), 6
        )
        out["retries"] = int(st["retries"])
        self._reset_stats()
        return out

    def describe(self) -> dict[str, Any]:
        """Identity (both *IDN?), conversion, calibration and layout for meta.json."""
        d = super().describe()
        cal = self.calibration
        d.update(
            awg_idn=self.awg.idn if self.awg else "",
            scope_idn=self.scope.idn if self.scope else "",
            samples_per_u=self.samples_per_u,
            v_pi_v=self.v_pi_v,
            amplifier_gain_db=self.amplifier_gain_db,
            peak_volts=self.peak_volts,
            dark_volts=self.dark_volts,
            bias_phase_rad=self.bias_phase_rad,
            calibration=(
                {"file": self.settings.calibration_file, "created_utc": cal.created_utc}
                if cal
                else "nominal"
            ),
            delay_samples=self.delay_samples,
            record_length=self.record_length,
            awg_samples_per_node=self.awg_spn,
            scope_samples_per_node=self.scope_spn,
            guard_samples=self.guard,
            waveform_length=self.layout.length if self.layout else None,
            segments=self.capacity,
            segment_guard_nodes=self.guard_nodes,
            step_response=self.step_response._asdict() if self.step_response else None,
        )
        return d
