"""SCPI / IEEE 488.2 message handling shared by the emulated instruments.

What lives here:

* :func:`frame_message` finds the end of one program message in a byte
  buffer. The terminator is ``\\n`` except inside a quoted string or an
  IEEE 488.2 definite-length block (``#<n><len><bytes>``), which is skipped
  by its length, so a payload containing ``\\n`` or ``;`` stays intact.
* :func:`split_units` lexes a message into program message units (split at
  ``;``), each with its header and parameters (character data, numbers with
  suffixes, quoted strings, blocks).
* :class:`CommandTree` matches headers the SCPI way: case-insensitive,
  short or long form of each mnemonic (``WLIS`` or ``WLISt``, nothing in
  between), optional nodes (``[:IMMediate]``), numeric suffixes
  (``SOURce[n]`` optional, ``CH<x>`` required).
* :class:`ScpiInstrument` executes units against a tree, keeps the error /
  event queue and the standard event status register (``*ESR``), and
  implements the IEEE 488.2 common commands.

Errors use the standard SCPI codes and messages (SCPI-99, IEEE 488.2):
-100 class errors set ESR bit 5 (CME), -200 bit 4 (EXE), -300 bit 3 (DDE),
-400 bit 2 (QYE). A query that fails leaves nothing in the output buffer.
"""

from __future__ import annotations

import math
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .timing import TimingProfile

# --------------------------------------------------------------------------- errors

#: Standard SCPI error messages by code.
ERROR_MESSAGES: dict[int, str] = {
    0: "No error",
    -100: "Command error",
    -101: "Invalid character",
    -102: "Syntax error",
    -103: "Invalid separator",
    -104: "Data type error",
    -108: "Parameter not allowed",
    -109: "Missing parameter",
    -113: "Undefined header",
    -120: "Numeric data error",
    -131: "Invalid suffix",
    -141: "Invalid character data",
    -151: "Invalid string data",
    -160: "Block data error",
    -161: "Invalid block data",
    -200: "Execution error",
    -221: "Settings conflict",
    -222: "Data out of range",
    -223: "Too much data",
    -224: "Illegal parameter value",
    -300: "Device-specific error",
    -350: "Queue overflow",
    -363: "Input buffer overrun",
    -410: "Query INTERRUPTED",
    -420: "Query UNTERMINATED",
}

# ESR bits (IEEE 488.2 11.5.1.1)
ESR_OPC, ESR_QYE, ESR_DDE, ESR_EXE, ESR_CME, ESR_PON = 1, 4, 8, 16, 32, 128

ERROR_QUEUE_LENGTH = 32


class ScpiError(Exception):
    """An SCPI error raised by a handler; ``code`` is the standard code (e.g. -222)."""

    def __init__(self, code: int, detail: str = ""):
        self.code = code
        self.detail = detail
        super().__init__(self.text)

    @property
    def text(self) -> str:
        """The queue entry's message, ``"Data out of range; <detail>"``."""
        base = ERROR_MESSAGES.get(self.code, "Error")
        return f"{base}; {self.detail}" if self.detail else base


def esr_bit_for(code: int) -> int:
    """The ESR bit an error code sets (IEEE 488.2: CME, EXE, DDE, QYE); events (> 0) none."""
    if -199 <= code <= -100:
        return ESR_CME
    if -299 <= code <= -200:
        return ESR_EXE
    if -399 <= code <= -300:
        return ESR_DDE
    if -499 <= code <= -400:
        return ESR_QYE
    return 0


# --------------------------------------------------------------------------- framing

_SPECIAL = re.compile(rb"[\n\"'#]")


@dataclass
class Frame:
    """Result of :func:`frame_message`.

    ``end`` is the index of the terminating ``\\n`` (None if the message is
    not complete); ``block_end`` is where an incomplete block will end
    (None unless the buffer stops inside a block), so the caller can wait for
    that many bytes and time out if they never come.
    """

    end: int | None
    block_end: int | None = None


def frame_message(buf: bytes | bytearray, start: int = 0) -> Frame:
    """Find the end of the first program message in ``buf[start:]``.

    Blocks are skipped by length (IEEE 488.2 7.7.6); ``#0`` (indefinite
    length) runs to the next ``\\n``. Quoted strings are skipped, except that
    a ``\\n`` inside an unterminated string still ends the message.
    """
    p = start
    n = len(buf)
    while True:
        m = _SPECIAL.search(buf, p)
        if m is None:
            return Frame(None)
        i = m.start()
        c = buf[i]
        if c == 0x0A:  # \n
            return Frame(i)
        if c in (0x22, 0x27):  # quote
            q = buf.find(bytes((c,)), i + 1)
            nl = buf.find(b"\n", i + 1)
            if q < 0 or (0 <= nl < q):
                return Frame(nl if nl >= 0 else None)
            p = q + 1
            continue
        # '#'
        if i + 1 >= n:
            return Frame(None)
        d = buf[i + 1]
        if 0x31 <= d <= 0x39:  # '1'..'9'
            nd = d - 0x30
            if i + 2 + nd > n:
                return Frame(None, block_end=i + 2 + nd)
            digits = bytes(buf[i + 2 : i + 2 + nd])
            if not digits.isdigit():
                p = i + 2  # malformed; the lexer reports it
                continue
            end = i + 2 + nd + int(digits)
            if end > n:
                return Frame(None, block_end=end)
            p = end
            continue
        p = i + 1  # '#0' runs to the next newline; '#H1F' is a number


# --------------------------------------------------------------------------- lexing


@dataclass
class Param:
    """One parameter: ``kind`` is 'text' (numbers, mnemonics), 'str' or 'block'."""

    kind: str
    value: Any

    def log_text(self, block_label: Callable[[int], str] | None = None) -> str:
        """How the parameter appears in a command log (blocks abbreviated)."""
        if self.kind == "block":
            n = len(self.value)
            return block_label(n) if block_label else f"#<{n} bytes>"
        if self.kind == "str":
            return '"' + self.value.replace('"', '""') + '"'
        return str(self.value)


@dataclass
class Unit:
    """One program message unit: ``header`` (as sent), query flag, parameters."""

    header: str
    query: bool
    params: list[Param] = field(default_factory=list)
    error: ScpiError | None = None


_NONDECIMAL = re.compile(r"^#(?:[Hh][0-9A-Fa-f]+|[Qq][0-7]+|[Bb][01]+)$")
_HEADER = re.compile(rb"[:*]?[A-Za-z_][A-Za-z0-9_]*(?::[A-Za-z_][A-Za-z0-9_]*)*\??")
_WS = b" \t\r"


def _skip_ws(msg: bytes, i: int) -> int:
    n = len(msg)
    while i < n and msg[i] in _WS:
        i += 1
    return i


def _skip_unit(msg: bytes, i: int) -> int:
    """Index of the ';' ending the current unit (or len), skipping strings and blocks."""
    n = len(msg)
    while i < n:
        c = msg[i]
        if c == 0x3B:
            return i
        if c in (0x22, 0x27):
            q = msg.find(bytes((c,)), i + 1)
            i = n if q < 0 else q + 1
            continue
        if c == 0x23 and i + 1 < n and 0x31 <= msg[i + 1] <= 0x39:  # a block: skip its payload
            nd = msg[i + 1] - 0x30
            digits = msg[i + 2 : i + 2 + nd]
            if len(digits) == nd and digits.isdigit():
                i = i + 2 + nd + int(digits)
                continue
        i += 1
    return n


def split_units(msg: bytes) -> list[Unit]:
    """Lex one program message (terminator removed) into units.

    A lexical error marks its unit (``unit.error``) and lexing resumes at the
    next ``;``, as instruments do.
    """
    units: list[Unit] = []
    n = len(msg)
    i = 0
    while True:
        i = _skip_ws(msg, i)
        if i >= n:
            break
        if msg[i] == 0x3B:  # empty unit
            i += 1
            continue
        m = _HEADER.match(msg, i)
        if m is None:
            end = _skip_unit(msg, i)
            text = msg[i:end].decode("latin-1")
            units.append(Unit(text, False, error=ScpiError(-102, f"bad header {text!r}")))
            i = end + 1
            continue
        raw = m.group().decode("ascii")
        query = raw.endswith("?")
        unit = Unit(raw[:-1] if query else raw, query)
        units.append(unit)
        i = m.end()
        if i < n and msg[i] not in _WS and msg[i] != 0x3B:
            end = _skip_unit(msg, i)
            unit.error = ScpiError(-102, f"unexpected character after header {raw!r}")
            i = end + 1
            continue
        i = _skip_ws(msg, i)
        if i >= n or msg[i] == 0x3B:
            i += 1
            continue
        try:
            i = _lex_params(msg, i, unit.params)
        except ScpiError as e:
            unit.error = e
            i = _skip_unit(msg, i)
        i += 1
    return units


def _lex_params(msg: bytes, i: int, out: list[Param]) -> int:
    """Lex comma-separated parameters starting at ``i``; return the index of ';' or len."""
    n = len(msg)
    while True:
        i = _skip_ws(msg, i)
        if i >= n:
            raise ScpiError(-109, "missing parameter after ','") if out else ScpiError(-109)
        c = msg[i]
        if c in (0x22, 0x27):
            q = bytes((c,))
            j = i + 1
            parts = []
            while True:
                k = msg.find(q, j)
                if k < 0:
                    raise ScpiError(-151, "unterminated string")
                parts.append(msg[j:k])
                if k + 1 < n and msg[k + 1] == c:  # doubled quote
                    parts.append(q)
                    j = k + 2
                    continue
                i = k + 1
                break
            out.append(Param("str", b"".join(parts).decode("latin-1")))
        elif c == 0x23 and i + 1 < n and 0x30 <= msg[i + 1] <= 0x39:  # '#<digit>'
            nd = msg[i + 1] - 0x30
            if nd == 0:  # indefinite length: everything to the end of the message
                out.append(Param("block", msg[i + 2 :]))
                return n
            digits = msg[i + 2 : i + 2 + nd]
            if len(digits) < nd or not digits.isdigit():
                raise ScpiError(-161, "malformed block header")
            start = i + 2 + nd
            length = int(digits)
            if start + length > n:
                raise ScpiError(-161, f"block shorter than its header ({length} bytes)")
            out.append(Param("block", msg[start : start + length]))
            i = start + length
        elif c == 0x23:  # '#H1F', '#Q17', '#B101' numbers; anything else is a broken block
            j = i + 1
            while j < n and msg[j] not in b",;" and msg[j] not in _WS:
                j += 1
            text = msg[i:j].decode("latin-1")
            if not _NONDECIMAL.match(text):
                raise ScpiError(-161, f"malformed block header {text[:12]!r}")
            out.append(Param("text", text))
            i = j
        elif c in b",;":
            raise ScpiError(-109, "empty parameter")
        else:
            j = i
            while j < n and msg[j] not in b",;\"'":
                j += 1
            text = msg[i:j].decode("latin-1").rstrip(" \t\r")
            out.append(Param("text", text))
            i = j
        i = _skip_ws(msg, i)
        if i >= n or msg[i] == 0x3B:
            return i
        if msg[i] != 0x2C:
            raise ScpiError(-103, "expected ',' between parameters")
        i += 1


# --------------------------------------------------------------------------- values

_NUMBER = re.compile(r"^([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*([A-Za-z%]*)$")
_MULTIPLIERS = {
    "": 1.0,
    "EX": 1e18,
    "PE": 1e15,
    "T": 1e12,
    "G": 1e9,
    "MA": 1e6,
    "K": 1e3,
    "M": 1e-3,
    "U": 1e-6,
    "N": 1e-9,
    "P": 1e-12,
    "F": 1e-15,
    "A": 1e-18,
}


def parse_number(text: str, unit: str | None = None) -> float:
    """An NR1/NR2/NR3 number with an optional SCPI suffix (``25E9``, ``300mV``, ``12GHZ``).

    ``unit`` is the base unit allowed as suffix (``"V"``, ``"HZ"``, ``"S"``).
    As in SCPI, ``M`` is milli except in ``MHZ`` and ``MOHM`` (mega).
    """
    if _NONDECIMAL.match(text):  # IEEE 488.2 non-decimal numeric: #H1F, #Q17, #B101
        return float(int(text[2:], {"H": 16, "Q": 8, "B": 2}[text[1].upper()]))
    m = _NUMBER.match(text)
    if m is None:
        raise ScpiError(-104, f"not a number: {text!r}")
    value = float(m.group(1))
    suffix = m.group(2).upper()
    if not suffix:
        return value
    if unit is None:
        raise ScpiError(-131, f"no suffix allowed: {text!r}")
    u = unit.upper()
    if suffix == "MHZ" and u == "HZ":
        return value * 1e6
    if suffix == "MOHM" and u == "OHM":
        return value * 1e6
    if suffix.endswith(u) and suffix[: -len(u)] in _MULTIPLIERS:
        return value * _MULTIPLIERS[suffix[: -len(u)]]
    raise ScpiError(-131, f"invalid suffix in {text!r}")


def mnemonic_forms(mnemonic: str) -> tuple[str, str]:
    """Short and long form of a manual mnemonic: ``WAVeform`` -> ``("WAV", "WAVEFORM")``."""
    short = []
    for ch in mnemonic:
        if ch.islower():
            break
        short.append(ch)
    return "".join(short).upper(), mnemonic.upper()


def match_choice(text: str, choices: list[str]) -> str:
    """Match character data against manual mnemonics; return the matched mnemonic."""
    t = text.upper()
    for c in choices:
        s, long = mnemonic_forms(c)
        if t in (s, long):
            return c
    raise ScpiError(-224, f"{text!r} is not one of {', '.join(choices)}")


def nr3(x: float) -> str:
    """An NR3 response, engineering style as Tektronix instruments answer (``100.0000E-3``)."""
    if x == 0 or not math.isfinite(x):
        return "0.0E+0" if x == 0 else str(x)
    e = int(math.floor(math.log10(abs(x)) / 3) * 3)
    mant = x / 10**e
    if abs(mant) >= 999.99995:  # rounding pushed it to the next decade group
        e += 3
        mant = x / 10**e
    return f"{mant:.4f}E{e:+d}"


def nr3_awg(x: float) -> str:
    """An NR3 response as the AWG70000 answers (``2.5000000000E+10``)."""
    return f"{x:.10E}"


class BlockBytes(bytes):
    """A response part that is (or ends in) a binary block; fault injection can cut it."""


def ieee_block(payload: bytes) -> BlockBytes:
    """An IEEE 488.2 definite-length block ``#<n><len><payload>``."""
    length = str(len(payload)).encode()
    return BlockBytes(b"#" + str(len(length)).encode() + length + payload)


# --------------------------------------------------------------------------- requests


class Request:
    """What a handler gets: numeric suffixes, parameters, connection, helpers to read them."""

    __slots__ = ("suffixes", "params", "conn", "header")

    def __init__(self, suffixes: tuple[int, ...], params: list[Param], conn: Any, header: str):
        self.suffixes = suffixes
        self.params = params
        self.conn = conn
        self.header = header

    def expect(self, lo: int, hi: int | None = None) -> None:
        """Check the parameter count: -109 if too few, -108 if too many."""
        hi = lo if hi is None else hi
        if len(self.params) < lo:
            raise ScpiError(-109, f"{self.header} needs {lo} parameter(s)")
        if len(self.params) > hi:
            raise ScpiError(-108, f"{self.header} takes at most {hi} parameter(s)")

    def _text(self, i: int) -> str:
        if i >= len(self.params):
            raise ScpiError(-109, f"{self.header}: missing parameter {i + 1}")
        p = self.params[i]
        if p.kind != "text":
            raise ScpiError(-104, f"{self.header}: parameter {i + 1} must be numeric/character")
        return p.value

    def number(
        self,
        i: int,
        lo: float,
        hi: float,
        unit: str | None = None,
        default: float | None = None,
        what: str = "",
    ) -> float:
        """A number in [lo, hi]; MINimum/MAXimum/DEFault accepted; out of range is -222."""
        t = self._text(i)
        u = t.upper()
        if u in ("MIN", "MINIMUM"):
            return lo
        if u in ("MAX", "MAXIMUM"):
            return hi
        if u in ("DEF", "DEFAULT") and default is not None:
            return default
        x = parse_number(t, unit)
        if not math.isfinite(x) or x < lo or x > hi:
            label = what or self.header
            raise ScpiError(
                -222, f"{label} {t} outside [{lo:g}, {hi:g}]{' ' + unit if unit else ''}"
            )
        return x

    def integer(self, i: int, lo: int, hi: int, what: str = "") -> int:
        """An integer (NR1; NR2/NR3 rounded) in [lo, hi]; out of range is -222."""
        x = self.number(i, lo, hi, what=what)
        return int(round(x))

    def boolean(self, i: int) -> bool:
        """ON/OFF or a number (0 is false, anything else true)."""
        t = self._text(i).upper()
        if t == "ON":
            return True
        if t == "OFF":
            return False
        try:
            return round(parse_number(t)) != 0
        except ScpiError:
            raise ScpiError(-224, f"{self.header}: expected ON, OFF, 1 or 0, got {t!r}") from None

    def choice(self, i: int, choices: list[str]) -> str:
        """Character data matched against manual mnemonics (short or long form)."""
        return match_choice(self._text(i), choices)

    def string(self, i: int) -> str:
        """A quoted string parameter."""
        if i >= len(self.params):
            raise ScpiError(-109, f"{self.header}: missing parameter {i + 1}")
        p = self.params[i]
        if p.kind != "str":
            raise ScpiError(-104, f"{self.header}: parameter {i + 1} must be a quoted string")
        return p.value

    def block(self, i: int) -> bytes:
        """An IEEE 488.2 block parameter."""
        if i >= len(self.params):
            raise ScpiError(-109, f"{self.header}: missing block")
        p = self.params[i]
        if p.kind != "block":
            raise ScpiError(-104, f"{self.header}: parameter {i + 1} must be a block")
        return p.value


class Raw(str):
    """A query response that already carries its header (e.g. ``WFMOutpre?`` with HEADer ON)."""


# --------------------------------------------------------------------------- tree


@dataclass
class _Node:
    short: str
    long: str
    suffix: int  # 0 none, 1 optional, 2 required
    optional: bool


@dataclass
class Command:
    """A command of the tree: its pattern and handlers (either may be None)."""

    pattern: str
    nodes: list[_Node]
    set: Callable[[Request], None] | None
    query: Callable[[Request], Any] | None
    block_label: Callable[[int], str] | None


_NODE = re.compile(r"(\[)?:?([*A-Za-z_][A-Za-z0-9_]*?)(\[n\]|<[a-z]>)?(\])?$")
_TOKEN = re.compile(r"^(.*?)(\d*)$")


def _compile(pattern: str) -> list[_Node]:
    nodes = []
    # split on ':' but keep bracketed optional nodes like '[:LEVel]'
    parts = re.findall(r"\[:[^\]]+\]|[^:\[]+(?:\[n\]|<[a-z]>)?", pattern)
    for part in parts:
        m = _NODE.match(part)
        if m is None:
            raise ValueError(f"bad pattern {pattern!r} at {part!r}")
        optional = bool(m.group(1))
        name = m.group(2)
        suf = m.group(3)
        suffix = 0 if suf is None else (1 if suf == "[n]" else 2)
        short, long = mnemonic_forms(name)
        nodes.append(_Node(short, long, suffix, optional))
    return nodes


class CommandTree:
    """SCPI headers -> commands, with short/long forms, optional nodes and suffixes."""

    def __init__(self) -> None:
        self._commands: list[Command] = []
        self._cache: dict[tuple[str, ...], tuple[Command, tuple[int, ...], str] | None] = {}

    def add(
        self,
        pattern: str,
        set: Callable[[Request], None] | None = None,
        query: Callable[[Request], Any] | None = None,
        block_label: Callable[[int], str] | None = None,
    ) -> None:
        """Register ``pattern`` (manual notation: ``SOURce[n]:VOLTage[:LEVel]``, ``CH<x>``)."""
        self._commands.append(Command(pattern, _compile(pattern), set, query, block_label))
        self._cache.clear()

    def lookup(self, tokens: tuple[str, ...]) -> tuple[Command, tuple[int, ...], str] | None:
        """Match upper-case header tokens; return (command, suffixes, long header) or None."""
        hit = self._cache.get(tokens, False)
        if hit is not False:
            return hit  # type: ignore[return-value]
        result = None
        for cmd in self._commands:
            r = _match(cmd.nodes, 0, tokens, 0)
            if r is not None:
                suffixes, names = r
                result = (cmd, tuple(suffixes), ":".join(names))
                break
        self._cache[tokens] = result
        return result


def _match(
    nodes: list[_Node], ni: int, tokens: tuple[str, ...], ti: int
) -> tuple[list[int], list[str]] | None:
    if ni == len(nodes):
        return ([], []) if ti == len(tokens) else None
    node = nodes[ni]
    if ti < len(tokens):
        tok = tokens[ti]
        ok = False
        suffix_value = None
        if tok == node.short or tok == node.long:
            ok = True
        elif node.suffix:
            m = _TOKEN.match(tok)
            base, digits = m.group(1), m.group(2)
            if digits and (base == node.short or base == node.long):
                ok = True
                suffix_value = int(digits)
        if ok and node.suffix == 2 and suffix_value is None:
            ok = False
        if ok:
            rest = _match(nodes, ni + 1, tokens, ti + 1)
            if rest is not None:
                sufs, names = rest
                name = node.long + (str(suffix_value) if suffix_value is not None else "")
                if node.suffix:
                    sufs = [suffix_value if suffix_value is not None else 1] + sufs
                return sufs, [name] + names
    if node.optional:
        rest = _match(nodes, ni + 1, tokens, ti)
        if rest is not None:
            sufs, names = rest
            return ([1] + sufs if node.suffix else sufs), names
    return None


# --------------------------------------------------------------------------- instrument


class ScpiInstrument:
    """Base of an emulated instrument: a command tree, status, error queue, common commands.

    Subclasses register their commands in :meth:`build` and may override
    :meth:`reset` (``*RST``), :meth:`operation_pending` and :meth:`wait_complete`
    (``*OPC?``/``*WAI`` semantics). All state is guarded by ``self.lock``; the
    condition ``self.changed`` is notified when a pending operation completes.

    Errors: the AWG style reads them with ``SYSTem:ERRor[:NEXT]?``; the scope
    style (``events_need_esr = True``) makes them visible to ``EVMsg?`` /
    ``ALLEv?`` only after ``*ESR?`` has been read, as Tektronix scopes do.
    """

    idn = "EMULATOR,NONE,0,0"
    options = "0"
    events_need_esr = False
    supports_header = False

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.changed = threading.Condition(self.lock)
        self.tree = CommandTree()
        self.esr = ESR_PON
        self.ese = 0
        self.sre = 0
        self._errors: list[list[Any]] = []  # [code, text, visible]
        self.header_on = False
        self.verbose = True
        self._opc_armed = False
        #: The timing model (:mod:`.timing`); handlers charge their operation's time to it.
        self.timing = TimingProfile()
        self._charged_s = 0.0
        self._add_common()
        self.build()

    # -- to override -------------------------------------------------------
    def build(self) -> None:
        """Register the instrument's commands on ``self.tree``."""

    def reset(self) -> None:
        """``*RST``: default settings."""

    def operation_pending(self) -> bool:
        """Whether an overlapped operation (an acquisition) is still running."""
        return False

    def wait_complete(self, conn: Any) -> None:
        """Block until no operation is pending (``*OPC?``, ``*WAI``); lock held on entry."""
        while self.operation_pending():
            self.changed.wait(0.05)
            if conn is not None and conn.gone():
                raise ConnectionAbortedError("client went away during *OPC?")

    def power_on(self) -> None:
        """Power-on state: defaults, empty queues, PON set."""
        with self.lock:
            self.reset()
            self._errors.clear()
            self.esr = ESR_PON
            self.ese = self.sre = 0
            self._opc_armed = False
            self.on_power_on()

    def on_power_on(self) -> None:
        """Extra power-on behaviour (e.g. the scope's event queue entry)."""

    # -- timing --------------------------------------------------------------
    def charge(self, seconds: float) -> None:
        """Add an operation's modelled time to the message being handled (lock held)."""
        self._charged_s += seconds

    def take_charge(self) -> float:
        """The time charged since the last call, s (read by the server after each message)."""
        with self.lock:
            charged, self._charged_s = self._charged_s, 0.0
        return charged

    # -- status ------------------------------------------------------------
    def push_error(self, code: int, text: str | None = None) -> None:
        """Queue an error (or event) and set its ESR bit; a full queue ends in -350."""
        with self.lock:
            if text is None:
                text = ERROR_MESSAGES.get(code, "Error")
            self.esr |= esr_bit_for(code)
            if len(self._errors) >= ERROR_QUEUE_LENGTH:
                self._errors[-1] = [-350, ERROR_MESSAGES[-350], not self.events_need_esr]
                return
            self._errors.append([code, text, not self.events_need_esr])

    def pop_error(self) -> tuple[int, str]:
        """Next visible error, or (0, "No error")."""
        for i, e in enumerate(self._errors):
            if e[2]:
                del self._errors[i]
                return e[0], e[1]
        return 0, ERROR_MESSAGES[0]

    def error_count(self) -> int:
        """Number of visible entries in the queue."""
        return sum(1 for e in self._errors if e[2])

    def operation_completed(self) -> None:
        """Called (lock held) when a pending operation finishes: ``*OPC`` bit, waiters."""
        if self._opc_armed and not self.operation_pending():
            self._opc_armed = False
            self.esr |= ESR_OPC
            self.on_opc_event()
        self.changed.notify_all()

    def on_opc_event(self) -> None:
        """Hook for instruments that also queue an event when ``*OPC`` completes."""

    # -- execution ---------------------------------------------------------
    def execute(self, msg: bytes, conn: Any = None) -> tuple[list[bytes], str]:
        """Run one program message; return the response parts and the log text."""
        units = split_units(msg)
        parts: list[bytes] = []
        log: list[str] = []
        path: tuple[str, ...] = ()
        with self.lock:
            for unit in units:
                text, path = self._run_unit(unit, path, conn, parts)
                log.append(text)
        return parts, ";".join(log)

    def _run_unit(
        self, unit: Unit, path: tuple[str, ...], conn: Any, parts: list[bytes]
    ) -> tuple[str, tuple[str, ...]]:
        header = unit.header
        q = "?" if unit.query else ""
        if unit.error is not None:
            self.push_error(unit.error.code, unit.error.text)
            return header + q + _log_params(unit.params, None), path
        if header.startswith("*"):
            tokens: tuple[str, ...] = (header.upper(),)
            new_path = path
        else:
            own = tuple(header.lstrip(":").upper().split(":"))
            tokens = own if header.startswith(":") else path + own
            new_path = tokens[:-1]
        found = self.tree.lookup(tokens)
        cmd = found[0] if found else None
        text = header + q + _log_params(unit.params, cmd.block_label if cmd else None)
        if found is None:
            self.push_error(-113, f"{ERROR_MESSAGES[-113]}; Command not found: {header}{q}")
            return text, path
        cmd, suffixes, long_header = found
        handler = cmd.query if unit.query else cmd.set
        if handler is None:
            kind = "query" if unit.query else "command"
            self.push_error(-113, f"{ERROR_MESSAGES[-113]}; no such {kind}: {header}{q}")
            return text, new_path
        req = Request(suffixes, unit.params, conn, header + q)
        try:
            result = handler(req)
        except ScpiError as e:
            self.push_error(e.code, e.text)
            return text, new_path
        if unit.query and result is not None:
            parts.append(self._format(result, long_header, cmd, tokens))
        return text, new_path

    def _format(
        self, result: Any, long_header: str, cmd: Command, tokens: tuple[str, ...]
    ) -> bytes:
        if isinstance(result, Raw) or long_header.startswith("*") or not self.header_on:
            return result if isinstance(result, bytes) else str(result).encode("latin-1")
        head = ":" + (long_header if self.verbose else _short_header(cmd, tokens))
        if isinstance(result, bytes):
            return BlockBytes(head.encode() + b" " + result)
        return f"{head} {result}".encode("latin-1")

    # -- common commands ---------------------------------------------------
    def _add_common(self) -> None:
        t = self.tree

        def idn(r: Request) -> str:
            r.expect(0)
            return self.idn

        def rst(r: Request) -> None:
            r.expect(0)
            self.reset()
            self.changed.notify_all()

        def cls(r: Request) -> None:
            r.expect(0)
            self._errors.clear()
            self.esr = 0
            self._opc_armed = False

        def opc_set(r: Request) -> None:
            r.expect(0)
            if self.operation_pending():
                self._opc_armed = True
            else:
                self.esr |= ESR_OPC
                self.on_opc_event()

        def opc_query(r: Request) -> str:
            r.expect(0)
            self.wait_complete(r.conn)
            return "1"

        def wai(r: Request) -> None:
            r.expect(0)
            self.wait_complete(r.conn)

        def esr_query(r: Request) -> str:
            r.expect(0)
            value = self.esr
            self.esr = 0
            for e in self._errors:  # Tektronix: events become readable after *ESR?
                e[2] = True
            return str(value)

        def ese_set(r: Request) -> None:
            r.expect(1)
            self.ese = r.integer(0, 0, 255)

        def sre_set(r: Request) -> None:
            r.expect(1)
            self.sre = r.integer(0, 0, 255)

        def stb(r: Request) -> str:
            r.expect(0)
            value = 0
            if self._errors:
                value |= 4  # error/event queue not empty
            if self.esr & self.ese:
                value |= 32
            return str(value)

        t.add("*IDN", query=idn)
        t.add("*RST", set=rst)
        t.add("*CLS", set=cls)
        t.add("*OPC", set=opc_set, query=opc_query)
        t.add("*WAI", set=wai)
        t.add("*ESR", query=esr_query)
        t.add("*ESE", set=ese_set, query=lambda r: str(self.ese))
        t.add("*SRE", set=sre_set, query=lambda r: str(self.sre))
        t.add("*STB", query=stb)
        t.add("*TST", query=lambda r: "0")
        t.add("*OPT", query=lambda r: self.options)


def _log_params(params: list[Param], block_label: Callable[[int], str] | None) -> str:
    if not params:
        return ""
    return " " + ",".join(p.log_text(block_label) for p in params)


def _short_header(cmd: Command, tokens: tuple[str, ...]) -> str:
    # VERBose OFF: short forms of the typed nodes (suffixes kept)
    out = []
    for tok in tokens:
        m = _TOKEN.match(tok)
        base, digits = m.group(1), m.group(2)
        for node in cmd.nodes:
            if base in (node.short, node.long) or tok in (node.short, node.long):
                out.append(node.short + (digits if base != tok else ""))
                break
        else:
            out.append(tok)
    return ":".join(out)
