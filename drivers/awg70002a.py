"""Tektronix AWG70002A arbitrary waveform generator (AWG70000 series programmer manual).

The subset labrl plays its inputs with: the sample rate, one channel's
amplitude, triggered run mode and trigger input, a waveform-list entry that is
created once (``WLISt:WAVeform:NEW``) and whose data are overwritten every
step (``WLISt:WAVeform:DATA`` with a float32 block in [-1, 1], and
``WLISt:WAVeform:MARKer:DATA`` with one byte per sample, marker 1 = bit 6,
marker 2 = bit 7), the channel's waveform assignment (``CASSet``), output
on/off, run/stop and the A-trigger.

Why data are overwritten rather than replaced: deleting a waveform that is
assigned to a playing channel stops the AWG, so :meth:`AWG70002A.delete_waveform`
refuses while it runs.

Safety: the amplitude setter refuses values above ``max_vpp`` (the recipe's
``safety.max_awg_vpp``) or outside the instrument's range
(:data:`labrl.instrument_limits.AWG_LIMITS`) with
:class:`labrl.errors.SafetyError` before any byte is sent.
:meth:`AWG70002A.safe_shutdown` sends ``OUTPut<n>:STATe OFF`` before anything
else, on whatever session can still carry it, then stops the AWG and reads
the outputs back; it is what ``shutdown()`` and the context manager call.

Example (not run here; needs an instrument or ``labrl emulate``)::

    with AWG70002A("TCPIP0::127.0.0.1::4000::SOCKET", max_vpp=0.5) as awg:
        awg.sample_rate_hz = 25e9
        awg.ch1.amplitude_vpp = 0.30
"""

from __future__ import annotations

import contextlib
import logging
import time
from typing import Any

import numpy as np

from drivers.scpi import (
    Channel,
    InstrumentTimeout,
    ScpiError,
    ScpiInstrument,
    control,
    measurement,
    setting,
    strict_discrete_set,
    strict_range,
)
from labrl.errors import InstrumentError, SafetyError
from labrl.instrument_limits import AWG_LIMITS, AWG_MODEL
from labrl.signals import signals_held

log = logging.getLogger(__name__)

#: Instrument limits of the AWG70002A (AWG70000 specifications).
AMPLITUDE_VPP = AWG_LIMITS[AWG_MODEL].amplitude_vpp
SAMPLE_RATE_HZ = AWG_LIMITS[AWG_MODEL].sample_rate_hz
#: Time :meth:`AWG70002A.safe_shutdown` allows for reading the outputs back as off, s.
OFF_VERIFY_TIMEOUT_S = 5.0
#: Marker bits in ``WLISt:WAVeform:MARKer:DATA`` bytes.
MARKER1_BIT = 6
MARKER2_BIT = 7


def _waveform_name(value: Any, name: str = "waveform") -> str:
    if not isinstance(value, str) or not value or len(value) > 128 or '"' in value:
        raise ValueError(f"{name}: {value!r} is not a waveform name (1-128 characters, no quotes)")
    return value


class AwgChannel(Channel):
    """One analog channel of the AWG70002A (``SOURce<n>``, ``OUTPut<n>``)."""

    # SOURCE #
    amplitude_vpp = control(
        "SOURce{ch}:VOLTage:AMPLitude?",
        "SOURce{ch}:VOLTage:AMPLitude {value}",
        "Control the channel's peak-to-peak amplitude; values above the driver's max_vpp "
        "(the recipe's safety.max_awg_vpp) raise SafetyError before anything is sent "
        f"(float, Vpp, {strict_range(*AMPLITUDE_VPP).describe()}).",
        validator=strict_range(*AMPLITUDE_VPP, unit="Vpp"),
    )
    run_mode = control(
        "SOURce{ch}:RMODe?",
        "SOURce{ch}:RMODe {value}",
        "Control the run mode: play continuously or once per trigger "
        "(str, -, CONTinuous or TRIGgered).",
        kind=str,
        validator=strict_discrete_set(["CONTinuous", "TRIGgered"]),
    )
    trigger_input = control(
        "SOURce{ch}:TINPut?",
        "SOURce{ch}:TINPut {value}",
        "Control which trigger starts a triggered play (str, -, ATRigger or BTRigger).",
        kind=str,
        validator=strict_discrete_set(["ATRigger", "BTRigger"]),
    )
    waveform = setting(
        'SOURce{ch}:CASSet:WAVeform "{value}"',
        "Set the waveform-list entry the channel plays (str, -, a name in WLISt:LIST?).",
        validator=_waveform_name,
    )

    # OUTPUT #
    output_enabled = control(
        "OUTPut{ch}:STATe?",
        "OUTPut{ch}:STATe {value}",
        "Control the channel's analog output relay (bool, -, True or False).",
        kind=bool,
        validator=strict_discrete_set([True, False]),
    )

    def _before_set(self, name: str, value: Any) -> None:
        if name == "amplitude_vpp":
            self.parent.check_amplitude(value)
        elif name == "output_enabled" and value is True:
            # recorded before the write: a write cut off mid-way may still have switched it on
            self.parent.enabled_channels.add(self.number)


class AWG70002A(ScpiInstrument):
    """Tektronix AWG70002A, two channels, up to 25 GS/s.

    Args:
        resource: VISA resource string.
        max_vpp: the tightest amplitude allowed, Vpp (the recipe's
            ``safety.max_awg_vpp``; at most the instrument's 0.5).
        visa_library, timeout_s, name: see :class:`~drivers.scpi.ScpiInstrument`.
    """

    model = "AWG70002A"

    def __init__(self, resource: str, *, max_vpp: float = AMPLITUDE_VPP[1], **kwargs: Any):
        super().__init__(resource, **kwargs)
        if not (AMPLITUDE_VPP[0] <= max_vpp <= AMPLITUDE_VPP[1]):
            raise SafetyError(
                f"max_vpp {max_vpp!r} Vpp is outside the AWG70002A's "
                f"{AMPLITUDE_VPP[0]} to {AMPLITUDE_VPP[1]} Vpp"
            )
        self.max_vpp = float(max_vpp)
        self.ch1 = AwgChannel(self, 1)
        self.ch2 = AwgChannel(self, 2)
        #: Channels this driver switched on and has not yet read back as off.
        self.enabled_channels: set[int] = set()

    def channel(self, number: int) -> AwgChannel:
        """Channel 1 or 2."""
        if number not in (1, 2):
            raise ValueError(f"channel: {number!r} is not 1 or 2")
        return self.ch1 if number == 1 else self.ch2

    def check_amplitude(self, vpp: float) -> None:
        """Raise :class:`SafetyError` if ``vpp`` is above the safety limit or outside the range."""
        if not isinstance(vpp, (int, float)) or not (AMPLITUDE_VPP[0] <= vpp <= self.max_vpp):
            raise SafetyError(
                f"AWG amplitude {vpp!r} Vpp refused: allowed {AMPLITUDE_VPP[0]} to "
                f"{self.max_vpp:g} Vpp (safety.max_awg_vpp {self.max_vpp:g}, instrument "
                f"{AMPLITUDE_VPP[0]} to {AMPLITUDE_VPP[1]} Vpp); nothing was sent"
            )

    # CLOCK #
    sample_rate_hz = control(
        "CLOCk:SRATe?",
        "CLOCk:SRATe {value}",
        f"Control the DAC sample rate (float, Sa/s, {strict_range(*SAMPLE_RATE_HZ).describe()}).",
        validator=strict_range(*SAMPLE_RATE_HZ, unit="Sa/s"),
    )

    # WAVEFORM LIST #
    waveform_count = measurement(
        "WLISt:SIZE?",
        "Get the number of waveforms in the waveform list (int, -, 0 or more).",
        kind=int,
    )
    min_waveform_length = measurement(
        "WLISt:WAVeform:LMINimum?",
        "Get the shortest waveform the AWG plays (int, samples, 1 or more).",
        kind=int,
    )
    max_waveform_length = measurement(
        "WLISt:WAVeform:LMAXimum?",
        "Get the longest waveform the AWG plays (int, samples, 1 or more).",
        kind=int,
    )
    waveform_granularity = measurement(
        "WLISt:WAVeform:GRANularity?",
        "Get the step waveform lengths must be a multiple of (int, samples, 1 or more).",
        kind=int,
    )

    # AWG CONTROL #
    run_state = measurement(
        "AWGControl:RSTate?",
        "Get the run state: 0 stopped, 1 waiting for trigger, 2 running (int, -, 0, 1 or 2).",
        kind=int,
    )

    def waveform_names(self) -> list[str]:
        """Names in the waveform list (``WLISt:LIST?``)."""
        reply = self.ask("WLISt:LIST?")
        return [n.strip().strip('"') for n in reply.split(",") if n.strip().strip('"')]

    def new_waveform(self, name: str, length: int) -> None:
        """Create an empty waveform-list entry (``WLISt:WAVeform:NEW "name",<length>``)."""
        _waveform_name(name)
        if not isinstance(length, (int, np.integer)) or length < 1:
            raise ValueError(f"length: {length!r} samples must be a positive integer")
        self.write(f'WLISt:WAVeform:NEW "{name}",{int(length)}')

    def delete_waveform(self, name: str) -> None:
        """Delete a waveform-list entry; refused while the AWG runs (it would stop it)."""
        _waveform_name(name)
        if self.run_state != 0:
            raise InstrumentError(
                f"{self.name}: refusing WLISt:WAVeform:DELete {name!r} while the AWG runs "
                "(deleting a playing waveform stops the AWG); stop it first"
            )
        self.write(f'WLISt:WAVeform:DELete "{name}"')

    def upload_waveform(
        self,
        name: str,
        samples: np.ndarray,
        markers: np.ndarray | None = None,
        start: int = 0,
        check: bool = True,
    ) -> None:
        """Overwrite samples of an existing waveform from index ``start``.

        Args:
            name: waveform-list entry (created with :meth:`new_waveform`).
            samples: float32 values in [-1, 1] (1 = +amplitude/2); values
                outside raise ``ValueError``, they are never clamped here.
            markers: optional uint8 per sample, marker 1 = bit 6, marker 2 = bit 7
                (see :func:`marker_bytes`); sent with ``WLISt:WAVeform:MARKer:DATA``.
            start: first sample index overwritten.
            check: drain the error queue after the transfer (one more round trip).
        """
        _waveform_name(name)
        x = np.asarray(samples, dtype=np.float32)
        if x.ndim != 1 or x.size == 0:
            raise ValueError(f"samples: expected a non-empty 1-d array, got shape {x.shape}")
        lo, hi = float(x.min()), float(x.max())
        if not (lo >= -1.0 and hi <= 1.0):  # also catches NaN
            raise ValueError(f"samples: values {lo:g} to {hi:g} are outside -1 to 1 (or NaN)")
        n = x.size
        self.write_binary(f'WLISt:WAVeform:DATA "{name}",{int(start)},{n},', x, "f")
        if markers is not None:
            m = np.asarray(markers, dtype=np.uint8)
            if m.shape != x.shape:
                raise ValueError(f"markers: shape {m.shape} differs from samples {x.shape}")
            self.write_binary(f'WLISt:WAVeform:MARKer:DATA "{name}",{int(start)},{n},', m, "B")
        if check:
            self.check_errors(context=f"uploading {n} samples to {name!r}")

    def upload_markers(self, name: str, markers: np.ndarray, start: int = 0) -> None:
        """Overwrite marker bytes only (``WLISt:WAVeform:MARKer:DATA``), then check errors."""
        _waveform_name(name)
        m = np.asarray(markers, dtype=np.uint8)
        self.write_binary(f'WLISt:WAVeform:MARKer:DATA "{name}",{int(start)},{m.size},', m, "B")
        self.check_errors(context=f"uploading {m.size} marker bytes to {name!r}")

    def run(self) -> None:
        """Start the sequencer (``AWGControl:RUN``); in triggered mode it waits for a trigger."""
        self.write("AWGControl:RUN")

    def stop(self) -> None:
        """Stop playing (``AWGControl:STOP``)."""
        self.write("AWGControl:STOP")

    def trigger(self) -> None:
        """Send the A-trigger (``TRIGger:SEQuence:IMMediate ATRigger``)."""
        self.write("TRIGger:SEQuence:IMMediate ATRigger")

    # -- errors and safety -------------------------------------------------
    def check_errors(self, context: str = "") -> None:
        """Drain ``SYSTem:ERRor:NEXT?``; raise :class:`ScpiError` with the entries if any."""
        errors = self.drain_error_queue("SYSTem:ERRor:NEXT?")
        if errors:
            raise ScpiError(self.name, errors, context)

    def safe_shutdown(self, verify_timeout_s: float = OFF_VERIFY_TIMEOUT_S) -> None:
        """Outputs off first, then stop, then read back that the outputs are off.

        ``OUTPut1:STATe OFF`` and ``OUTPut2:STATe OFF`` are the first
        messages sent, with no query before them, on a session that can
        carry them: the open one (device-cleared first if it owes replies,
        see :mod:`drivers.scpi`), or a fresh one when there is none or it is
        broken. Then ``AWGControl:STOP``, then ``OUTPut<n>:STATe?`` for
        both channels within ``verify_timeout_s`` (one ``time.monotonic()``
        deadline for the whole read-back). If that fails on the open
        session, the same is done once more on a fresh session, within what
        is left of the deadline.

        Ctrl-C, SIGTERM and SIGHUP are held until this is done, then delivered
        (:func:`labrl.signals.signals_held`): a second Ctrl-C cannot stop the
        sequence half way with an output still on.

        Raises:
            OutputNotVerified: the outputs could not be read back as off.
        """
        with signals_held(f"{self.name}: switching the outputs off"):
            self._safe_shutdown(verify_timeout_s)

    def _safe_shutdown(self, verify_timeout_s: float) -> None:
        deadline = time.monotonic() + verify_timeout_s
        failures: list[str] = []
        for fresh in (False, True):
            try:
                self._session_for_shutdown(fresh)
                for ch in (self.ch1, self.ch2):
                    ch.output_enabled = False
                self.stop()
                self._confirm_off(deadline)
            except Exception as exc:
                failures.append(str(exc))
                if not fresh:
                    log.warning("%s: safe shutdown: %s; again on a fresh session", self.name, exc)
                continue
            self.enabled_channels.clear()
            return
        raise OutputNotVerified(
            f"AWG output could not be verified off: {failures[0]} ({self.resource}); "
            "switch it off at the instrument"
        )

    def _session_for_shutdown(self, fresh: bool) -> None:
        if fresh or not self.is_open or self.is_broken:
            if self.is_open and self.is_broken:
                with contextlib.suppress(Exception):  # best effort: reset the input parser
                    self.device_clear()
            self.reopen_session()
        elif self.owed_replies:
            self.device_clear()

    def _confirm_off(self, deadline: float) -> None:
        for ch in (self.ch1, self.ch2):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise InstrumentTimeout(
                    f"{self.name}: no read-back of output {ch.number} before the deadline"
                )
            reply = self.ask_within(f"OUTPut{ch.number}:STATe?", remaining)
            if reply.strip().upper() not in ("0", "OFF"):
                raise InstrumentError(
                    f"{self.name}: OUTPut{ch.number}:STATe? answers {reply!r} after OFF"
                )

    def shutdown(self) -> None:
        """Same as :meth:`safe_shutdown`."""
        self.safe_shutdown()


class OutputNotVerified(InstrumentError):
    """The AWG's outputs could not be read back as off at shutdown."""


def marker_bytes(marker1: np.ndarray, marker2: np.ndarray | None = None) -> np.ndarray:
    """Pack marker levels (truthy = high) into ``WLISt:WAVeform:MARKer:DATA`` bytes."""
    m = (np.asarray(marker1, dtype=bool).astype(np.uint8) << MARKER1_BIT).astype(np.uint8)
    if marker2 is not None:
        m |= (np.asarray(marker2, dtype=bool).astype(np.uint8) << MARKER2_BIT).astype(np.uint8)
    return m
