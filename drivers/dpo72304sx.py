"""Tektronix DPO72304SX oscilloscope (DPO70000SX series programmer manual).

The subset labrl captures the reservoir's response with: ``HEADer OFF`` (so
query replies carry no command header), manual horizontal mode with a fixed
sample rate and record length, a single-sequence acquisition triggered by an
edge on the AWG's marker channel, and ``CURVe?`` in signed binary with the
``WFMOutpre`` scaling read once per configuration and cached.

The acquisition of one step:

1. :meth:`DPO72304SX.arm` sends ``ACQuire:STATE ON`` and returns only once
   ``TRIGger:STATE?`` answers ``READY`` (while ``ARMED`` the scope is still
   filling its pre-trigger memory and ignores triggers: a trigger sent then
   is missed and the acquisition never completes);
2. the caller triggers the AWG;
3. :meth:`DPO72304SX.wait` blocks on ``*OPC?`` with a deadline;
4. :meth:`DPO72304SX.fetch_volts` reads ``CURVe?`` through
   ``query_binary_values`` into a numpy array, checks its length against
   ``NR_Pt`` and scales it: ``volts = (code - YOFf) * YMUlt + YZEro``.

``WFMOutpre`` describes the last acquired waveform, so after a setting that
changes it (record length, data range, encoding, vertical scale) the cached
scaling is read again once the next acquisition has completed.

The scope reports errors through the standard event status register and its
event queue: :meth:`DPO72304SX.check_errors` reads ``*ESR?`` and, when an
error bit is set, ``ALLEv?`` for the messages.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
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
from labrl.errors import InstrumentError

log = logging.getLogger(__name__)

#: *ESR bits that mean an error: query (2), device (3), execution (4), command (5).
ESR_ERROR_BITS = 0b0011_1100

#: Datatype and signedness per DATa:ENCdg; byte order comes from WFMOutpre:BYT_Or.
_ENCODINGS = {
    "RIBINARY": True,
    "SRIBINARY": True,
    "RPBINARY": False,
    "SRPBINARY": False,
}

_PREAMBLE_CONTROLS = {
    "data_source",
    "data_encoding",
    "data_start",
    "data_stop",
    "byte_width",
    "record_length",
    "sample_rate_hz",
    "horizontal_mode",
}


@dataclass(frozen=True)
class WaveformPreamble:
    """The ``WFMOutpre`` fields that turn ``CURVe?`` codes into volts and seconds.

    Attributes:
        ymult: volts per code, V.
        yoff: code offset, codes.
        yzero: volts offset, V.
        xincr: time between samples, s.
        xzero: time of the first sample relative to the trigger, s.
        nr_pt: points in ``CURVe?``.
        byte_width: bytes per point (1 or 2).
        big_endian: ``BYT_Or`` is ``MSB``.
        signed: signed integer codes (RIBinary / SRIbinary).
    """

    ymult: float
    yoff: float
    yzero: float
    xincr: float
    xzero: float
    nr_pt: int
    byte_width: int
    big_endian: bool
    signed: bool

    @property
    def datatype(self) -> str:
        """``struct`` format of one point ('b', 'B', 'h' or 'H')."""
        code = "b" if self.byte_width == 1 else "h"
        return code if self.signed else code.upper()


class ScopeChannel(Channel):
    """One input channel (``CH<x>``) of the DPO72304SX."""

    scale_v_per_div = control(
        "CH{ch}:SCAle?",
        "CH{ch}:SCAle {value}",
        "Control the vertical scale (float, V/div, 0.001 to 1).",
        validator=strict_range(1e-3, 1.0, unit="V/div"),
    )
    offset_v = control(
        "CH{ch}:OFFSet?",
        "CH{ch}:OFFSet {value}",
        "Control the vertical offset, the level at the screen's centre (float, V, -5 to 5).",
        validator=strict_range(-5.0, 5.0, unit="V"),
    )
    position_div = control(
        "CH{ch}:POSition?",
        "CH{ch}:POSition {value}",
        "Control the vertical position of the trace on screen (float, div, -5 to 5).",
        validator=strict_range(-5.0, 5.0, unit="div"),
    )
    trigger_level_v = control(
        "TRIGger:A:LEVel:CH{ch}?",
        "TRIGger:A:LEVel:CH{ch} {value}",
        "Control the A-trigger level on this channel (float, V, -5 to 5).",
        validator=strict_range(-5.0, 5.0, unit="V"),
    )


class DPO72304SX(ScpiInstrument):
    """Tektronix DPO72304SX, 23 GHz, up to 50 GS/s on four channels.

    Args:
        resource: VISA resource string.
        visa_library, timeout_s, name: see :class:`~drivers.scpi.ScpiInstrument`.
    """

    model = "DPO72304SX"

    def __init__(self, resource: str, **kwargs: Any):
        super().__init__(resource, **kwargs)
        self.channels = {n: ScopeChannel(self, n) for n in (1, 2, 3, 4)}
        self._preamble: WaveformPreamble | None = None
        #: A setting changed since the last completed acquisition (WFMOutpre lags it).
        self._preamble_lags = False
        self._encoding = "SRIbinary"

    def channel(self, number: int) -> ScopeChannel:
        """Channel 1 to 4."""
        if number not in self.channels:
            raise ValueError(f"channel: {number!r} is not 1 to 4")
        return self.channels[number]

    def open(self) -> None:
        """Open (see the base) and switch command headers off in replies."""
        if self.is_open:
            return
        super().open()
        self.headers_enabled = False
        self._preamble = None

    # MISCELLANEOUS #
    headers_enabled = setting(
        "HEADer {value}",
        "Set whether query replies start with the command header (bool, -, True or False).",
        validator=strict_discrete_set([True, False]),
        kind=bool,
    )

    # HORIZONTAL #
    horizontal_mode = control(
        "HORizontal:MODE?",
        "HORizontal:MODE {value}",
        "Control the horizontal mode; MANual fixes sample rate and record length "
        "(str, -, AUTO or MANual).",
        kind=str,
        validator=strict_discrete_set(["AUTO", "MANual"]),
    )
    sample_rate_hz = control(
        "HORizontal:MODE:SAMPLERate?",
        "HORizontal:MODE:SAMPLERate {value}",
        "Control the sample rate in manual mode (float, Sa/s, 1 to 1e+11).",
        validator=strict_range(1.0, 1e11, unit="Sa/s"),
    )
    record_length = control(
        "HORizontal:MODE:RECOrdlength?",
        "HORizontal:MODE:RECOrdlength {value}",
        "Control the record length in manual mode (int, samples, 1 to 1.25e+08).",
        kind=int,
        validator=strict_range(1, 125_000_000, unit="samples", integer=True),
    )
    horizontal_position_pct = control(
        "HORizontal:POSition?",
        "HORizontal:POSition {value}",
        "Control where the trigger sits in the record, as a percentage of the record "
        "before it (float, %, 0 to 100).",
        validator=strict_range(0.0, 100.0, unit="%"),
    )
    horizontal_delay_enabled = control(
        "HORizontal:DELay:MODe?",
        "HORizontal:DELay:MODe {value}",
        "Control whether the record starts a set delay after the trigger (bool, -, True or False).",
        kind=bool,
        validator=strict_discrete_set([True, False]),
    )
    horizontal_delay_s = control(
        "HORizontal:DELay:TIMe?",
        "HORizontal:DELay:TIMe {value}",
        "Control the delay from the trigger to the record's reference point (float, s, -1 to 1).",
        validator=strict_range(-1.0, 1.0, unit="s"),
    )

    # TRIGGER #
    trigger_source = control(
        "TRIGger:A:EDGE:SOUrce?",
        "TRIGger:A:EDGE:SOUrce {value}",
        "Control the A-trigger's edge source (str, -, CH1, CH2, CH3 or CH4).",
        kind=str,
        validator=strict_discrete_set(["CH1", "CH2", "CH3", "CH4"]),
    )
    trigger_slope = control(
        "TRIGger:A:EDGE:SLOpe?",
        "TRIGger:A:EDGE:SLOpe {value}",
        "Control the A-trigger's edge slope (str, -, RISe or FALL).",
        kind=str,
        validator=strict_discrete_set(["RISe", "FALL"]),
    )
    trigger_state = measurement(
        "TRIGger:STATE?",
        "Get the trigger system's state (str, -, ARMED, AUTO, READY, SAVE or TRIGGER).",
        kind=str,
    )

    # ACQUISITION #
    acquire_mode = control(
        "ACQuire:MODe?",
        "ACQuire:MODe {value}",
        "Control the acquisition mode (str, -, SAMple or AVErage).",
        kind=str,
        validator=strict_discrete_set(["SAMple", "AVErage"]),
    )
    stop_after = control(
        "ACQuire:STOPAfter?",
        "ACQuire:STOPAfter {value}",
        "Control whether acquisition stops after one sequence (str, -, SEQuence or RUNSTop).",
        kind=str,
        validator=strict_discrete_set(["SEQuence", "RUNSTop"]),
    )
    acquiring = control(
        "ACQuire:STATE?",
        "ACQuire:STATE {value}",
        "Control whether an acquisition is running; ON arms a single sequence "
        "(bool, -, True or False).",
        kind=bool,
        validator=strict_discrete_set([True, False]),
    )

    # WAVEFORM TRANSFER #
    data_source = control(
        "DATa:SOUrce?",
        "DATa:SOUrce {value}",
        "Control the channel CURVe? returns (str, -, CH1, CH2, CH3 or CH4).",
        kind=str,
        validator=strict_discrete_set(["CH1", "CH2", "CH3", "CH4"]),
    )
    data_encoding = control(
        "DATa:ENCdg?",
        "DATa:ENCdg {value}",
        "Control the CURVe? encoding; SRIbinary is signed and LSB first "
        "(str, -, RIBinary, SRIbinary, RPBinary or SRPbinary).",
        kind=str,
        validator=strict_discrete_set(["RIBinary", "SRIbinary", "RPBinary", "SRPbinary"]),
    )
    data_start = control(
        "DATa:STARt?",
        "DATa:STARt {value}",
        "Control the first record point CURVe? returns, counted from 1 "
        "(int, samples, 1 to 1.25e+08).",
        kind=int,
        validator=strict_range(1, 125_000_000, unit="samples", integer=True),
    )
    data_stop = control(
        "DATa:STOP?",
        "DATa:STOP {value}",
        "Control the last record point CURVe? returns (int, samples, 1 to 1.25e+08).",
        kind=int,
        validator=strict_range(1, 125_000_000, unit="samples", integer=True),
    )
    byte_width = control(
        "WFMOutpre:BYT_Nr?",
        "WFMOutpre:BYT_Nr {value}",
        "Control the bytes per point of CURVe? (int, bytes, 1 or 2).",
        kind=int,
        validator=strict_discrete_set([1, 2]),
    )
    y_multiplier = measurement(
        "WFMOutpre:YMUlt?", "Get the volts per code of CURVe? (float, V, any).", kind=float
    )
    y_offset = measurement(
        "WFMOutpre:YOFf?", "Get the code offset of CURVe? (float, codes, any).", kind=float
    )
    y_zero = measurement(
        "WFMOutpre:YZEro?", "Get the volts offset of CURVe? (float, V, any).", kind=float
    )
    x_increment = measurement(
        "WFMOutpre:XINcr?", "Get the time between record points (float, s, above 0).", kind=float
    )
    x_zero = measurement(
        "WFMOutpre:XZEro?",
        "Get the time of the first point relative to the trigger (float, s, any).",
        kind=float,
    )
    point_count = measurement(
        "WFMOutpre:NR_Pt?", "Get the points CURVe? returns (int, samples, 0 or more).", kind=int
    )
    byte_order = measurement(
        "WFMOutpre:BYT_Or?", "Get the byte order of CURVe? (str, -, LSB or MSB).", kind=str
    )

    def _after_set(self, name: str, value: Any) -> None:
        if name in _PREAMBLE_CONTROLS or name.endswith((".scale_v_per_div", ".offset_v")):
            self._preamble = None
            self._preamble_lags = True
        if name == "data_encoding":
            self._encoding = value

    # -- waveform transfer ---------------------------------------------------
    def read_preamble(self) -> WaveformPreamble:
        """Read the ``WFMOutpre`` scaling and cache it until a setting changes it."""
        enc = self._encoding.upper()
        if enc not in _ENCODINGS:
            raise InstrumentError(f"{self.name}: CURVe? in {self._encoding} is not supported")
        pre = WaveformPreamble(
            ymult=self.y_multiplier,
            yoff=self.y_offset,
            yzero=self.y_zero,
            xincr=self.x_increment,
            xzero=self.x_zero,
            nr_pt=self.point_count,
            byte_width=self.byte_width,
            big_endian=self.byte_order.upper().startswith("MSB"),
            signed=_ENCODINGS[enc],
        )
        if pre.byte_width not in (1, 2) or pre.ymult == 0 or pre.nr_pt < 1:
            raise InstrumentError(f"{self.name}: unusable waveform preamble {pre}")
        self._preamble = pre
        return pre

    @property
    def preamble(self) -> WaveformPreamble:
        """The cached ``WFMOutpre`` scaling (read on first use)."""
        return self._preamble if self._preamble is not None else self.read_preamble()

    def fetch_codes(self, check: bool = True) -> np.ndarray:
        """``CURVe?`` as raw ADC codes; its length must equal ``NR_Pt``."""
        pre = self.preamble
        codes = self.ask_binary("CURVe?", pre.datatype, pre.big_endian)
        if codes.size != pre.nr_pt:
            raise InstrumentError(
                f"{self.name}: CURVe? gave {codes.size} points, WFMOutpre:NR_Pt says {pre.nr_pt}"
            )
        if check:
            self.check_errors(context="CURVe?")
        return codes

    def fetch_volts(self, check: bool = True) -> np.ndarray:
        """``CURVe?`` scaled to volts (float64), ``(code - YOFf) * YMUlt + YZEro``."""
        return self.volts(self.fetch_codes(check))

    def volts(self, codes: np.ndarray) -> np.ndarray:
        """``CURVe?`` codes scaled to volts with the cached ``WFMOutpre`` scaling."""
        return codes_to_volts(codes, self.preamble)

    # -- acquisition -----------------------------------------------------------
    def arm(self, timeout_s: float = 1.0, interval_s: float = 0.0) -> None:
        """Arm one sequence (``ACQuire:STATE ON``); return once ``TRIGger:STATE?`` is READY.

        Raises:
            InstrumentTimeout: not READY within ``timeout_s``.
        """
        self.start_arming()
        self.wait_ready(timeout_s, interval_s)

    def start_arming(self) -> None:
        """Arm one sequence (``ACQuire:STATE ON``) and return while the scope re-arms."""
        self.write("ACQuire:STATE ON")

    def wait_ready(self, timeout_s: float = 1.0, interval_s: float = 0.0) -> None:
        """Return once ``TRIGger:STATE?`` is READY (a trigger before that is missed).

        Raises:
            InstrumentTimeout: not READY within ``timeout_s``.
        """
        self.poll("TRIGger:STATE?", _is_ready, timeout_s, interval_s)

    def wait(self, timeout_s: float = 1.0) -> None:
        """Block until the armed acquisition completes (``*OPC?``), or raise at the deadline."""
        try:
            self.wait_opc(timeout_s)
        except InstrumentTimeout as exc:
            raise InstrumentTimeout(
                f"{exc} - the acquisition did not complete: no trigger seen on the marker channel?"
            ) from None
        if self._preamble_lags:  # the scaling cached before this acquisition may be stale
            self._preamble = None
            self._preamble_lags = False

    # -- errors ------------------------------------------------------------------
    def check_errors(self, context: str = "") -> None:
        """Read ``*ESR?``; on an error bit raise :class:`ScpiError` with ``ALLEv?``'s messages."""
        esr = int(float(self.ask("*ESR?")))
        if esr & ESR_ERROR_BITS:
            events = self.ask("ALLEv?")
            raise ScpiError(self.name, [f"*ESR {esr}", events], context)

    def shutdown(self) -> None:
        """Stop any running acquisition (the scope has no outputs to switch off)."""
        self.acquiring = False


def codes_to_volts(codes: np.ndarray, pre: WaveformPreamble) -> np.ndarray:
    """``CURVe?`` codes in volts (float64): ``(code - YOFf) * YMUlt + YZEro``."""
    return (codes.astype(np.float64) - pre.yoff) * pre.ymult + pre.yzero


def _is_ready(reply: str) -> bool:
    # With HEADer ON the reply is ':TRIGGER:STATE READY'; take the last word.
    word = reply.strip().split()[-1].upper() if reply.strip() else ""
    return word.startswith("REA")
