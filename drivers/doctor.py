"""``labrl doctor RECIPE``: the checks a lab runs first on a new bench (awg-osc).

With the recipe's ``backend.awg_osc`` instruments and settings, in order:

1. identity of both instruments (``*IDN?``, model AWG70002A / DPO72304SX);
2. their limits: the AWG's waveform lengths (``WLISt:WAVeform:LMINimum?``,
   ``LMAXimum?``, ``GRANularity?``) and the scope's record length, against
   the waveform and record the recipe's B (``backend.awg_osc.max_trials``)
   needs;
3. the trigger: an armed scope completes a capture when the AWG plays (if
   not, whether the marker arrives on the signal channel instead: swapped
   cables);
4. the preamble: found by correlation, and the delay it gives;
5. no stale waveform: a changed input changes the captured node states as
   the modulator's cos^2 says, and changing it back restores them;
6. the detector's step response (the guard between segments) and segment
   independence for the recipe's B: changing one trial's input moves the
   others by less than the measurement noise;
7. the time of each operation (upload, arm, trigger, capture, fetch,
   extract) at B = 1 and at the recipe's B;
8. the readout centre c of ``agent.readout: centered`` (labrl/readout.py):
   each node's mean over ``agent.readout_probes`` responses to random
   inputs, B of them per round trip.

It prints one line per check (PASS, FAIL or SKIP when an earlier failure
leaves nothing to check) with what was measured, and for each failure what
to do. The AWG's output is switched off at the end whatever happens (the
backend's safe shutdown, read back). Exit 0 when every check passes, 1
otherwise, 2 for a bad recipe.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.awg_osc import AwgOscBackend
from drivers.waveform import find_preamble
from labrl.errors import Error, InstrumentError

#: Changing one trial's input may move another's nodes by at most this many noise rms.
INDEPENDENCE_NOISE = 1.0


@dataclass
class Check:
    """One line of the report: name, PASS/FAIL/SKIP, what was seen, what to do if it failed."""

    name: str
    status: str
    detail: str = ""
    fix: str = ""

    @property
    def passed(self) -> bool:
        return self.status == "PASS"


class Doctor:
    """Runs the checks in order on one backend; each check appends to ``checks``."""

    def __init__(self, recipe: Any, echo: Callable[[str], None] = print):
        settings = recipe.backend_settings("awg-osc")
        self.recipe = recipe
        self.settings = settings
        self.backend = AwgOscBackend(recipe, settings, np.random.default_rng(recipe.run.seed))
        self.backend.warn_nominal = False
        self.trials = settings.max_trials
        self.checks: list[Check] = []
        self.echo = echo

    # -- reporting -----------------------------------------------------------
    def add(self, name: str, ok: bool, detail: str, fix: str = "") -> bool:
        check = Check(name, "PASS" if ok else "FAIL", detail, "" if ok else fix)
        self.checks.append(check)
        self.echo(f"{check.status:<4}  {name:<26} {detail}")
        if check.fix:
            self.echo(f"{'':<6}{'':<26} -> {check.fix}")
        return ok

    def skip(self, *names: str) -> None:
        for name in names:
            self.checks.append(Check(name, "SKIP", "not checked: an earlier check failed"))
            self.echo(f"SKIP  {name:<26} not checked: an earlier check failed")

    # -- the checks ----------------------------------------------------------
    def run(self) -> list[Check]:
        """All checks; the AWG output is off afterwards (checked last)."""
        later = [
            "instrument limits",
            "trigger on the marker",
            "preamble and delay",
            "waveform updates",
            "step response",
            f"segment independence B={self.trials}",
            "operation times",
            "readout centre",
        ]
        b = self.backend
        try:
            b.check_safety()
            b._make_instruments()
            if not (
                self._identify("AWG identity", b.awg) & self._identify("scope identity", b.scope)
            ):
                self.skip(*later)
                return self.checks
            steps = [
                self._limits,
                self._trigger,
                self._preamble,
                self._waveform_updates,
                self._step_response,
                self._independence,
                self._times,
                self._readout_center,
            ]
            for i, step in enumerate(steps):
                if not step():
                    self.skip(*later[i + 1 :])
                    break
        except Error as exc:  # an instrument lost mid-way: reported as the failing check's cause
            self.add("instruments", False, str(exc), "check the connections and run it again")
        finally:
            self._output_off()
        return self.checks

    def _identify(self, name: str, inst: Any) -> bool:
        try:
            inst.open()
        except Error as exc:
            return self.add(
                name,
                False,
                str(exc),
                f"check backend.awg_osc.{'awg' if 'AWG' in name else 'scope'}.resource and that "
                f"the {inst.model} is on and reachable",
            )
        return self.add(name, True, inst.idn)

    def _limits(self) -> bool:
        b = self.backend
        lmin, lmax, gran = b.read_awg_limits()
        layout = b.layout_for(self.trials, 1)
        record = b.record_length_for(layout)
        detail = (
            f"AWG LMINimum {lmin}, LMAXimum {lmax}, granularity {gran}; B={self.trials} needs a "
            f"waveform of {layout.length} and a record of {record} points"
        )
        try:
            b.check_trials(self.trials, guard_nodes=1)
        except Error as exc:
            return self.add(
                "instrument limits",
                False,
                f"{detail}: {exc}",
                "lower backend.awg_osc.max_trials (or fewer --lockstep trials)",
            )
        return self.add("instrument limits", True, detail)

    def _trigger(self) -> bool:
        b, s = self.backend, self.settings.scope
        b.configure_awg()
        b.configure_scope()
        b._opened = True
        zeros = np.zeros(b.layout.data_len, dtype=np.float32)
        try:
            b.play_and_capture(zeros)
        except InstrumentError as exc:
            self._abandon_capture()
            if self._marker_on_signal_channel():
                return self.add(
                    "trigger on the marker",
                    False,
                    f"no trigger on CH{s.trigger_channel}, but the marker's edge arrives on "
                    f"CH{s.signal_channel} (the detector's channel)",
                    f"the cables are swapped: marker 1 to CH{s.trigger_channel}, the detector to "
                    f"CH{s.signal_channel} (or swap scope.signal_channel and "
                    "scope.trigger_channel)",
                )
            return self.add(
                "trigger on the marker",
                False,
                f"no capture within {s.capture_timeout_s:g} s: {exc}",
                f"wire AWG ch{self.settings.awg.channel} marker 1 to scope CH{s.trigger_channel}; "
                f"check scope.trigger_level_v {s.trigger_level_v:g} V (between the marker levels)",
            )
        return self.add(
            "trigger on the marker",
            True,
            f"capture completed on a rising edge of CH{s.trigger_channel} at "
            f"{s.trigger_level_v:g} V",
        )

    def _abandon_capture(self) -> None:
        """Stop an acquisition that never triggered, from a fresh session.

        The timed-out ``*OPC?`` still holds the old session (a raw socket has
        no device clear), so ``ACQuire:STATE OFF`` goes on a new one.
        """
        scope = self.backend.scope
        scope.close()
        scope.open()
        scope.acquiring = False

    def _marker_on_signal_channel(self) -> bool:
        """Trigger on the signal channel at the marker's level: does the marker arrive there?"""
        b, s = self.backend, self.settings.scope
        scope = b.scope
        scope.trigger_source = f"CH{s.signal_channel}"
        scope.channel(s.signal_channel).trigger_level_v = s.trigger_level_v
        try:
            b.play_and_capture(np.zeros(b.layout.data_len, dtype=np.float32))
            return True
        except InstrumentError:
            self._abandon_capture()
            return False
        finally:
            scope.trigger_source = f"CH{s.trigger_channel}"

    def _preamble(self) -> bool:
        b = self.backend
        lay = b.layout
        record = b.play_and_capture(np.zeros(lay.data_len, dtype=np.float32))
        start, score = find_preamble(record, lay.preamble_template(None), lay.template_offset)
        rate = self.settings.scope.sample_rate_hz
        delay_ns = (start - lay.lead * lay.ratio) / rate * 1e9
        detail = (
            f"correlation {score:+.2f} at scope sample {start}: the optical signal lags the "
            f"marker by {delay_ns:.2f} ns"
        )
        ok = abs(score) >= 0.5 and delay_ns <= self.settings.scope.max_delay_ns
        if not self.add(
            "preamble and delay",
            ok,
            detail,
            "no preamble in the record: check AWG ch1 -> amplifier -> MZM -> detector -> scope "
            f"CH{self.settings.scope.signal_channel}, the MZM bias and the laser; a delay beyond "
            "scope.max_delay_ns needs a larger one",
        ):
            return False
        b.delay_samples = b.measure_delay()
        return True

    def _waveform_updates(self) -> bool:
        b = self.backend
        u0 = np.zeros(b.n_nodes)
        u1 = np.where(np.arange(b.n_nodes) % 2 == 0, 0.8, -0.8)  # alternating, within range
        v0a = b.respond(u0)
        v1 = b.respond(u1)
        v0b = b.respond(u0)
        moved = float(np.sqrt(np.mean((v1 - v0a) ** 2)))
        expected = np.cos((math.pi / 4) * u1 + b.bias_phase_rad) ** 2
        expected -= np.cos(b.bias_phase_rad) ** 2
        want = float(np.sqrt(np.mean(expected**2)))
        back = float(np.sqrt(np.mean((v0b - v0a) ** 2)))
        ok = moved > 0.5 * want and back < 0.2 * want
        return self.add(
            "waveform updates",
            ok,
            f"a changed input moved the node states by {moved:.3f} rms (cos^2 expects "
            f"{want:.3f}); changing it back left {back:.3f}",
            "the captured record does not follow the waveform written: the AWG plays a stale "
            "waveform. Check that WLISt:WAVeform:DATA writes reach the playing waveform "
            f"(SOURce{self.settings.awg.channel}:CASSet? names {self.settings.awg.waveform!r}) "
            "and that the scope captures the fresh play",
        )

    def _step_response(self) -> bool:
        b = self.backend
        try:
            step = b.measure_step_response()
        except InstrumentError as exc:
            return self.add(
                "step response",
                False,
                str(exc),
                "a slow or ringing tail: check the detector and amplifier, or set "
                "backend.awg_osc.segment_guard_ns",
            )
        b.step_response = step
        return self.add(
            "step response",
            True,
            f"settles in {step.settle_ns:.3f} ns over {step.edges} edges: guard "
            f"{step.guard_nodes} node(s) between segments; node noise {step.node_noise:.4f}",
        )

    def _independence(self) -> bool:
        b, B = self.backend, self.trials
        name = f"segment independence B={B}"
        if B == 1:
            return self.add(name, True, "one trial per round trip: nothing to check")
        rng = np.random.default_rng(0)
        U = rng.uniform(-0.9, 0.9, (B, b.n_nodes)) / b.samples_per_u
        j = B // 2
        U2 = U.copy()
        U2[j] = -U2[j]
        b.ensure_capacity(B)
        repeats = 4
        a = np.stack([b.respond_batch(U) for _ in range(repeats)])
        c = np.stack([b.respond_batch(U2) for _ in range(repeats)])
        noise = float(np.sqrt(np.mean(a.var(axis=0, ddof=1))))
        shift = c.mean(axis=0) - a.mean(axis=0)
        others = np.delete(np.arange(B), j)
        # a mean over 4 + 4 captures estimates a shift to noise / sqrt(2): rms over nodes
        leak = float(np.sqrt(np.mean(shift[others] ** 2)))
        nearest = float(np.abs(shift[j + 1, :3]).max()) if j + 1 < B else 0.0
        ok = leak < INDEPENDENCE_NOISE * noise and nearest < 3 * noise
        return self.add(
            name,
            ok,
            f"inverting trial {j}'s input moved the other {B - 1} trials by {leak:.4f} rms "
            f"(first nodes after it {nearest:.4f}); node noise {noise:.4f}",
            "the segments leak into each other: raise backend.awg_osc.segment_guard_ns or "
            "max_settle_ns, and check the detector's bandwidth",
        )

    def _times(self) -> bool:
        b, B = self.backend, self.trials
        rng = np.random.default_rng(1)
        b.episode_stats()
        for _ in range(3):
            b.respond(rng.uniform(-1, 1, b.n_nodes))
        one = b.episode_stats()
        for _ in range(3):
            b.respond_batch(rng.uniform(-1, 1, (B, b.n_nodes)))
        many = b.episode_stats()
        parts = ("upload", "arm", "trigger", "capture", "fetch", "extract")
        self.add(
            "operation times",
            True,
            "B=1: "
            + ", ".join(f"{p} {one[p + '_ms']:.1f}" for p in parts)
            + f" ms; step {one['step_ms']:.1f} ms",
        )
        self.echo(
            f"{'':<6}{'':<26} B={B}: "
            + ", ".join(f"{p} {many[p + '_ms']:.1f}" for p in parts)
            + f" ms; step {many['step_ms']:.1f} ms, {many['step_ms'] / B:.2f} ms per trial"
        )
        return True

    def _readout_center(self) -> bool:
        """c over the recipe's probes (labrl.readout), B probes per round trip."""
        from labrl.readout import probe_report

        self.backend.ensure_capacity(self.trials)
        line, ok = probe_report(self.backend, self.recipe, self.trials)
        return self.add(
            "readout centre",
            ok,
            line,
            "the nodes do not move with the input: check the AWG amplitude and the modulator",
        )

    def _output_off(self) -> None:
        b = self.backend
        try:
            b.close()
        except Error as exc:
            self.add(
                "AWG output off", False, str(exc), "switch the AWG output off at the instrument"
            )
            return
        self.add("AWG output off", True, "OUTPut1:STATe? and OUTPut2:STATe? read back 0")
