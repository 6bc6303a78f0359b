"""An emulated Tektronix AWG70002A (subset of the AWG70000 programmer manual).

Commands (short form in capitals; ``[n]`` is the channel, 1 or 2, default 1):

=============================================  =====================================
``*IDN?``                                      ``TEKTRONIX,AWG70002A,<serial>,FV:<version>``
``CLOCk:SRATe <Hz>`` / ``?``                   1.49 kS/s to 25 GS/s
``WLISt:WAVeform:NEW "name",<size>``           new waveform, all samples 0, markers low
``WLISt:WAVeform:DATA "name"[,start[,size]],<block>``
                                               float32 little-endian samples in [-1, 1]
``WLISt:WAVeform:DATA? "name"[,start[,size]]`` block of float32
``WLISt:WAVeform:MARKer:DATA`` (and ``?``)     one byte per sample: bit 6 marker 1, bit 7 marker 2
``WLISt:WAVeform:DELete "name"|ALL``           a playing waveform stops the AWG
``WLISt:LIST?``, ``WLISt:SIZE?``, ``WLISt:WAVeform:LENGth? "name"``
``WLISt:WAVeform:LMINimum?`` / ``LMAXimum?`` / ``GRANularity?``
``SOURce[n]:CASSet:WAVeform "name"``           assign; ``SOURce[n]:CASSet?`` answers ``"name"``
``SOURce[n]:VOLTage[:LEVel][:IMMediate][:AMPLitude]``  0.25 to 0.5 Vpp
``SOURce[n]:VOLTage[:LEVel][:IMMediate]:OFFSet``       -0.5 to 0.5 V (emulator's range)
``SOURce[n]:RMODe CONTinuous|TRIGgered|TCONtinuous``
``SOURce[n]:TINPut ATRigger|BTRigger|ITRigger``
``TRIGger[:SEQuence][:IMMediate] ATRigger|BTRigger``
``OUTPut[n][:STATe] ON|OFF|1|0``
``AWGControl:RUN[:IMMediate]``, ``AWGControl:STOP[:IMMediate]``, ``AWGControl:RSTate?``
``SYSTem:ERRor[:NEXT]?``, ``SYSTem:ERRor:COUNt?``, ``SYSTem:ERRor:ALL?``
=============================================  =====================================

``AWGControl:RSTate?`` answers 0 (stopped), 1 (waiting for trigger: a
channel in TRIGgered mode) or 2 (running continuously). A trigger while
waiting plays channel 1's waveform once, instantly in wall time, through the
bench. Only channel 1 is wired to the optical bench. Values out of range are
errors (-222), never clamped; an unknown waveform name is -224.
"""

from __future__ import annotations

import numpy as np

from .optical_bench import OpticalBench, Play
from .scpi import Request, ScpiError, ScpiInstrument, ieee_block, nr3_awg

# The instrument's specification, written here apart from labrl.instrument_limits on purpose:
# the emulator is an independent model the drivers' limits are tested against.
SRATE_MIN_HZ = 1.49e3
SRATE_MAX_HZ = 25e9
AMPLITUDE_MIN_VPP = 0.25
AMPLITUDE_MAX_VPP = 0.5
OFFSET_MAX_V = 0.5
LENGTH_MIN = 1
LENGTH_MAX = 2_000_000_000
#: Largest waveform the emulator allocates (samples); the instrument allows more.
LENGTH_EMULATED_MAX = 64_000_000
GRANULARITY = 1


class Waveform:
    """One waveform-list entry: float32 samples and a marker byte per sample."""

    __slots__ = ("name", "data", "markers", "writes")

    def __init__(self, name: str, size: int):
        self.name = name
        self.data = np.zeros(size, dtype=np.float32)
        self.markers = np.zeros(size, dtype=np.uint8)
        self.writes = 0  # data writes received


class Channel:
    """Settings of one analog channel."""

    def __init__(self) -> None:
        self.waveform: str | None = None
        self.amplitude_vpp = 0.5
        self.offset_v = 0.0
        self.run_mode = "CONTinuous"
        self.trigger_input = "ATRigger"
        self.output = False


class AwgInstrument(ScpiInstrument):
    """The AWG70002A model; ``optical_bench`` receives its plays."""

    idn = "TEKTRONIX,AWG70002A,B030597,FV:7.1.0170.0"
    options = "225"  # 25 GS/s sample rate option

    def __init__(
        self,
        optical_bench: OpticalBench,
        length_max: int = LENGTH_MAX,
        stale_waveform: bool = False,
    ):
        self.optical_bench = optical_bench
        #: ``WLISt:WAVeform:LMAXimum?``: the longest waveform, samples.
        self.length_max = int(length_max)
        #: Fault: data writes after a waveform's first are acknowledged but not applied.
        self.stale_waveform = stale_waveform
        self.waveforms: dict[str, Waveform] = {}
        self.sample_rate_hz = SRATE_MAX_HZ
        self.channels = {1: Channel(), 2: Channel()}
        self.run_state = 0
        self.plays = 0
        super().__init__()

    def reset(self) -> None:
        """``*RST``: channel and clock defaults, AWG stopped; the waveform list is kept."""
        self.sample_rate_hz = SRATE_MAX_HZ
        self.channels = {1: Channel(), 2: Channel()}
        self._set_run_state(0)

    def on_power_on(self) -> None:
        self.waveforms.clear()
        self.plays = 0

    # -- helpers -------------------------------------------------------------
    def _channel(self, r: Request, index: int = 0) -> Channel:
        n = r.suffixes[index]
        if n not in self.channels:
            raise ScpiError(-113, f"Undefined header; no channel {n} on an AWG70002A")
        return self.channels[n]

    def _waveform(self, name: str) -> Waveform:
        try:
            return self.waveforms[name]
        except KeyError:
            raise ScpiError(-224, f"waveform {name!r} does not exist") from None

    def _range(self, r: Request, wfm: Waveform, first: int) -> tuple[int, int | None]:
        """Optional StartIndex, Size parameters at ``first``, ``first + 1``."""
        n = wfm.data.shape[0]
        start = r.integer(first, 0, n - 1, what="start index") if len(r.params) > first else 0
        size = None
        if len(r.params) > first + 1 and r.params[first + 1].kind == "text":
            size = r.integer(first + 1, 1, n - start, what="size")
        return start, size

    def _set_run_state(self, state: int) -> None:
        self.run_state = state
        if state == 2:
            self.optical_bench.set_continuous(self._play(periodic=True))
        else:
            self.optical_bench.set_continuous(None)

    def _play(self, periodic: bool) -> Play | None:
        ch = self.channels[1]
        if ch.waveform is None:
            return None
        w = self.waveforms[ch.waveform]
        if ch.output:
            volts = w.data.astype(np.float64) * (ch.amplitude_vpp / 2) + ch.offset_v
            marker1 = (w.markers & 0x40) != 0
        else:  # output relays open: the bench sees nothing
            volts = np.zeros(w.data.shape[0])
            marker1 = np.zeros(w.data.shape[0], dtype=bool)
        idle = ch.offset_v if ch.output else 0.0
        return Play(volts, marker1, self.sample_rate_hz, idle, periodic)

    def _playing(self, name: str) -> bool:
        return self.run_state != 0 and any(c.waveform == name for c in self.channels.values())

    # -- commands --------------------------------------------------------------
    def build(self) -> None:
        t = self.tree
        t.add("CLOCk:SRATe", set=self._srate_set, query=lambda r: nr3_awg(self.sample_rate_hz))
        t.add("WLISt:WAVeform:NEW", set=self._new)
        t.add(
            "WLISt:WAVeform:DATA",
            set=self._data_set,
            query=self._data_query,
            block_label=lambda n: f"#<{n // 4} float32>" if n % 4 == 0 else f"#<{n} bytes>",
        )
        t.add("WLISt:WAVeform:MARKer:DATA", set=self._marker_set, query=self._marker_query)
        t.add("WLISt:WAVeform:DELete", set=self._delete)
        t.add("WLISt:WAVeform:LENGth", query=self._length)
        t.add("WLISt:WAVeform:LMINimum", query=lambda r: str(LENGTH_MIN))
        t.add("WLISt:WAVeform:LMAXimum", query=lambda r: str(self.length_max))
        t.add("WLISt:WAVeform:GRANularity", query=lambda r: str(GRANULARITY))
        t.add("WLISt:LIST", query=self._list)
        t.add("WLISt:SIZE", query=lambda r: str(len(self.waveforms)))
        t.add("SOURce[n]:CASSet:WAVeform", set=self._casset)
        t.add("SOURce[n]:CASSet", query=self._casset_query)
        t.add(
            "SOURce[n]:VOLTage[:LEVel][:IMMediate]:OFFSet",
            set=self._offset_set,
            query=lambda r: nr3_awg(self._channel(r).offset_v),
        )
        t.add(
            "SOURce[n]:VOLTage[:LEVel][:IMMediate][:AMPLitude]",
            set=self._amplitude_set,
            query=lambda r: nr3_awg(self._channel(r).amplitude_vpp),
        )
        t.add("SOURce[n]:RMODe", set=self._rmode_set, query=self._rmode_query)
        t.add("SOURce[n]:TINPut", set=self._tinput_set, query=self._tinput_query)
        t.add("TRIGger[:SEQuence][:IMMediate]", set=self._trigger)
        t.add(
            "OUTPut[n][:STATe]",
            set=self._output_set,
            query=lambda r: "1" if self._channel(r).output else "0",
        )
        t.add("AWGControl:RUN[:IMMediate]", set=self._run)
        t.add("AWGControl:STOP[:IMMediate]", set=self._stop)
        t.add("AWGControl:RSTate", query=lambda r: str(self.run_state))
        t.add("SYSTem:ERRor[:NEXT]", query=self._error_next)
        t.add("SYSTem:ERRor:COUNt", query=lambda r: str(self.error_count()))
        t.add("SYSTem:ERRor:ALL", query=self._error_all)

    def _srate_set(self, r: Request) -> None:
        r.expect(1)
        self.sample_rate_hz = r.number(0, SRATE_MIN_HZ, SRATE_MAX_HZ, "HZ", what="sample rate")

    def _new(self, r: Request) -> None:
        r.expect(2, 3)
        name = r.string(0)
        size = r.integer(1, LENGTH_MIN, self.length_max, what="waveform size")
        if size > LENGTH_EMULATED_MAX:
            raise ScpiError(-223, f"the emulator holds at most {LENGTH_EMULATED_MAX} samples")
        if not name:
            raise ScpiError(-224, "empty waveform name")
        if name in self.waveforms:
            raise ScpiError(-221, f"waveform {name!r} already exists")
        self.waveforms[name] = Waveform(name, size)

    def _data_set(self, r: Request) -> None:
        r.expect(2, 4)
        wfm = self._waveform(r.string(0))
        block = r.block(len(r.params) - 1)
        r.params = r.params[:-1]
        start, size = self._range(r, wfm, 1)
        if len(block) % 4:
            raise ScpiError(-161, f"float32 block of {len(block)} bytes is not a multiple of 4")
        values = np.frombuffer(block, dtype="<f4")
        if size is None:
            size = values.shape[0]
        if values.shape[0] != size:
            raise ScpiError(-161, f"block holds {values.shape[0]} samples, size says {size}")
        if start + size > wfm.data.shape[0]:
            raise ScpiError(-222, f"samples {start}..{start + size - 1} beyond the waveform length")
        if not np.all(np.abs(values) <= 1.0):  # also catches NaN
            bad = int(np.flatnonzero(~(np.abs(values) <= 1.0))[0])
            raise ScpiError(-222, f"sample {start + bad} = {values[bad]} outside [-1, 1]")
        self.charge(self.timing.awg_commit(size))
        wfm.writes += 1
        if self.stale_waveform and wfm.writes > 1:
            return  # the fault: acknowledged, never applied
        wfm.data[start : start + size] = values

    def _data_query(self, r: Request) -> bytes:
        r.expect(1, 3)
        wfm = self._waveform(r.string(0))
        start, size = self._range(r, wfm, 1)
        end = wfm.data.shape[0] if size is None else start + size
        return ieee_block(wfm.data[start:end].astype("<f4").tobytes())

    def _marker_set(self, r: Request) -> None:
        r.expect(2, 4)
        wfm = self._waveform(r.string(0))
        block = r.block(len(r.params) - 1)
        r.params = r.params[:-1]
        start, size = self._range(r, wfm, 1)
        values = np.frombuffer(block, dtype=np.uint8)
        if size is None:
            size = values.shape[0]
        if values.shape[0] != size:
            raise ScpiError(-161, f"block holds {values.shape[0]} bytes, size says {size}")
        if start + size > wfm.markers.shape[0]:
            raise ScpiError(-222, f"samples {start}..{start + size - 1} beyond the waveform length")
        self.charge(self.timing.awg_commit(size))
        wfm.markers[start : start + size] = values & 0xC0

    def _marker_query(self, r: Request) -> bytes:
        r.expect(1, 3)
        wfm = self._waveform(r.string(0))
        start, size = self._range(r, wfm, 1)
        end = wfm.markers.shape[0] if size is None else start + size
        return ieee_block(wfm.markers[start:end].tobytes())

    def _delete(self, r: Request) -> None:
        r.expect(1)
        p = r.params[0]
        if p.kind == "text" and p.value.upper() == "ALL":
            names = list(self.waveforms)
        else:
            names = [self._waveform(r.string(0)).name]
        for name in names:
            if self._playing(name):
                self._set_run_state(0)  # as the instrument does: deleting stops the play
            for c in self.channels.values():
                if c.waveform == name:
                    c.waveform = None
            del self.waveforms[name]

    def _length(self, r: Request) -> str:
        r.expect(1)
        return str(self._waveform(r.string(0)).data.shape[0])

    def _list(self, r: Request) -> str:
        r.expect(0)
        return ",".join(f'"{n}"' for n in self.waveforms)

    def _casset(self, r: Request) -> None:
        r.expect(1)
        ch = self._channel(r)
        ch.waveform = self._waveform(r.string(0)).name
        if self.run_state == 2:
            self.optical_bench.set_continuous(self._play(periodic=True))

    def _casset_query(self, r: Request) -> str:
        ch = self._channel(r)
        return f'"{ch.waveform}"' if ch.waveform else '""'

    def _amplitude_set(self, r: Request) -> None:
        r.expect(1)
        ch = self._channel(r)
        ch.amplitude_vpp = r.number(0, AMPLITUDE_MIN_VPP, AMPLITUDE_MAX_VPP, "V", what="amplitude")

    def _offset_set(self, r: Request) -> None:
        r.expect(1)
        self._channel(r).offset_v = r.number(0, -OFFSET_MAX_V, OFFSET_MAX_V, "V", what="offset")

    def _rmode_set(self, r: Request) -> None:
        r.expect(1)
        self._channel(r).run_mode = r.choice(0, ["CONTinuous", "TRIGgered", "TCONtinuous"])

    def _rmode_query(self, r: Request) -> str:
        return {"CONTinuous": "CONT", "TRIGgered": "TRIG", "TCONtinuous": "TCON"}[
            self._channel(r).run_mode
        ]

    def _tinput_set(self, r: Request) -> None:
        r.expect(1)
        self._channel(r).trigger_input = r.choice(0, ["ATRigger", "BTRigger", "ITRigger"])

    def _tinput_query(self, r: Request) -> str:
        return {"ATRigger": "ATR", "BTRigger": "BTR", "ITRigger": "ITR"}[
            self._channel(r).trigger_input
        ]

    def _trigger(self, r: Request) -> None:
        r.expect(0, 1)
        source = r.choice(0, ["ATRigger", "BTRigger"]) if r.params else "ATRigger"
        ch = self.channels[1]
        if self.run_state != 1 or ch.run_mode == "CONTinuous" or ch.trigger_input != source:
            return  # the instrument ignores a trigger it is not waiting for
        play = self._play(periodic=False)
        if play is None:
            return
        self.plays += 1
        self.optical_bench.play(play)
        if ch.run_mode == "TCONtinuous":
            self._set_run_state(2)

    def _output_set(self, r: Request) -> None:
        r.expect(1)
        self._channel(r).output = r.boolean(0)
        if self.run_state == 2:
            self.optical_bench.set_continuous(self._play(periodic=True))

    def _run(self, r: Request) -> None:
        r.expect(0)
        if all(c.waveform is None for c in self.channels.values()):
            raise ScpiError(-221, "no waveform assigned to any channel")
        if self.channels[1].run_mode in ("TRIGgered", "TCONtinuous"):
            self._set_run_state(1)
        else:
            self._set_run_state(2)

    def _stop(self, r: Request) -> None:
        r.expect(0)
        self._set_run_state(0)

    def _error_next(self, r: Request) -> str:
        code, text = self.pop_error()
        return f'{code},"{text}"'

    def _error_all(self, r: Request) -> str:
        out = []
        while True:
            code, text = self.pop_error()
            out.append(f'{code},"{text}"')
            if code == 0:
                break
        return ",".join(out[:-1]) if len(out) > 1 else out[0]
