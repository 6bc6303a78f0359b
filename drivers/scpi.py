"""A small SCPI instrument base over PyVISA, with declarative validated settings.

Every instrument setting is one descriptor (:func:`control`, :func:`measurement`,
:func:`setting`) that ties the SCPI strings, a strict validator and a docstring
together, in the spirit of PyMeasure's ``Instrument.control``. Docstrings start
with Control/Get/Set/Measure and end with ``(type, unit, range)``; a meta-test
checks every descriptor of every driver.

Transport rules, true for VXI-11 (``TCPIP0::host::inst0::INSTR``), HiSLIP and
raw sockets (``TCPIP0::host::port::SOCKET``) with any VISA library:

- write and read termination are ``"\\n"`` (a raw socket has no END
  indicator, so without a read termination a read only ends by timeout);
- on a pyvisa-py SOCKET session TCP_NODELAY is set on the session's own
  socket (``visalib.sessions[session].interface``): pyvisa-py leaves Nagle's
  algorithm on and rejects ``VI_ATTR_TCPIP_NODELAY``, and with Nagle on a
  write followed by a query waits for the peer's delayed ACK (tens of ms);
  with another VISA library the VISA attribute is set instead;
- every wait has a ``time.monotonic()`` deadline and raises
  :class:`InstrumentTimeout` (a ``TimeoutError``) when it passes;
- an error the instrument reports raises :class:`ScpiError` carrying the
  instrument's own message text; a broken transport raises
  :class:`ConnectionLost`. Both are :class:`labrl.errors.InstrumentError`.

A query abandoned mid-read (its reply timed out, or Ctrl-C/SIGTERM arrived
while waiting) leaves a reply owed: the instrument still sends it, and the
next read would take it for its own answer. On a VXI-11 or HiSLIP session
the next I/O first sends a device clear (``viClear``: the instrument drops
its input and output queues); a raw socket has no device clear, so the next
query reads and drops the owed replies before its own. A session whose
transport failed, or whose write or block read was cut off mid-message, is
*broken* (``is_broken``): only a fresh session (:meth:`reopen_session`) can
talk to the instrument again.

``shutdown()`` puts the hardware in a safe state (subclasses override it);
``close()`` only releases the VISA session and is safe to call twice. The
context manager calls both.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
import socket
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pyvisa
import pyvisa.util
from pyvisa import constants as vc

from labrl.errors import InstrumentError

log = logging.getLogger(__name__)

__all__ = [
    "Channel",
    "ConnectionLost",
    "InstrumentTimeout",
    "ScpiError",
    "ScpiInstrument",
    "StrictDiscreteSet",
    "StrictRange",
    "WrongInstrument",
    "control",
    "measurement",
    "setting",
    "strict_discrete_set",
    "strict_range",
]


# ---------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------
class ScpiError(InstrumentError):
    """The instrument reported an error (error queue / event queue); not retried.

    Attributes:
        instrument: name of the instrument.
        messages: the instrument's error entries, e.g. ``['-222,"Data out of range"']``.
    """

    def __init__(self, instrument: str, messages: list[str], context: str = ""):
        self.instrument = instrument
        self.messages = list(messages)
        where = f" after {context}" if context else ""
        super().__init__(f"{instrument} reported an SCPI error{where}: {'; '.join(messages)}")


class ConnectionLost(InstrumentError):
    """The transport failed (refused, reset, closed); retried by the backend."""


class InstrumentTimeout(InstrumentError, TimeoutError):
    """A reply or a state did not come before its deadline; retried by the backend."""


class WrongInstrument(InstrumentError):
    """``*IDN?`` names another instrument than the driver is for."""


# ---------------------------------------------------------------------------
# Validators: strict, never clamp (a clamp sends a value nobody asked for)
# ---------------------------------------------------------------------------
def _fmt(x: float) -> str:
    return f"{x:g}"


@dataclass(frozen=True)
class StrictRange:
    """Accept a real number in ``[low, high]``; anything else raises ``ValueError``.

    Attributes:
        low, high: bounds, inclusive, in ``unit``.
        unit: unit named in the error message.
        integer: require an integral value (returned as ``int``).
    """

    low: float
    high: float
    unit: str = ""
    integer: bool = False

    def __call__(self, value: Any, name: str = "value") -> float | int:
        unit = f" {self.unit}" if self.unit else ""
        bounds = f"{_fmt(self.low)} to {_fmt(self.high)}{unit}"
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValueError(f"{name}: {value!r} is not a number (expected {bounds})")
        x = float(value)
        if not math.isfinite(x) or not (self.low <= x <= self.high):
            raise ValueError(f"{name}: {_fmt(x)}{unit} is out of range {bounds}")
        if self.integer:
            if x != int(x):
                raise ValueError(f"{name}: {value!r} is not an integer (expected {bounds})")
            return int(x)
        return x

    def describe(self) -> str:
        """The range as docstrings write it, e.g. ``0.25 to 0.5``."""
        return f"{_fmt(self.low)} to {_fmt(self.high)}"


@dataclass(frozen=True)
class StrictDiscreteSet:
    """Accept one of ``values``; strings match case-insensitively, on SCPI short or long form.

    ``values`` maps each accepted Python value to the SCPI token sent. For
    strings the key is the long form with the short form in capitals
    (``"TRIGgered"``), so ``"trig"``, ``"TRIGGERED"`` and ``"Triggered"`` all
    pass and ``"TRIGgered"`` is sent.
    """

    values: tuple[Any, ...]
    unit: str = ""

    def __call__(self, value: Any, name: str = "value") -> Any:
        for v in self.values:
            if isinstance(v, str) and isinstance(value, str):
                if _scpi_token_matches(value, v):
                    return v
            elif type(v) is type(value) and v == value:
                return v
        raise ValueError(f"{name}: {value!r} is not one of {self.describe()}")

    def describe(self) -> str:
        """The set as docstrings write it, e.g. ``CONTinuous or TRIGgered``."""
        shown = [str(v) for v in self.values]
        return shown[0] if len(shown) == 1 else ", ".join(shown[:-1]) + " or " + shown[-1]


def _scpi_token_matches(text: str, keyword: str) -> bool:
    """True when ``text`` is the short or long form of ``keyword`` (e.g. ``TRIGgered``)."""
    short = "".join(c for c in keyword if not c.islower())
    t = text.strip().upper()
    return t == keyword.upper() or t == short.upper()


def strict_range(low: float, high: float, unit: str = "", integer: bool = False) -> StrictRange:
    """A :class:`StrictRange` validator (PyMeasure's ``strict_range``)."""
    return StrictRange(low, high, unit, integer)


def strict_discrete_set(values: Iterable[Any], unit: str = "") -> StrictDiscreteSet:
    """A :class:`StrictDiscreteSet` validator (PyMeasure's ``strict_discrete_set``)."""
    return StrictDiscreteSet(tuple(values), unit)


# ---------------------------------------------------------------------------
# Descriptors
# ---------------------------------------------------------------------------
def _parse_bool(reply: str) -> bool:
    t = reply.strip().upper()
    if t in {"1", "ON"}:
        return True
    if t in {"0", "OFF"}:
        return False
    raise InstrumentError(f"expected a boolean reply (1/0/ON/OFF), got {reply!r}")


def _parse_int(reply: str) -> int:
    return int(float(reply.strip()))


def _parse_float(reply: str) -> float:
    return float(reply.strip())


def _parse_str(reply: str) -> str:
    return reply.strip().strip('"')


_PARSERS: dict[type, Callable[[str], Any]] = {
    bool: _parse_bool,
    int: _parse_int,
    float: _parse_float,
    str: _parse_str,
}


def _format_value(value: Any) -> str:
    if isinstance(value, bool):
        return "ON" if value else "OFF"
    if isinstance(value, float):
        return f"{value:.12g}"
    return str(value)


class Control:
    """One instrument setting: SCPI strings + validator + docstring (use :func:`control`).

    Command templates may hold ``{value}`` and any field the owner's
    ``_scpi_fields()`` provides (``{ch}`` for a channel). A set validates
    first (``ValueError`` names value, bounds and unit, and nothing is
    sent), then writes. A get queries and parses the reply as ``kind``;
    with a :class:`StrictDiscreteSet` the reply is mapped back onto the set.
    """

    def __init__(
        self,
        get_command: str | None,
        set_command: str | None,
        docstring: str,
        *,
        kind: type = float,
        validator: Callable[[Any, str], Any] | None = None,
        check_set_errors: bool = False,
    ):
        self.get_command = get_command
        self.set_command = set_command
        self.kind = kind
        self.validator = validator
        self.check_set_errors = check_set_errors
        self.__doc__ = docstring
        self.name = "<control>"

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        if obj is None:
            return self
        if self.get_command is None:
            raise AttributeError(f"{self.name} is write-only")
        reply = obj.ask(self.get_command.format(**obj._scpi_fields()))
        value = _PARSERS[self.kind](reply)
        if isinstance(self.validator, StrictDiscreteSet) and isinstance(value, str):
            for v in self.validator.values:
                if isinstance(v, str) and _scpi_token_matches(value, v):
                    return v
        return value

    def __set__(self, obj: Any, value: Any) -> None:
        if self.set_command is None:
            raise AttributeError(f"{self.name} is read-only")
        pre = getattr(obj, "_before_set", None)
        if pre is not None:  # e.g. a safety limit, checked before the instrument's range
            pre(self.name, value)
        checked = self.validator(value, self.name) if self.validator else value
        obj.write(self.set_command.format(value=_format_value(checked), **obj._scpi_fields()))
        post = getattr(obj, "_after_set", None)
        if post is not None:
            post(self.name, checked)
        if self.check_set_errors:
            obj.check_errors(context=f"setting {self.name} to {checked!r}")


def control(
    get_command: str | None,
    set_command: str | None,
    docstring: str,
    *,
    kind: type = float,
    validator: Callable[[Any, str], Any] | None = None,
    check_set_errors: bool = False,
) -> Control:
    """A read-write setting (PyMeasure's ``Instrument.control``)."""
    return Control(
        get_command,
        set_command,
        docstring,
        kind=kind,
        validator=validator,
        check_set_errors=check_set_errors,
    )


def measurement(get_command: str, docstring: str, *, kind: type = float) -> Control:
    """A read-only value (PyMeasure's ``Instrument.measurement``)."""
    return Control(get_command, None, docstring, kind=kind)


def setting(
    set_command: str,
    docstring: str,
    *,
    validator: Callable[[Any, str], Any] | None = None,
    kind: type = str,
) -> Control:
    """A write-only setting (PyMeasure's ``Instrument.setting``)."""
    return Control(None, set_command, docstring, kind=kind, validator=validator)


# ---------------------------------------------------------------------------
# VISA resource managers: one per library, shared (creating one is slow)
# ---------------------------------------------------------------------------
_managers: dict[str, pyvisa.ResourceManager] = {}


def resource_manager(visa_library: str = "@py") -> pyvisa.ResourceManager:
    """The shared ResourceManager of ``visa_library`` (``"@py"``, ``"@ivi"``, a path).

    PyVISA hands out one ResourceManager per library, so anyone's ``close()``
    closes it for every user: a closed one is replaced by a new one.
    """
    rm = _managers.get(visa_library)
    if rm is not None:
        try:
            rm.session  # noqa: B018 - raises InvalidSession once closed
        except pyvisa.errors.InvalidSession:
            rm = None
    if rm is None:
        try:
            rm = pyvisa.ResourceManager(visa_library)
        except (OSError, ValueError, pyvisa.errors.Error) as exc:
            raise InstrumentError(f"cannot load VISA library {visa_library!r}: {exc}") from exc
        _managers[visa_library] = rm
    return rm


def is_socket_resource(resource: str) -> bool:
    """True for a raw-socket VISA resource, ``TCPIP[n]::host::port::SOCKET``."""
    return resource.strip().upper().endswith("::SOCKET")


def session_socket(res: Any) -> socket.socket | None:
    """The ``socket.socket`` of a pyvisa-py SOCKET session (its ``interface``), else None."""
    sessions = getattr(res.visalib, "sessions", None)
    if isinstance(sessions, dict):
        sock = getattr(sessions.get(res.session), "interface", None)
        if isinstance(sock, socket.socket):
            return sock
    return None


def set_tcp_nodelay(res: Any) -> bool:
    """Switch Nagle's algorithm off on a SOCKET session; True if it is off afterwards.

    pyvisa-py's TCPIPSocketSession keeps its ``socket.socket`` as
    ``interface`` and rejects the VISA attribute, so the option is set on that
    socket; other VISA libraries take ``VI_ATTR_TCPIP_NODELAY``.
    """
    sock = session_socket(res)
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
    try:
        res.set_visa_attribute(vc.VI_ATTR_TCPIP_NODELAY, vc.VI_TRUE)
        return True
    except (pyvisa.errors.Error, NotImplementedError, AttributeError):
        return False


_TRANSPORT_ERRORS = (OSError, pyvisa.errors.Error, ValueError, AttributeError)

#: Longest text before a block's ``#`` (a response header such as ``:CURVE ``).
_BLOCK_PREFIX_MAX = 256


def read_block(res: Any, datatype: str, is_big_endian: bool) -> np.ndarray:
    """Read one IEEE 488.2 definite-length block reply (and its termination) as an array.

    The body is read in one ``read_bytes`` of its known length with the
    termination character off: binary data holds ``0x0A`` bytes, and with it
    on pyvisa-py's socket read returns at each one (hundreds of reads and
    buffer copies for a 100 kB record). An indefinite block (``#0``) is read
    up to the termination character.
    """
    prefix = b""
    while (c := res.read_bytes(1)) != b"#":
        prefix += c
        if len(prefix) > _BLOCK_PREFIX_MAX or c == b"\n":
            raise ValueError(f"no block in the reply {prefix[:40]!r}")
    digits = res.read_bytes(1)
    if not digits.isdigit():
        raise ValueError(f"bad block header #{digits!r}")
    if digits == b"0":
        body = res.read_raw()
        body = body[:-1] if body.endswith(b"\n") else body
    else:
        size_text = res.read_bytes(int(digits))
        if not size_text.isdigit():
            raise ValueError(f"bad block length {size_text!r}")
        size = int(size_text)
        term = res.read_termination
        res.read_termination = None
        try:
            body = res.read_bytes(size, chunk_size=max(size, 1)) if size else b""
        finally:
            res.read_termination = term
        end = res.read_bytes(1)
        if end != b"\n":
            raise ValueError(f"block of {size} bytes not followed by its termination ({end!r})")
    dtype = np.dtype(datatype).newbyteorder(">" if is_big_endian else "<")
    return np.frombuffer(body, dtype=dtype).copy()


# ---------------------------------------------------------------------------
# Instrument base
# ---------------------------------------------------------------------------
class ScpiInstrument:
    """An SCPI instrument on one VISA session.

    Args:
        resource: VISA resource string, e.g. ``TCPIP0::192.0.2.10::inst0::INSTR``
            or ``TCPIP0::127.0.0.1::4000::SOCKET``.
        visa_library: PyVISA backend, ``"@py"`` (pyvisa-py, default) or ``"@ivi"``.
        timeout_s: VISA I/O timeout, s.
        name: name used in logs and errors (default: the model).

    Subclasses set ``model`` (the ``*IDN?`` model field it must report),
    implement :meth:`check_errors` and :meth:`shutdown`.
    """

    #: The model field of ``*IDN?`` this driver is for (e.g. ``"AWG70002A"``).
    model: ClassVar[str] = ""
    #: Manufacturer field of ``*IDN?`` (compared case-insensitively).
    manufacturer: ClassVar[str] = "TEKTRONIX"

    def __init__(
        self,
        resource: str,
        *,
        visa_library: str = "@py",
        timeout_s: float = 2.0,
        name: str | None = None,
    ):
        if not (timeout_s > 0 and math.isfinite(timeout_s)):
            raise ValueError(f"timeout_s: {timeout_s!r} s must be a positive number")
        self.resource = resource
        self.visa_library = visa_library
        self.timeout_s = float(timeout_s)
        self.name = name or self.model or type(self).__name__
        self.idn: str = ""
        self.nodelay: bool = False
        self._res: Any = None
        self._identified = False
        #: Replies of abandoned queries the instrument may still send on this session.
        self._owed_replies = 0
        self._broken = False
        self._debug = log.isEnabledFor(logging.DEBUG)

    # -- lifecycle -------------------------------------------------------
    @property
    def is_open(self) -> bool:
        """True while a VISA session is open."""
        return self._res is not None

    @property
    def is_broken(self) -> bool:
        """True when the session's transport failed or a message was cut off mid-way."""
        return self._broken

    @property
    def owed_replies(self) -> int:
        """Replies of abandoned queries the instrument may still send on this session."""
        return self._owed_replies

    def open(self) -> None:
        """Open the session, set terminations and TCP_NODELAY, check ``*IDN?``, send ``*CLS``.

        Idempotent. Raises :class:`WrongInstrument` when ``*IDN?`` names
        another model, :class:`ConnectionLost` when nothing answers.
        """
        if self._res is not None and self._identified:
            return
        if self._res is None:
            self._open_session()
        try:
            self.idn = self.ask("*IDN?")
            self._check_identity(self.idn)
            self.write("*CLS")
        except BaseException:
            self.close()
            raise
        self._identified = True
        log.info("%s: opened %s (%s)", self.name, self.resource, self.idn)

    def reopen_session(self) -> None:
        """Close the session and open a fresh one without sending anything.

        For a safe shutdown, whose first message must be the one that makes
        the instrument safe: no ``*IDN?`` or ``*CLS`` goes before it.
        """
        self.close()
        self._open_session()

    def _open_session(self) -> None:
        rm = resource_manager(self.visa_library)
        try:
            res = rm.open_resource(
                self.resource,
                open_timeout=int(self.timeout_s * 1000),
                timeout=int(self.timeout_s * 1000),
            )
        except _TRANSPORT_ERRORS as exc:
            raise ConnectionLost(f"{self.name}: cannot open {self.resource}: {exc}") from exc
        except Exception as exc:  # pyvisa-py raises a bare Exception on refused sockets
            raise ConnectionLost(f"{self.name}: cannot open {self.resource}: {exc}") from exc
        self._res = res
        self._identified = False
        self._owed_replies = 0
        self._broken = False
        try:
            res.write_termination = "\n"
            res.read_termination = "\n"
            if is_socket_resource(self.resource):
                self.nodelay = set_tcp_nodelay(res)
        except BaseException:
            self.close()
            raise
        self._debug = log.isEnabledFor(logging.DEBUG)

    def device_clear(self) -> None:
        """Send a device clear (``viClear``) on a VXI-11 or HiSLIP session; no owed replies after.

        A raw socket has no device clear: there this does nothing, and owed
        replies are read and dropped by the next query.
        """
        res = self._session("device clear")
        if is_socket_resource(self.resource):
            return
        try:
            res.clear()
        except _TRANSPORT_ERRORS as exc:
            self._broken = True
            raise self._transport_error(exc, "device clear") from exc
        except BaseException:
            self._broken = True
            raise
        self._owed_replies = 0

    def _check_identity(self, idn: str) -> None:
        fields = [f.strip() for f in idn.split(",")]
        maker = fields[0].upper() if fields else ""
        model = fields[1].upper() if len(fields) > 1 else ""
        if self.model and (model != self.model.upper() or maker != self.manufacturer.upper()):
            raise WrongInstrument(
                f"{self.resource} answered *IDN? with {idn!r}: this is not a "
                f"{self.manufacturer} {self.model}, so the {type(self).__name__} driver refuses "
                f"it; check the resource address"
            )

    def close(self) -> None:
        """Release the VISA session (no instrument state is changed). Safe to call twice."""
        res, self._res = self._res, None
        self._identified = False
        if res is None:
            return
        try:
            res.close()
        except Exception as exc:  # a dead socket may fail to close; the session is gone anyway
            log.debug("%s: close failed: %s", self.name, exc)

    def shutdown(self) -> None:  # noqa: B027 - instruments without outputs need nothing
        """Put the instrument in a safe state (outputs off). Subclasses override."""

    def __enter__(self) -> ScpiInstrument:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.shutdown()
        except Exception as err:
            log.error("%s: shutdown failed: %s", self.name, err)
        finally:
            self.close()

    # -- I/O -------------------------------------------------------------
    def _scpi_fields(self) -> dict[str, Any]:
        return {}

    def _session(self, what: str) -> Any:
        if self._res is None:
            raise ConnectionLost(f"{self.name}: not connected ({what})")
        return self._res

    def _transport_error(self, exc: BaseException, what: str) -> InstrumentError:
        if (
            isinstance(exc, pyvisa.errors.VisaIOError)
            and exc.error_code == vc.StatusCode.error_timeout
        ):
            return InstrumentTimeout(
                f"{self.name}: no reply within {self._res.timeout / 1000 if self._res else '?'} s "
                f"to {what}"
            )
        return ConnectionLost(f"{self.name}: connection lost during {what}: {exc}")

    def _settle(self, what: str) -> Any:
        """The session, device-cleared first when it owes replies and can be cleared."""
        res = self._session(what)
        if self._owed_replies and not is_socket_resource(self.resource):
            self.device_clear()
        return res

    def _send(self, res: Any, command: str, what: str) -> None:
        try:
            res.write(command)
        except _TRANSPORT_ERRORS as exc:
            self._broken = True  # how much of the message left is unknown
            raise self._transport_error(exc, what) from exc
        except BaseException:
            self._broken = True
            raise

    def _read_line(self, res: Any, what: str) -> str:
        """The reply to the last query, after dropping the replies owed on a raw socket."""
        try:
            while self._owed_replies:
                late = res.read()
                self._owed_replies -= 1
                log.debug("%s: dropped a late reply %r", self.name, late)
            return res.read()
        except BaseException as exc:
            self._owed_replies += 1  # this query's reply may still come
            if isinstance(exc, _TRANSPORT_ERRORS):
                err = self._transport_error(exc, what)
                if isinstance(err, ConnectionLost):
                    self._broken = True
                raise err from exc
            raise

    def write(self, command: str) -> None:
        """Send one program message (``\\n`` appended)."""
        res = self._settle(command)
        if self._debug:
            log.debug("%s << %s", self.name, command)
        self._send(res, command, repr(command))

    def ask(self, command: str) -> str:
        """Send a query and return the reply without its termination."""
        res = self._settle(command)
        if self._debug:
            log.debug("%s << %s", self.name, command)
        self._send(res, command, repr(command))
        reply = self._read_line(res, repr(command))
        if self._debug:
            log.debug("%s >> %s", self.name, reply)
        return reply.strip()

    def write_binary(self, command: str, values: np.ndarray, datatype: str) -> None:
        """Send ``command`` followed by an IEEE 488.2 definite-length block of ``values``.

        Uses ``write_binary_values`` (little endian, numpy's fast path).
        """
        res = self._settle(command)
        if self._debug:
            size = len(values) * struct.calcsize(datatype)
            log.debug("%s << %s#<%d values, %d bytes>", self.name, command, len(values), size)
        try:
            sock = session_socket(res) if is_socket_resource(self.resource) else None
            if sock is None:
                res.write_binary_values(command, values, datatype=datatype, is_big_endian=False)
            else:
                # pyvisa-py writes a socket in 4 kB pieces, each after a select(): a
                # 240 kB waveform is 60 system calls; one sendall (within the VISA
                # timeout) sends the same bytes
                message = command.encode(res.encoding) + pyvisa.util.to_ieee_block(
                    values, datatype, False
                )
                previous = sock.gettimeout()
                sock.settimeout(res.timeout / 1000 if res.timeout else None)
                try:
                    sock.sendall(message + res.write_termination.encode(res.encoding))
                finally:
                    sock.settimeout(previous)
        except _TRANSPORT_ERRORS as exc:
            self._broken = True
            raise self._transport_error(exc, repr(command + "#<block>")) from exc
        except BaseException:
            self._broken = True  # a block cut off mid-way: the instrument waits for the rest
            raise

    def ask_binary(self, command: str, datatype: str, is_big_endian: bool) -> np.ndarray:
        """Query a definite-length block and return it as a numpy array."""
        res = self._settle(command)
        if self._debug:
            log.debug("%s << %s", self.name, command)
        self._send(res, command, repr(command))
        try:
            while self._owed_replies:
                res.read()
                self._owed_replies -= 1
            data = read_block(res, datatype, is_big_endian)
        except _TRANSPORT_ERRORS as exc:
            self._broken = True  # the rest of the block may still come: no telling where it ends
            raise self._transport_error(exc, repr(command)) from exc
        except BaseException:
            self._broken = True
            raise
        if self._debug:
            size = len(data) * struct.calcsize(datatype)
            log.debug("%s >> #<%d values, %d bytes>", self.name, len(data), size)
        return data

    # -- waits -------------------------------------------------------------
    def ask_within(self, command: str, timeout_s: float) -> str:
        """Query with a reply deadline of ``timeout_s`` (the VISA timeout is set to it)."""
        res = self._session(command)
        old = res.timeout
        res.timeout = max(1, int(math.ceil(timeout_s * 1000)))
        try:
            return self.ask(command)
        finally:
            if self._res is not None:
                with contextlib.suppress(*_TRANSPORT_ERRORS):
                    res.timeout = old

    def wait_opc(self, timeout_s: float) -> None:
        """Block until ``*OPC?`` answers 1, or raise :class:`InstrumentTimeout` at the deadline."""
        deadline = time.monotonic() + timeout_s
        try:
            reply = self.ask_within("*OPC?", timeout_s)
        except InstrumentTimeout:
            raise InstrumentTimeout(
                f"{self.name}: operation not complete within {timeout_s:g} s (*OPC? unanswered)"
            ) from None
        if reply.strip() != "1":
            raise InstrumentError(f"{self.name}: *OPC? answered {reply!r}, expected 1")
        if time.monotonic() > deadline + 0.05:
            # The VISA library overran its own timeout; the caller's deadline still holds.
            raise InstrumentTimeout(
                f"{self.name}: *OPC? answered after its {timeout_s:g} s deadline"
            )

    def poll(
        self,
        command: str,
        done: Callable[[str], bool],
        timeout_s: float,
        interval_s: float = 0.0,
    ) -> str:
        """Query ``command`` until ``done(reply)``; raise :class:`InstrumentTimeout` at deadline.

        Returns the reply that satisfied ``done``.
        """
        deadline = time.monotonic() + timeout_s
        reply: str | None = None
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            reply = self.ask_within(command, remaining)
            if done(reply):
                return reply
            if interval_s > 0:
                time.sleep(min(interval_s, max(0.0, deadline - time.monotonic())))
        raise InstrumentTimeout(
            f"{self.name}: {command} did not reach the expected state within {timeout_s:g} s "
            f"(last reply {reply!r})"
        )

    # -- errors ------------------------------------------------------------
    def check_errors(self, context: str = "") -> None:
        """Drain the instrument's error queue and raise :class:`ScpiError` if it held errors."""
        raise NotImplementedError

    def drain_error_queue(self, query: str = "SYSTem:ERRor:NEXT?", limit: int = 64) -> list[str]:
        """Read ``query`` until it answers code 0; return the non-zero entries."""
        errors: list[str] = []
        for _ in range(limit):
            reply = self.ask(query)
            code = _error_code(reply)
            if code == 0:
                break
            errors.append(reply)
        return errors


_CODE = re.compile(r"^\s*[:A-Z_ ]*?([+-]?\d+)")


def _error_code(reply: str) -> int:
    """The leading integer of an error-queue entry such as ``-222,"Data out of range"``."""
    m = _CODE.match(reply.upper())
    if not m:
        raise InstrumentError(f"unreadable error-queue entry {reply!r}")
    return int(m.group(1))


class Channel:
    """A numbered sub-unit of an instrument (``SOURce1``, ``CH2``); commands go to the parent.

    Descriptors on a channel use ``{ch}`` in their templates.
    """

    def __init__(self, parent: ScpiInstrument, number: int):
        self.parent = parent
        self.number = number

    def _scpi_fields(self) -> dict[str, Any]:
        return {"ch": self.number}

    def write(self, command: str) -> None:
        """Send through the parent instrument."""
        self.parent.write(command)

    def ask(self, command: str) -> str:
        """Query through the parent instrument."""
        return self.parent.ask(command)

    def check_errors(self, context: str = "") -> None:
        """The parent's error check."""
        self.parent.check_errors(context)

    def _after_set(self, name: str, value: Any) -> None:
        hook = getattr(self.parent, "_after_set", None)
        if hook is not None:
            hook(f"ch{self.number}.{name}", value)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.number} of {self.parent.name}>"
