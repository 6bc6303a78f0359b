"""Logging for every ``labrl`` command: ``--log-level`` and ``--log-file`` (global options).

A terminal gets rich's handler on stderr (log lines above the progress bar);
a piped or redirected stderr gets plain whole lines (``LEVEL logger: message``);
``--log-file`` gets plain timestamped lines, appended.
What the levels show:

========  ==============================================================
debug     every SCPI command and reply, binary blocks by size only
          (``drivers.scpi``), plus the debug notes of labrl's modules
info      instruments opened, delays measured, what a command chose
warning   retries, reconnects, nominal calibration, bias drift (default)
error     what a command reports as failed
========  ==============================================================

Only labrl's own loggers (``labrl``, ``drivers``, ``sim_backend``,
``benchmarks``) follow ``--log-level``; other libraries stay at warning, so
``debug`` shows the instruments' traffic, not numba's compiler.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from rich.console import Console
from rich.logging import RichHandler

from labrl.errors import InputError

#: The loggers ``--log-level`` applies to (the project's import packages).
PROJECT_LOGGERS = ("labrl", "drivers", "sim_backend", "benchmarks")
LEVELS = ("debug", "info", "warning", "error")
STREAM_FORMAT = "%(levelname)s %(name)s: %(message)s"
FILE_FORMAT = "%(asctime)s.%(msecs)03d %(levelname)-7s %(name)s: %(message)s"
DATE_FORMAT = "%Y-%m-%dT%H:%M:%S"

_installed: list[logging.Handler] = []


class _StderrHandler(logging.StreamHandler):
    """Plain lines to whatever ``sys.stderr`` is when a record comes (a test runner swaps it)."""

    def __init__(self) -> None:
        super().__init__()

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value: object) -> None:
        """The stream is always the current sys.stderr."""


def parse_level(text: str) -> int:
    """``debug``/``info``/``warning``/``error`` (any case) as a logging level.

    Raises:
        InputError: another word.
    """
    name = text.strip().lower()
    if name not in LEVELS:
        raise InputError(f"--log-level {text!r}: expected one of {', '.join(LEVELS)}")
    return getattr(logging, name.upper())


def configure(level: str = "warning", log_file: Path | None = None) -> None:
    """Send labrl's log records at ``level`` and above to stderr and ``log_file``.

    Calling it again replaces the handlers it installed before (the CLI's
    callback runs once per command, tests run many commands in one process).

    Raises:
        InputError: a bad level, or a log file that cannot be opened for appending.
    """
    lvl = parse_level(level)
    console = Console(stderr=True)
    terminal: logging.Handler
    if console.is_terminal:
        terminal = RichHandler(
            console=console,
            show_path=False,
            markup=False,
            rich_tracebacks=False,
            log_time_format="%H:%M:%S",
        )
    else:  # piped or redirected: whole lines, not wrapped to a terminal's width
        terminal = _StderrHandler()
        terminal.setFormatter(logging.Formatter(STREAM_FORMAT))
    handlers: list[logging.Handler] = [terminal]
    if log_file is not None:
        try:
            plain = logging.FileHandler(log_file, mode="a", encoding="utf-8")
        except OSError as exc:
            raise InputError(f"--log-file {log_file}: cannot open it: {exc.strerror}") from None
        plain.setFormatter(logging.Formatter(FILE_FORMAT, DATE_FORMAT))
        handlers.append(plain)
    root = logging.getLogger()
    for h in _installed:
        root.removeHandler(h)
        h.close()
    _installed[:] = handlers
    for h in handlers:
        h.setLevel(lvl)
        root.addHandler(h)
    # The root stays at warning for other libraries; labrl's own loggers pass ``level``.
    root.setLevel(logging.WARNING)
    for name in PROJECT_LOGGERS:
        logging.getLogger(name).setLevel(lvl)
