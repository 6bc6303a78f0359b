"""One background thread for an emulated instrument's own processing, started on demand.

The instruments do some work on their own time (a scope digitises an
acquisition as it completes, before any ``CURVe?``); the emulator does it on
this thread so its SCPI servers keep answering. Jobs run one at a time, in
order; the thread is a daemon and ends after ``idle_exit_s`` without work,
so an idle emulator (or a test that starts many) holds no threads.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any


class BackgroundWorker:
    """Runs submitted calls on one daemon thread; each call's result through a Future."""

    def __init__(self, name: str, idle_exit_s: float = 2.0):
        self.name, self.idle_exit_s = name, idle_exit_s
        self._cond = threading.Condition()
        self._jobs: deque[tuple[Future, Callable[..., Any], tuple]] = deque()
        self._thread: threading.Thread | None = None

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        """Run ``fn(*args)`` on the worker thread; its result (or exception) in the Future."""
        future: Future = Future()
        with self._cond:
            self._jobs.append((future, fn, args))
            if self._thread is None:
                self._thread = threading.Thread(target=self._work, name=self.name, daemon=True)
                self._thread.start()
            self._cond.notify_all()
        return future

    def _work(self) -> None:
        while True:
            with self._cond:
                if not self._jobs:
                    self._cond.wait(self.idle_exit_s)
                if not self._jobs:
                    self._thread = None
                    return
                future, fn, args = self._jobs.popleft()
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn(*args))
            except BaseException as exc:  # handed to whoever waits for the result
                future.set_exception(exc)
