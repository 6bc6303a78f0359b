"""The command line's output: one plain line per message, errors as exit codes.

Kept apart from :mod:`labrl.cli` so that the commands of other packages
(``labrl.commands`` entry points: ``emulate``, ``calibrate``, ``doctor``)
report errors the same way without importing the command line that loads them.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.text import Text

from labrl.errors import Error
from labrl.signals import signals_as_interrupt

F = TypeVar("F", bound=Callable[..., Any])

err_console = Console(stderr=True)
console = Console()


def say(console: Console, text: str, prefix: str = "") -> None:
    """Print ``prefix`` (bold red) and ``text`` as one plain line: no markup, no emoji codes,
    so ``pip install 'labrl[sweep]'`` keeps its ``[sweep]``."""
    line = Text(prefix, style="bold red") if prefix else Text()
    line.append(" ".join(str(text).splitlines()))
    console.print(line, highlight=False, soft_wrap=True)


def fail(exc: Error) -> typer.Exit:
    """Print ``exc`` as one line on stderr and return the Exit to raise."""
    say(err_console, str(exc), "labrl: error: ")
    return typer.Exit(exc.exit_code)


def reports_errors(fn: F) -> F:
    """Turn labrl errors into a one-line message and their exit code; Ctrl-C, SIGTERM and a
    hang-up (SIGHUP) into 130, after every cleanup of the command has run."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            with signals_as_interrupt():  # SIGTERM and SIGHUP too: every finally runs
                return fn(*args, **kwargs)
        except Error as exc:
            raise fail(exc) from None
        except KeyboardInterrupt:
            say(err_console, "interrupted", "labrl: ")
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]
