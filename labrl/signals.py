"""Ctrl-C, SIGTERM and a hang-up as :class:`Interrupted`, a check that a signal's exception
was not lost, and signals held while the instruments are switched off.

The three signals that end a lab run: Ctrl-C (SIGINT), SIGTERM (a job
scheduler, ``kill``) and SIGHUP, the hang-up a closed terminal or a dropped SSH
session sends, whose default action would end the process with the AWG's
output on. A signal ignored by whoever started the process (``nohup`` ignores
SIGHUP, a non-interactive shell's ``&`` SIGINT) stays ignored.

Python drops an exception raised where a signal lands inside a ``__del__``
(numba's compiler frees LLVM objects there; Python prints "Exception ignored")
and the program goes on as if never stopped. The handler installed by
:func:`signals_as_interrupt` records each signal, so :func:`raise_if_interrupted`,
which the step loop calls once per step, raises it again.

A second Ctrl-C while the AWG's outputs are being switched off would cut that
sequence short and could leave an output on: :func:`signals_held` records such
a signal and delivers it once the sequence is done.
"""

from __future__ import annotations

import logging
import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager

log = logging.getLogger(__name__)

#: The signals handled: SIGINT, SIGTERM and, where the platform has it, SIGHUP.
SIGNALS: tuple[int, ...] = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)

#: The signals received inside each :func:`signals_as_interrupt` now entered, innermost last.
_received: list[list[int]] = []
#: True while a :func:`signals_held` holds the signals (a nested one then adds nothing).
_holding = False


class Interrupted(KeyboardInterrupt):
    """Raised by the handler of :data:`SIGNALS`: a run unwinds as for KeyboardInterrupt."""


def raise_if_interrupted() -> None:
    """Raise :class:`Interrupted` if a signal came inside :func:`signals_as_interrupt`
    (again, if its first exception was lost)."""
    for received in _received:
        if received:
            raise Interrupted(f"signal {received[0]}")


@contextmanager
def _handling(handler: Callable[[int, object], None]) -> Iterator[bool]:
    """``handler`` for :data:`SIGNALS` while inside, the handlers before it after; outside
    the main thread signals are left alone, and an ignored signal stays ignored. Yields
    whether the handler was installed."""
    signums = [s for s in SIGNALS if signal.getsignal(s) != signal.SIG_IGN]
    try:
        previous = [signal.signal(s, handler) for s in signums]
    except ValueError:  # not the main thread
        yield False
        return
    try:
        yield True
    finally:
        for s, h in zip(signums, previous, strict=True):
            signal.signal(s, h)


@contextmanager
def signals_as_interrupt() -> Iterator[None]:
    """While inside, Ctrl-C, SIGTERM and SIGHUP raise :class:`Interrupted`, and
    :func:`raise_if_interrupted` raises it as long as the context is left open."""
    received: list[int] = []

    def handler(signum: int, frame: object) -> None:
        received.append(signum)
        raise Interrupted(f"signal {signum}")

    _received.append(received)
    try:
        with _handling(handler):
            yield
    finally:
        _received.remove(received)


@contextmanager
def signals_held(what: str) -> Iterator[None]:
    """While inside, Ctrl-C, SIGTERM and SIGHUP are held, not raised, so that ``what`` (the AWG's
    output-off sequence) runs to its end; the first one held is then delivered again
    (``signal.raise_signal``) to the handler that was there before.

    If the body raised, its exception goes on and a held signal is only logged:
    the body's error (an output not verified off) is the one to report. Outside
    the main thread nothing can be held and the body just runs. Inside another
    hold (the backend's close around the AWG's shutdown) the outer one holds, so a
    signal is logged and delivered once. Every path of the body must be bounded
    (instrument timeouts): it cannot be interrupted.
    """
    global _holding
    if _holding:
        yield
        return
    held: list[int] = []

    def hold(signum: int, frame: object) -> None:
        if not held:
            log.warning("%s held until %s is done", signal.Signals(signum).name, what)
        held.append(signum)

    with _handling(hold) as installed:
        _holding = installed
        try:
            yield
        finally:
            _holding = False
    if held:
        signal.raise_signal(held[0])
