"""An emulated Tektronix DPO72304SX (subset of the DPO70000SX programmer manual).

Commands (short form in capitals; ``<x>`` is a channel 1-4):

==========================================  ========================================
``*IDN?``                                   ``TEKTRONIX,DPO72304SX,<serial>,CF:... FV:...``
``HEADer ON|OFF``, ``VERBose ON|OFF``       response headers (default ON, long form)
``HORizontal:MODE AUTO|CONStant|MANual``
``HORizontal:MODE:SAMPLERate <Hz>``         1 kS/s to 50 GS/s
``HORizontal:MODE:RECOrdlength <n>``        100 to 10,000,000 points (emulator's limit)
``HORizontal:MODE:SCAle <s/div>``           10 divisions: record length / rate / 10
``HORizontal:POSition <%>``                 0-100: where the trigger sits in the record
``HORizontal:DELay:MODe ON|OFF``, ``HORizontal:DELay:TIMe <s>``
``CH<x>:SCAle`` (1 mV to 1 V/div), ``CH<x>:OFFSet`` (+-2.5 V), ``CH<x>:POSition`` (+-5 div)
``CH<x>:TERmination`` (50 ohm only), ``CH<x>:BANdwidth`` (stored; the detector sets the band)
``TRIGger:A:EDGE:SOUrce CH<x>|AUXiliary|LINE``, ``TRIGger:A:EDGE:SLOpe RISe|FALL|EITHer``
``TRIGger:A:LEVel[:CH<x>] <V>``             +-5 V; without CH<x>: the current source's
``TRIGger:A:MODe AUTO|NORMal``, ``TRIGger:A:TYPe EDGE``, ``TRIGger:STATE?``
``ACQuire:MODe SAMple|AVErage|...``, ``ACQuire:NUMAVg`` (2-10000), ``ACQuire:NUMACq?``
``ACQuire:STOPAfter SEQuence|RUNSTop``, ``ACQuire:STATE ON|OFF|RUN|STOP|<NR1>`` (query 1/0)
``DATa:SOUrce CH<x>``, ``DATa:ENCdg ASCIi|RIBinary|RPBinary|SRIbinary|SRPbinary|FAStest``
``DATa:STARt``, ``DATa:STOP`` (1-based, inclusive), ``DATa:WIDth``
``WFMOutpre?`` and ``WFMOutpre:<field>?``   BYT_Nr (1|2, settable), BIT_Nr, ENCdg, BN_Fmt,
                                            BYT_Or, WFId, NR_Pt, PT_Fmt, XUNit, XINcr,
                                            XZEro, PT_Off, YUNit, YMUlt, YOFf, YZEro
``CURVe?``                                  definite-length block (or ASCII list)
``*ESR?``, ``EVMsg?``, ``ALLEv?``, ``EVQty?`` errors become readable after ``*ESR?``
==========================================  ========================================

Timing of the record: sample 0 lies at
``XZEro = (HORizontal:DELay:TIMe if DELay:MODe ON else 0) - POSition/100 * record duration``
relative to the trigger (defaults: POSition 50, DELay:MODe OFF). Set
``HORizontal:POSition 0`` to start the record at the trigger.

Vertical: 8-bit ADC codes, 25 codes per division, code 0 at the screen
centre, clipped to -128..127 (just past the 10-division screen), so
``volts = (code - YOFf) * YMUlt + YZEro`` with ``YMUlt = scale/25``,
``YOFf = 25 * position``, ``YZEro = offset`` for ``BYT_Nr 1``; with ``BYT_Nr 2``
codes are scaled by 256 (``YMUlt = scale/6400``, ``YOFf = 6400 * position``).

Acquisition: ``ACQuire:STATE ON`` arms; ``TRIGger:STATE?`` answers ARMED for
``arming_time_s``, then READY. A trigger edge before READY is missed and the
acquisition keeps waiting. With ``STOPAfter SEQuence`` the acquisition is an
overlapped operation: ``*OPC?`` / ``*WAI`` block that connection until the
record is ready (or ``ACQuire:STATE OFF`` from another connection), then the
state is SAVE. AVErage mode needs ``NUMAVg`` triggers per record.

Deviations from the instrument: power-on and ``*RST`` leave acquisition
stopped (the instrument starts running); ``TRIGger:A:MODe`` defaults to
NORMal and AUTO does not trigger by itself; FPBinary encodings are not
emulated (-224).
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .noise import NoiseAhead
from .optical_bench import OpticalBench, Play
from .scpi import (
    Raw,
    Request,
    ScpiError,
    ScpiInstrument,
    ieee_block,
    match_choice,
    nr3,
)

SRATE_MIN_HZ = 1e3
SRATE_MAX_HZ = 50e9
RECORD_MIN = 100
RECORD_MAX = 10_000_000
SCALE_MIN_V = 1e-3
SCALE_MAX_V = 1.0
OFFSET_MAX_V = 2.5
POSITION_MAX_DIV = 5.0
TRIGGER_LEVEL_MAX_V = 5.0
BANDWIDTH_MAX_HZ = 23e9
CODES_PER_DIV = 25
CHANNELS = (1, 2, 3, 4)


@dataclass
class Vertical:
    """One channel's vertical settings."""

    scale_v: float = 0.1
    offset_v: float = 0.0
    position_div: float = 0.0
    bandwidth_hz: float = 23e9


@dataclass
class Acq:
    """One triggered acquisition: the play, the trigger time (play time, s), a noise seed."""

    play: Play
    t_trigger_s: float
    seed: int


@dataclass
class Record:
    """A completed record: settings at acquisition time and the acquisitions it averages."""

    sample_rate_hz: float
    length: int
    xzero_s: float
    vertical: dict[int, Vertical]
    events: list[Acq]
    average: bool
    cache: dict[int, np.ndarray] = field(default_factory=dict)
    #: channels being digitised on the scope's worker thread (:meth:`ScopeInstrument.codes`)
    digitising: dict[int, Future] = field(default_factory=dict)


class ScopeInstrument(ScpiInstrument):
    """The DPO72304SX model; ``optical_bench`` delivers the AWG's plays through ``on_play``."""

    idn = "TEKTRONIX,DPO72304SX,B300100,CF:91.1CT FV:10.12.1 Build 3"
    events_need_esr = True
    supports_header = True

    def __init__(
        self,
        optical_bench: OpticalBench,
        arming_time_s: float = 1e-3,
        record_max: int = RECORD_MAX,
    ):
        self.optical_bench = optical_bench
        self.arming_time_s = arming_time_s
        #: Longest record, points (``HORizontal:MODE:RECOrdlength`` refuses more with -222).
        self.record_max = int(record_max)
        self.record: Record | None = None
        self.missed_triggers = 0
        #: The next acquisition's sample noise, drawn while the client is busy (.noise).
        self.noise_ahead = NoiseAhead()
        #: Digitises a single acquisition's record as it completes, as the instrument does,
        #: so ``CURVe?`` only transfers it and the client computes meanwhile.
        #: One thread, jobs in order; it ends when the scope is collected.
        self._digitiser = ThreadPoolExecutor(1, thread_name_prefix="scope-digitise")
        self._peek: np.random.Generator | None = None  # draws from a copy of the bench's state
        self._set_defaults()
        super().__init__()
        self.header_on = True
        self.on_power_on()

    # -- state ---------------------------------------------------------------
    def _set_defaults(self) -> None:
        self.horizontal_mode = "AUTO"
        self.sample_rate_hz = SRATE_MAX_HZ
        self.record_length = 5000
        self.h_position_pct = 50.0
        self.delay_mode = False
        self.delay_time_s = 0.0
        self.vertical = {c: Vertical() for c in CHANNELS}
        self.trigger_source = "CH1"
        self.trigger_slope = "RISe"
        self.trigger_levels = {c: 0.0 for c in CHANNELS}
        self.trigger_levels[0] = 0.0  # AUXiliary / LINE
        self.trigger_mode = "NORMal"
        self.trigger_coupling = "DC"
        self.acq_mode = "SAMple"
        self.num_avg = 16
        self.stop_after = "RUNSTop"
        self.running = False
        self.ready_at = 0.0
        self.acq_events: list[Acq] = []
        self.num_acq = 0
        self.data_source = 1
        self.encoding = "BINary"
        self.bn_fmt = "RI"
        self.byte_order = "MSB"
        self.byt_nr = 1
        self.data_start = 1
        self.data_stop = 5000

    def reset(self) -> None:
        """``*RST``: default settings, acquisition stopped (pending ``*OPC?`` released)."""
        self._set_defaults()
        self.header_on = True
        self.verbose = True
        self.operation_completed()

    def on_power_on(self) -> None:
        self.record = None
        self.missed_triggers = 0
        self._errors.append([401, "Power on", False])

    def on_opc_event(self) -> None:
        self._errors.append([402, "Operation complete", False])

    def operation_pending(self) -> bool:
        return self.running and self.stop_after == "SEQuence"

    # -- acquisition -----------------------------------------------------------
    @property
    def xzero_s(self) -> float:
        """Time of record sample 0 relative to the trigger, s."""
        duration = self.record_length / self.sample_rate_hz
        delay = self.delay_time_s if self.delay_mode else 0.0
        return delay - self.h_position_pct / 100.0 * duration

    def _source_channel(self) -> int:
        s = self.trigger_source
        return int(s[2]) if s.startswith("CH") else 0

    def on_play(self, play: Play) -> None:
        """A triggered AWG play reaches the scope inputs now."""
        with self.lock:
            now = time.monotonic()
            self._advance(now)
            if not self.running:
                return
            if now < self.ready_at:
                self.missed_triggers += 1  # still arming: the edge is ignored
                return
            self._try_acquire(play, now)

    def on_continuous(self) -> None:
        """The AWG started playing continuously."""
        with self.lock:
            self._advance(time.monotonic())

    def _try_acquire(self, play: Play, at: float) -> bool:
        edge = self.optical_bench.find_edge(
            play, self._source_channel(), self._trigger_level(), self.trigger_slope
        )
        if edge is None:
            return False
        jitter, seed = self._trigger_draws(self.optical_bench.rng)
        self.acq_events.append(Acq(play, edge + jitter, seed))
        self.num_acq += 1
        if self.acq_mode == "AVErage" and len(self.acq_events) < self.num_avg:
            self.ready_at = at + self.arming_time_s  # re-arm for the next average
            return True
        self.record = Record(
            self.sample_rate_hz,
            self.record_length,
            self.xzero_s,
            {c: Vertical(**vars(v)) for c, v in self.vertical.items()},
            self.acq_events,
            self.acq_mode == "AVErage",
        )
        self.acq_events = []
        if self.stop_after == "SEQuence":
            self.running = False
            self._digitise_ahead(self.record, self.data_source)
            self.operation_completed()
        else:
            self.ready_at = at + self.arming_time_s
            self.changed.notify_all()
        return True

    def _trigger_draws(self, rng: np.random.Generator) -> tuple[float, int]:
        """An acquisition's trigger jitter (s) and noise seed, drawn from ``rng`` in this order."""
        jitter = float(rng.normal(0.0, self.optical_bench.trigger_jitter_s))
        return jitter, int(rng.integers(0, 2**63 - 1))

    def _draw_next_noise_ahead(self) -> None:
        """Predict the next acquisition's noise seed (a copy of the bench's generator draws
        what the trigger will) and have its record's noise drawn meanwhile."""
        channel = self.data_source
        if self.optical_bench.noise_volts(channel) <= 0:
            return
        rng = self.optical_bench.rng
        peek = self._peek
        if peek is None or type(peek.bit_generator) is not type(rng.bit_generator):
            peek = self._peek = np.random.Generator(type(rng.bit_generator)())
        peek.bit_generator.state = rng.bit_generator.state  # a copy: rng does not advance
        _, seed = self._trigger_draws(peek)
        self.noise_ahead.schedule((seed, channel, self.record_length))

    def _advance(self, now: float) -> None:
        """Catch up with a continuously playing AWG: it triggers as soon as the scope is READY."""
        play = self.optical_bench.continuous
        guard = 2 * max(self.num_avg, 1)
        while play is not None and self.running and self.ready_at <= now and guard > 0:
            guard -= 1
            if not self._try_acquire(play, self.ready_at):
                break

    def wait_complete(self, conn) -> None:
        """``*OPC?`` / ``*WAI``: wait for the record, releasing the lock meanwhile."""
        while True:
            now = time.monotonic()
            self._advance(now)
            if not self.operation_pending():
                return
            timeout = 0.05
            if self.optical_bench.continuous is not None and self.ready_at > now:
                timeout = min(timeout, self.ready_at - now)
            self.changed.wait(timeout)
            if conn is not None and conn.gone():
                raise ConnectionAbortedError("client went away during *OPC?")

    def _trigger_level(self) -> float:
        return self.trigger_levels[self._source_channel()]

    # -- record -> codes -----------------------------------------------------------
    def _digitise_ahead(self, record: Record, channel: int) -> None:
        """Start digitising ``channel`` of a just completed record on the worker thread."""
        record.digitising[channel] = self._digitiser.submit(self._digitise, record, channel)

    def codes(self, record: Record, channel: int) -> np.ndarray:
        """ADC codes of ``channel`` in ``record`` (float for averages), cached; the same
        values whether digitised ahead (:meth:`_digitise_ahead`) or now."""
        hit = record.cache.get(channel)
        if hit is not None:
            return hit
        ahead = record.digitising.get(channel)
        if ahead is not None:
            return ahead.result()
        return self._digitise(record, channel)

    def _digitise(self, record: Record, channel: int) -> np.ndarray:
        """The detector channel through the scope's front end and ADC, into ``record.cache``."""
        v = record.vertical[channel]
        dt = 1.0 / record.sample_rate_hz
        sigma = self.optical_bench.noise_volts(channel)
        gain = CODES_PER_DIV / v.scale_v
        offset = (v.position_div - v.offset_v / v.scale_v) * CODES_PER_DIV
        acc = None
        for ev in record.events:
            t0_s = ev.t_trigger_s + record.xzero_s
            if sigma > 0:  # default_rng([seed, channel]) drawn, often ahead (.noise)
                noise = self.noise_ahead.take((ev.seed, channel, record.length))
            else:
                noise = np.zeros(0, dtype=np.float32)
            # the detector channel in one pass (record_kernel); None: the general path
            c = self.optical_bench.detector_codes_uniform(
                ev.play, channel, t0_s, dt, noise, sigma, gain, offset, record.length
            )
            if c is None:
                volts = self.optical_bench.channel_volts_uniform(
                    ev.play, channel, t0_s, dt, record.length
                )
                if sigma > 0:
                    volts += sigma * noise
                # codes = rint(((volts - offset) / scale + position) * codes per division)
                volts *= gain
                volts += offset
                c = np.clip(np.rint(volts, out=volts), -128, 127, out=volts)
            acc = c if acc is None else np.add(acc, c, dtype=np.float64)  # AVErage: a sum
        out = acc / len(record.events) if record.average else acc.astype(np.int16, copy=False)
        record.cache[channel] = out
        return out

    def _transfer_range(self, length: int) -> tuple[int, int]:
        start = self.data_start - 1
        stop = min(self.data_stop, length)
        return start, max(stop - start, 0)

    def _curve(self, r: Request) -> bytes | str:
        r.expect(0)
        self._advance(time.monotonic())
        rec = self.record
        if rec is None:
            raise ScpiError(-200, "Execution error; no waveform acquired yet")
        start, n = self._transfer_range(rec.length)
        if n <= 0:
            raise ScpiError(-222, f"DATa:STARt {self.data_start} beyond the record ({rec.length})")
        codes = self.codes(rec, self.data_source)[start : start + n]
        self._draw_next_noise_ahead()  # while the client reads this record and computes
        self.charge(self.timing.scope_record(n))
        if codes.dtype.kind in "iu":  # SAMple mode: already whole codes
            values = codes if self.byt_nr == 1 else codes.astype(np.int32) * 256
        elif self.byt_nr == 1:
            values = np.rint(codes).astype(np.int16)
        else:
            values = np.clip(np.rint(codes * 256), -32768, 32767).astype(np.int32)
        if self.encoding == "ASCii":
            return ",".join(map(str, values.tolist()))
        if self.byt_nr == 1:
            data = (
                (values + 128).astype(np.uint8) if self.bn_fmt == "RP" else values.astype(np.int8)
            )
        else:
            order = ">" if self.byte_order == "MSB" else "<"
            if self.bn_fmt == "RP":
                data = (values + 32768).astype(order + "u2")
            else:
                data = values.astype(order + "i2")
        return ieee_block(data.tobytes())

    # -- preamble ------------------------------------------------------------------
    def _preamble(self) -> dict[str, str]:
        rec = self.record
        ch = self.data_source
        if rec is not None:
            rate, length, xzero, v = rec.sample_rate_hz, rec.length, rec.xzero_s, rec.vertical[ch]
            average = rec.average
        else:
            rate, length, xzero = self.sample_rate_hz, self.record_length, self.xzero_s
            v, average = self.vertical[ch], self.acq_mode == "AVErage"
        start, n = self._transfer_range(length)
        per_code = CODES_PER_DIV * (256 if self.byt_nr == 2 else 1)
        # unsigned (RP) codes are the signed ones shifted by half the range
        unsigned_shift = (32768 if self.byt_nr == 2 else 128) if self.bn_fmt == "RP" else 0
        time_div = length / rate / 10
        mode = "Average mode" if average else "Sample mode"
        wfid = (
            f'"Ch{ch}, DC coupling, {v.scale_v * 1e3:.1f}mV/div, {_time_text(time_div)}/div, '
            f'{length} points, {mode}"'
        )
        return {
            "BYT_NR": str(self.byt_nr),
            "BIT_NR": str(8 * self.byt_nr),
            "ENCDG": "ASCII" if self.encoding == "ASCii" else "BINARY",
            "BN_FMT": self.bn_fmt,
            "BYT_OR": self.byte_order,
            "WFID": wfid,
            "NR_PT": str(n),
            "PT_FMT": "Y",
            "XUNIT": '"s"',
            "XINCR": nr3(1.0 / rate),
            "XZERO": nr3(xzero + start / rate),
            "PT_OFF": "0",
            "YUNIT": '"V"',
            "YMULT": nr3(v.scale_v / per_code),
            "YOFF": nr3(v.position_div * per_code + unsigned_shift),
            "YZERO": nr3(v.offset_v),
        }

    def _wfmoutpre(self, r: Request) -> str:
        r.expect(0)
        fields = self._preamble()
        if self.header_on:
            body = ";".join(f"{k} {val}" for k, val in fields.items())
            return Raw(":WFMOUTPRE:" + body)
        return ";".join(fields.values())

    # -- commands --------------------------------------------------------------------
    def build(self) -> None:
        t = self.tree
        t.add("HEADer", set=self._header_set, query=lambda r: "1" if self.header_on else "0")
        t.add("VERBose", set=self._verbose_set, query=lambda r: "1" if self.verbose else "0")
        t.add("HORizontal:MODE", set=self._hmode_set, query=lambda r: self.horizontal_mode.upper())
        t.add(
            "HORizontal:MODE:SAMPLERate",
            set=self._srate_set,
            query=lambda r: nr3(self.sample_rate_hz),
        )
        t.add(
            "HORizontal:MODE:RECOrdlength",
            set=self._rl_set,
            query=lambda r: str(self.record_length),
        )
        t.add(
            "HORizontal:MODE:SCAle",
            set=self._hscale_set,
            query=lambda r: nr3(self.record_length / self.sample_rate_hz / 10),
        )
        t.add("HORizontal:POSition", set=self._hpos_set, query=lambda r: nr3(self.h_position_pct))
        t.add(
            "HORizontal:DELay:MODe",
            set=self._delay_mode_set,
            query=lambda r: "1" if self.delay_mode else "0",
        )
        t.add(
            "HORizontal:DELay:TIMe",
            set=self._delay_time_set,
            query=lambda r: nr3(self.delay_time_s),
        )
        t.add("HORizontal:ACQLENGTH", query=lambda r: str(self.record_length))
        t.add(
            "HORizontal:ACQDURATION",
            query=lambda r: nr3(self.record_length / self.sample_rate_hz),
        )
        t.add("CH<x>:SCAle", set=self._ch_scale_set, query=lambda r: nr3(self._v(r).scale_v))
        t.add("CH<x>:OFFSet", set=self._ch_offset_set, query=lambda r: nr3(self._v(r).offset_v))
        t.add(
            "CH<x>:POSition",
            set=self._ch_position_set,
            query=lambda r: nr3(self._v(r).position_div),
        )
        t.add("CH<x>:TERmination", set=self._ch_term_set, query=lambda r: nr3(50.0))
        t.add(
            "CH<x>:BANdwidth",
            set=self._ch_bw_set,
            query=lambda r: nr3(self._v(r).bandwidth_hz),
        )
        t.add("TRIGger:A:EDGE:SOUrce", set=self._tsource_set, query=lambda r: self.trigger_source)
        t.add(
            "TRIGger:A:EDGE:SLOpe",
            set=self._tslope_set,
            query=lambda r: self.trigger_slope.upper(),
        )
        t.add(
            "TRIGger:A:EDGE:COUPling",
            set=self._tcoupling_set,
            query=lambda r: self.trigger_coupling.upper(),
        )
        t.add(
            "TRIGger:A:LEVel:CH<x>",
            set=self._tlevel_ch_set,
            query=lambda r: nr3(self.trigger_levels[self._ch(r)]),
        )
        t.add("TRIGger:A:LEVel", set=self._tlevel_set, query=lambda r: nr3(self._trigger_level()))
        t.add("TRIGger:A:MODe", set=self._tmode_set, query=lambda r: self.trigger_mode.upper())
        t.add("TRIGger:A:TYPe", set=self._ttype_set, query=lambda r: "EDGE")
        t.add("TRIGger:STATE", query=self._trigger_state)
        t.add("ACQuire:MODe", set=self._acq_mode_set, query=lambda r: self.acq_mode.upper())
        t.add("ACQuire:NUMAVg", set=self._numavg_set, query=lambda r: str(self.num_avg))
        t.add("ACQuire:NUMACq", query=self._numacq)
        t.add("ACQuire:STOPAfter", set=self._stopafter_set, query=lambda r: self.stop_after.upper())
        t.add("ACQuire:STATE", set=self._acq_state_set, query=self._acq_state_query)
        t.add("DATa:SOUrce", set=self._dsource_set, query=lambda r: f"CH{self.data_source}")
        t.add("DATa:ENCdg", set=self._encdg_set, query=self._encdg_query)
        t.add("DATa:STARt", set=self._dstart_set, query=lambda r: str(self.data_start))
        t.add("DATa:STOP", set=self._dstop_set, query=lambda r: str(self.data_stop))
        t.add("DATa:WIDth", set=self._bytnr_set, query=lambda r: str(self.byt_nr))
        t.add("WFMOutpre", query=self._wfmoutpre)
        t.add("WFMOutpre:BYT_Nr", set=self._bytnr_set, query=lambda r: str(self.byt_nr))
        t.add("WFMOutpre:ENCdg", set=self._wenc_set, query=lambda r: self._preamble()["ENCDG"])
        t.add("WFMOutpre:BN_Fmt", set=self._bnfmt_set, query=lambda r: self.bn_fmt)
        t.add("WFMOutpre:BYT_Or", set=self._bytor_set, query=lambda r: self.byte_order)
        for name in (
            "BIT_Nr",
            "WFId",
            "NR_Pt",
            "PT_Fmt",
            "XUNit",
            "XINcr",
            "XZEro",
            "PT_Off",
            "YUNit",
            "YMUlt",
            "YOFf",
            "YZEro",
        ):
            key = name.upper()
            t.add(f"WFMOutpre:{name}", query=lambda r, k=key: self._preamble()[k])
        t.add("CURVe", query=self._curve)
        t.add("EVMsg", query=self._evmsg)
        t.add("ALLEv", query=self._allev)
        t.add("EVQty", query=lambda r: str(self.error_count()))

    # -- handlers ------------------------------------------------------------------
    def _ch(self, r: Request) -> int:
        c = r.suffixes[0]
        if c not in CHANNELS:
            raise ScpiError(-113, f"Undefined header; no channel CH{c}")
        return c

    def _v(self, r: Request) -> Vertical:
        return self.vertical[self._ch(r)]

    def _header_set(self, r: Request) -> None:
        r.expect(1)
        self.header_on = r.boolean(0)

    def _verbose_set(self, r: Request) -> None:
        r.expect(1)
        self.verbose = r.boolean(0)

    def _hmode_set(self, r: Request) -> None:
        r.expect(1)
        self.horizontal_mode = r.choice(0, ["AUTO", "CONStant", "MANual"])

    def _srate_set(self, r: Request) -> None:
        r.expect(1)
        self.sample_rate_hz = r.number(0, SRATE_MIN_HZ, SRATE_MAX_HZ, "HZ", what="sample rate")

    def _rl_set(self, r: Request) -> None:
        r.expect(1)
        self.record_length = r.integer(0, RECORD_MIN, self.record_max, what="record length")

    def _hscale_set(self, r: Request) -> None:
        r.expect(1)
        scale = r.number(0, 1e-12, 1e3, "S", what="horizontal scale")
        n = int(round(scale * 10 * self.sample_rate_hz))
        if not RECORD_MIN <= n <= self.record_max:
            raise ScpiError(-222, f"{scale:g} s/div needs {n} points at this sample rate")
        self.record_length = n

    def _hpos_set(self, r: Request) -> None:
        r.expect(1)
        self.h_position_pct = r.number(0, 0.0, 100.0, what="horizontal position (%)")

    def _delay_mode_set(self, r: Request) -> None:
        r.expect(1)
        self.delay_mode = r.boolean(0)

    def _delay_time_set(self, r: Request) -> None:
        r.expect(1)
        self.delay_time_s = r.number(0, -10.0, 10.0, "S", what="delay time")

    def _ch_scale_set(self, r: Request) -> None:
        r.expect(1)
        self._v(r).scale_v = r.number(0, SCALE_MIN_V, SCALE_MAX_V, "V", what="vertical scale")

    def _ch_offset_set(self, r: Request) -> None:
        r.expect(1)
        self._v(r).offset_v = r.number(0, -OFFSET_MAX_V, OFFSET_MAX_V, "V", what="offset")

    def _ch_position_set(self, r: Request) -> None:
        r.expect(1)
        self._v(r).position_div = r.number(
            0, -POSITION_MAX_DIV, POSITION_MAX_DIV, "DIV", what="position"
        )

    def _ch_term_set(self, r: Request) -> None:
        r.expect(1)
        self._ch(r)
        r.number(0, 50.0, 50.0, "OHM", what="termination (the SX inputs are 50 ohm)")

    def _ch_bw_set(self, r: Request) -> None:
        r.expect(1)
        self._v(r).bandwidth_hz = r.number(0, 1e6, BANDWIDTH_MAX_HZ, "HZ", what="bandwidth")

    def _tsource_set(self, r: Request) -> None:
        r.expect(1)
        text = r.params[0].value.upper() if r.params[0].kind == "text" else ""
        if text in ("CH1", "CH2", "CH3", "CH4"):
            self.trigger_source = text
        else:
            self.trigger_source = match_choice(r.params[0].value, ["AUXiliary", "LINE"]).upper()

    def _tslope_set(self, r: Request) -> None:
        r.expect(1)
        self.trigger_slope = r.choice(0, ["RISe", "FALL", "EITHer"])

    def _tcoupling_set(self, r: Request) -> None:
        r.expect(1)
        self.trigger_coupling = r.choice(0, ["DC", "AC", "HFRej", "LFRej", "NOISErej"])

    def _tlevel_ch_set(self, r: Request) -> None:
        r.expect(1)
        level = r.number(0, -TRIGGER_LEVEL_MAX_V, TRIGGER_LEVEL_MAX_V, "V", what="trigger level")
        self.trigger_levels[self._ch(r)] = level

    def _tlevel_set(self, r: Request) -> None:
        r.expect(1)
        level = r.number(0, -TRIGGER_LEVEL_MAX_V, TRIGGER_LEVEL_MAX_V, "V", what="trigger level")
        self.trigger_levels[self._source_channel()] = level

    def _tmode_set(self, r: Request) -> None:
        r.expect(1)
        self.trigger_mode = r.choice(0, ["AUTO", "NORMal"])

    def _ttype_set(self, r: Request) -> None:
        r.expect(1)
        r.choice(0, ["EDGE"])

    def _trigger_state(self, r: Request) -> str:
        r.expect(0)
        now = time.monotonic()
        self._advance(now)
        if not self.running:
            return "SAVE"
        return "ARMED" if now < self.ready_at else "READY"

    def _acq_mode_set(self, r: Request) -> None:
        r.expect(1)
        self.acq_mode = r.choice(0, ["SAMple", "PEAKdetect", "HIRes", "AVErage", "ENVelope"])

    def _numavg_set(self, r: Request) -> None:
        r.expect(1)
        self.num_avg = r.integer(0, 2, 10000, what="number of averages")

    def _numacq(self, r: Request) -> str:
        self._advance(time.monotonic())
        return str(self.num_acq)

    def _stopafter_set(self, r: Request) -> None:
        r.expect(1)
        self.stop_after = r.choice(0, ["RUNSTop", "SEQuence"])

    def _acq_state_set(self, r: Request) -> None:
        r.expect(1)
        p = r.params[0]
        text = p.value.upper() if p.kind == "text" else ""
        on = text == "RUN" if text in ("RUN", "STOP") else r.boolean(0)
        if on and not self.running:
            self.running = True
            self.acq_events = []
            self.num_acq = 0
            self.ready_at = time.monotonic() + self.arming_time_s
            self.on_continuous()
        elif not on and self.running:
            self.running = False
            self.acq_events = []
            self.operation_completed()

    def _acq_state_query(self, r: Request) -> str:
        self._advance(time.monotonic())
        return "1" if self.running else "0"

    def _dsource_set(self, r: Request) -> None:
        r.expect(1)
        text = r.params[0].value.upper() if r.params[0].kind == "text" else ""
        if text not in ("CH1", "CH2", "CH3", "CH4"):
            raise ScpiError(-224, f"DATa:SOUrce {r.params[0].value!r}: only CH1-CH4 emulated")
        self.data_source = int(text[2])

    def _encdg_set(self, r: Request) -> None:
        r.expect(1)
        choice = r.choice(
            0,
            ["ASCIi", "RIBinary", "RPBinary", "SRIbinary", "SRPbinary", "FAStest", "FPBinary",
             "SFPbinary"],
        )  # fmt: skip
        if choice == "ASCIi":
            self.encoding = "ASCii"
            return
        if choice in ("FPBinary", "SFPbinary"):
            raise ScpiError(-224, "floating-point encodings are not emulated")
        self.encoding = "BINary"
        self.bn_fmt = "RP" if choice in ("RPBinary", "SRPbinary") else "RI"
        self.byte_order = "LSB" if choice.startswith("SR") else "MSB"

    def _encdg_query(self, r: Request) -> str:
        if self.encoding == "ASCii":
            return "ASCII"
        name = f"{self.bn_fmt}BINARY"
        return "S" + name if self.byte_order == "LSB" else name

    def _dstart_set(self, r: Request) -> None:
        r.expect(1)
        self.data_start = r.integer(0, 1, 2**31 - 1, what="DATa:STARt")

    def _dstop_set(self, r: Request) -> None:
        r.expect(1)
        self.data_stop = r.integer(0, 1, 2**31 - 1, what="DATa:STOP")

    def _bytnr_set(self, r: Request) -> None:
        r.expect(1)
        n = r.integer(0, 1, 8, what="bytes per point")
        if n not in (1, 2):
            raise ScpiError(-222, f"{n} bytes per point: channel data is 1 or 2 bytes")
        self.byt_nr = n

    def _wenc_set(self, r: Request) -> None:
        r.expect(1)
        self.encoding = r.choice(0, ["BINary", "ASCii"])

    def _bnfmt_set(self, r: Request) -> None:
        r.expect(1)
        fmt = r.choice(0, ["RI", "RP", "FP"])
        if fmt == "FP":
            raise ScpiError(-224, "floating-point format is not emulated")
        self.bn_fmt = fmt

    def _bytor_set(self, r: Request) -> None:
        r.expect(1)
        self.byte_order = r.choice(0, ["MSB", "LSB"])

    def _event_text(self) -> list[str]:
        return [f'{c},"{t}"' for c, t, visible in self._errors if visible]

    def _no_events(self) -> str:
        if self._errors:
            return '1,"No events to report - new events pending *ESR?"'
        return '0,"No events to report - queue empty"'

    def _evmsg(self, r: Request) -> str:
        r.expect(0)
        if self.error_count() == 0:
            return self._no_events()
        code, text = self.pop_error()
        return f'{code},"{text}"'

    def _allev(self, r: Request) -> str:
        r.expect(0)
        if self.error_count() == 0:
            return self._no_events()
        out = self._event_text()
        self._errors[:] = [e for e in self._errors if not e[2]]
        return ",".join(out)


def _time_text(seconds: float) -> str:
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9), ("ps", 1e-12)):
        if seconds >= scale:
            return f"{seconds / scale:.3g}{unit}"
    return f"{seconds:.3g}s"
