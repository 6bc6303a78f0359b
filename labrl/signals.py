"""Ctrl-C and SIGTERM as :class:`Interrupted`, and a check that a signal's exception was
not lost.

Python drops an exception raised where a signal lands inside a ``__del__``
(numba's compiler frees LLVM objects there; Python prints "Exception ignored")
and the program goes on as if never stopped. The handler installed here
records each signal, so :func:`raise_if_interrupted`, which the step loop
calls once per step, raises it again.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager

#: The signals received inside each :func:`signals_as_interrupt` now entered, innermost last.
_received: list[list[int]] = []


class Interrupted(KeyboardInterrupt):
    """Raised by the handler of Ctrl-C and SIGTERM: a run unwinds as for KeyboardInterrupt."""


def raise_if_interrupted() -> None:
    """Raise :class:`Interrupted` if a signal came inside :func:`signals_as_interrupt`
    (again, if its first exception was lost)."""
    for received in _received:
        if received:
            raise Interrupted(f"signal {received[0]}")


@contextmanager
def signals_as_interrupt() -> Iterator[None]:
    """While inside, Ctrl-C (SIGINT) and SIGTERM raise :class:`Interrupted`, and
    :func:`raise_if_interrupted` raises it as long as the context is left open.

    Outside the main thread signals are left alone. A signal ignored by whoever
    started the process (a non-interactive shell's ``&`` ignores SIGINT) stays ignored.
    """
    received: list[int] = []

    def handler(signum: int, frame: object) -> None:
        received.append(signum)
        raise Interrupted(f"signal {signum}")

    signums = [s for s in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(s) != signal.SIG_IGN]
    try:
        previous = [signal.signal(s, handler) for s in signums]
    except ValueError:  # not the main thread
        yield
        return
    _received.append(received)
    try:
        yield
    finally:
        for s, h in zip(signums, previous, strict=True):
            signal.signal(s, h)
        _received.remove(received)
