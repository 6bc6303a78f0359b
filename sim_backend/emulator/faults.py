"""Fault injection for the emulated instruments (reliability tests of the drivers).

A :class:`FaultConfig` is attached to one server (``EmulatorConfig.awg_faults``,
``EmulatorConfig.scope_faults``, or at run time ``handle.awg.faults = ...``).
Everything is off by default. Assigning a new config re-arms its one-shot
faults and restarts the message count.

Messages are counted per server (over all its connections) from the moment
the config is set; "after the N-th message" means from message N + 1 on.
On the command line (``labrl emulate --fault``) each fault is one
``INSTRUMENT.KIND=ARGS`` item, parsed by :func:`parse_fault`:

==============================  ===================================================
``awg.drop-after=N``            close the connection right after the N-th message
``awg.slow-after=N:SECONDS``    delay every reply to a message after the N-th
``awg.error-after=N:CODE``      queue error CODE with the message after the N-th
``awg.truncate-after=N``        cut the first block reply after the N-th message
==============================  ===================================================

and the same with ``scope.`` (``N`` >= 0, except ``drop-after``: N >= 1).

Faults of the bench itself (:class:`BenchFaults`, ``EmulatorConfig.bench_faults``),
given by name alone, for ``labrl doctor`` to find:

==============================  ===================================================
``stale-waveform``              the AWG acknowledges waveform data writes after the
                                first to a waveform but does not apply them
``no-trigger``                  marker 1 is not wired to the scope
``swapped-channels``            detector and marker cables swapped at the scope
==============================  ===================================================
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, replace

from .scpi import ERROR_MESSAGES

#: Instruments a fault can be attached to (``EmulatorConfig.<name>_faults``).
INSTRUMENTS = ("awg", "scope")


@dataclass(frozen=True)
class FaultConfig:
    """What goes wrong, and when.

    Attributes:
        reply_delay_s: delay before each reply to a message after the
            ``delay_after_commands``-th, s (0: none).
        delay_after_commands: replies to the first N messages come at once
            (0: every reply is delayed).
        drop_after_commands: close the connection abruptly right after the
            N-th program message (one-shot: later connections work). None: never.
        inject_error: ``(code, message)`` queued once, as if the first message
            after the ``error_after_commands``-th had failed with it (e.g.
            ``(-300, "Device-specific error")``). The command itself still
            runs. None: never.
        error_after_commands: N above (0: the next message).
        truncate_next_block: the first binary block reply (``CURVe?``,
            ``WLISt:WAVeform:DATA?``) to a message after the
            ``truncate_after_commands``-th is cut to half its payload with
            no terminator; the header still announces the full length
            (one-shot).
        truncate_after_commands: N above (0: the next block reply).
    """

    reply_delay_s: float = 0.0
    delay_after_commands: int = 0
    drop_after_commands: int | None = None
    inject_error: tuple[int, str] | None = None
    error_after_commands: int = 0
    truncate_next_block: bool = False
    truncate_after_commands: int = 0

    def __post_init__(self) -> None:
        if not (self.reply_delay_s >= 0 and math.isfinite(self.reply_delay_s)):
            raise ValueError(f"reply_delay_s must be >= 0 s, got {self.reply_delay_s}")
        if self.drop_after_commands is not None and self.drop_after_commands < 1:
            raise ValueError(f"drop_after_commands must be >= 1, got {self.drop_after_commands}")
        for name in ("delay_after_commands", "error_after_commands", "truncate_after_commands"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


class FaultState:
    """The live state of a server's faults: which one-shots have fired, messages counted."""

    def __init__(self, config: FaultConfig):
        self.config = config
        self.messages = 0
        self._lock = threading.Lock()  # connections are served by one thread each
        self.error_pending = config.inject_error is not None
        self.truncate_pending = config.truncate_next_block
        self.drop_pending = config.drop_after_commands is not None

    def receive(self) -> int:
        """Count one received message (before it is executed); its number."""
        with self._lock:
            self.messages += 1
            return self.messages

    def reply_delay_s(self) -> float:
        """The delay before the reply to the message just received, s."""
        if self.messages > self.config.delay_after_commands:
            return self.config.reply_delay_s
        return 0.0

    def take_drop(self) -> bool:
        """True (once) if the connection must be dropped after the message just handled."""
        if self.drop_pending and self.messages >= self.config.drop_after_commands:
            self.drop_pending = False
            return True
        return False

    def take_error(self) -> tuple[int, str] | None:
        """The injected error, once, with the first message after the N-th."""
        if self.error_pending and self.messages > self.config.error_after_commands:
            self.error_pending = False
            return self.config.inject_error
        return None

    def take_truncate(self) -> bool:
        """Whether to truncate this block reply (once, after the N-th message)."""
        if self.truncate_pending and self.messages > self.config.truncate_after_commands:
            self.truncate_pending = False
            return True
        return False


#: ``KIND``: (arguments as the help shows them, what each argument means).
FAULT_KINDS: dict[str, tuple[str, str]] = {
    "drop-after": ("N", "close the connection right after the N-th message (N >= 1)"),
    "slow-after": ("N:SECONDS", "delay every reply after the N-th message by SECONDS (>= 0)"),
    "error-after": ("N:CODE", "queue SCPI error CODE (e.g. -300) with the message after the N-th"),
    "truncate-after": ("N", "cut the first block reply after the N-th message to half"),
}


#: Bench fault names: what each does (``labrl emulate --fault NAME``).
BENCH_FAULT_KINDS: dict[str, str] = {
    "stale-waveform": "AWG data writes after the first are ignored (a stale waveform plays)",
    "no-trigger": "marker 1 is not wired to the scope's trigger channel",
    "swapped-channels": "the detector and marker cables are swapped at the scope",
}


@dataclass(frozen=True)
class BenchFaults:
    """What is broken on the bench between the instruments (all off by default).

    Attributes:
        stale_waveform: data writes to a waveform after its first are acknowledged, not applied.
        no_trigger: AWG marker 1 reaches no scope input.
        swapped_channels: the detector is on scope CH2 and marker 1 on CH1.
    """

    stale_waveform: bool = False
    no_trigger: bool = False
    swapped_channels: bool = False


def bench_faults_from_specs(specs: list[str]) -> tuple[BenchFaults, list[str]]:
    """Split ``--fault`` items into the bench faults named and the instruments' items."""
    names = [s.strip() for s in specs if s.strip() in BENCH_FAULT_KINDS]
    rest = [s for s in specs if s.strip() not in BENCH_FAULT_KINDS]
    return BenchFaults(**{n.replace("-", "_"): True for n in names}), rest


class FaultSpecError(ValueError):
    """A ``--fault`` item that does not parse; the message says what is expected.

    Attributes:
        spec: the item, as given (set by :func:`faults_from_specs`).
    """

    spec: str = ""


def _expected(kind: str | None = None) -> str:
    kinds = [kind] if kind in FAULT_KINDS else list(FAULT_KINDS)
    forms = ", ".join(f"{{awg,scope}}.{k}={FAULT_KINDS[k][0]}" for k in kinds)
    if kind not in FAULT_KINDS:
        forms += " or one of " + ", ".join(BENCH_FAULT_KINDS)
    return f"expected {forms}"


def _count(text: str, kind: str, low: int) -> int:
    try:
        n = int(text)
    except ValueError:
        raise FaultSpecError(f"N {text!r} is not a whole number; {_expected(kind)}") from None
    if n < low:
        raise FaultSpecError(f"N must be >= {low}, got {n}; {_expected(kind)}")
    return n


def parse_fault(spec: str) -> tuple[str, dict[str, object]]:
    """Parse one ``INSTRUMENT.KIND=ARGS`` item into (instrument, FaultConfig fields).

    Raises:
        FaultSpecError: the item does not parse or its numbers are out of range.
    """
    target, sep, args = spec.partition("=")
    instrument, dot, kind = target.strip().partition(".")
    if not sep or not dot:
        raise FaultSpecError(_expected())
    if instrument not in INSTRUMENTS:
        raise FaultSpecError(f"unknown instrument {instrument!r}; {_expected()}")
    if kind not in FAULT_KINDS:
        raise FaultSpecError(f"unknown fault {kind!r}; {_expected()}")
    parts = args.strip().split(":")
    want = FAULT_KINDS[kind][0].count(":") + 1
    if len(parts) != want or not all(parts):
        raise FaultSpecError(_expected(kind))
    if kind == "drop-after":
        return instrument, {"drop_after_commands": _count(parts[0], kind, 1)}
    n = _count(parts[0], kind, 0)
    if kind == "slow-after":
        try:
            seconds = float(parts[1])
        except ValueError:
            seconds = math.nan
        if not (math.isfinite(seconds) and seconds >= 0):
            raise FaultSpecError(f"SECONDS {parts[1]!r} must be a number >= 0; {_expected(kind)}")
        return instrument, {"reply_delay_s": seconds, "delay_after_commands": n}
    if kind == "error-after":
        try:
            code = int(parts[1])
        except ValueError:
            raise FaultSpecError(
                f"CODE {parts[1]!r} is not an SCPI error code; {_expected(kind)}"
            ) from None
        if not -999 <= code <= -100:
            raise FaultSpecError(f"CODE must be -999 to -100, got {code}; {_expected(kind)}")
        text = ERROR_MESSAGES.get(code, "Error")
        return instrument, {"inject_error": (code, f"{text}; injected"), "error_after_commands": n}
    return instrument, {"truncate_next_block": True, "truncate_after_commands": n}


def faults_from_specs(specs: list[str]) -> dict[str, FaultConfig]:
    """One :class:`FaultConfig` per instrument from ``--fault`` items (each kind once).

    Raises:
        FaultSpecError: an item does not parse, or names a kind twice for one instrument.
    """
    fields: dict[str, dict[str, object]] = {name: {} for name in INSTRUMENTS}
    seen: set[str] = set()
    for spec in specs:
        try:
            instrument, changes = parse_fault(spec)
            kind = spec.partition("=")[0].strip()
            if kind in seen:
                raise FaultSpecError(f"{kind} is given twice; give each fault once")
        except FaultSpecError as exc:
            exc.spec = spec
            raise
        seen.add(kind)
        fields[instrument].update(changes)
    return {name: replace(FaultConfig(), **f) for name, f in fields.items()}
