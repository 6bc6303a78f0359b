"""The scope's sample noise of one acquisition, and drawing the next one ahead of time.

Each acquisition carries a seed (drawn from the bench's generator at the
trigger); its record's noise is one standard normal float32 per sample from
``default_rng([seed, channel])`` (:func:`record_noise`). Drawing it is the
largest share of the emulator's work for a long record (about 10 ns a
sample), and in a training loop the emulator is idle while the client
learns between round trips. :class:`NoiseAhead` draws the noise of the
acquisition the bench will make next on a worker thread in that idle time;
:meth:`NoiseAhead.take` hands it over when the record is asked for, or
draws it on the spot when the prediction does not match (another seed,
channel or length). Either way the values are :func:`record_noise`'s.
"""

from __future__ import annotations

import threading
import time

import numpy as np

#: (acquisition seed, scope channel, record length): what a record's noise depends on.
NoiseKey = tuple[int, int, int]


def record_noise(seed: int, channel: int, n: int) -> np.ndarray:
    """Standard normal draws (float32) for the ``n`` samples of ``channel`` in one acquisition."""
    return np.random.default_rng([seed, channel]).standard_normal(n, dtype=np.float32)


class NoiseAhead:
    """One worker thread drawing :func:`record_noise` for a predicted key before it is asked for.

    The thread starts on the first :meth:`schedule` and ends after
    ``idle_exit_s`` without work. numpy draws without the GIL, so the
    emulator's servers keep answering meanwhile.
    """

    def __init__(self, idle_exit_s: float = 2.0):
        self.idle_exit_s = idle_exit_s
        self._cond = threading.Condition()
        self._wanted: NoiseKey | None = None  # scheduled, not yet started
        self._busy: NoiseKey | None = None  # being drawn
        self._ready: tuple[NoiseKey, np.ndarray] | None = None
        self._thread: threading.Thread | None = None
        #: Records whose noise was drawn ahead (hits) or on the spot (misses).
        self.hits = 0
        self.misses = 0

    def schedule(self, key: NoiseKey) -> None:
        """Draw ``key``'s noise in the background (replacing an earlier prediction not begun)."""
        with self._cond:
            if key == self._busy or (self._ready is not None and self._ready[0] == key):
                return
            self._wanted = key
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._work, name="scope-noise-ahead", daemon=True
                )
                self._thread.start()
            self._cond.notify_all()

    def take(self, key: NoiseKey) -> np.ndarray:
        """``record_noise(*key)``: drawn ahead if it was scheduled, else now."""
        with self._cond:
            if self._wanted == key:  # not begun: drawing it here is as quick
                self._wanted = None
            while self._busy == key:
                self._cond.wait()
            ready, self._ready = self._ready, None
        if ready is not None and ready[0] == key:
            self.hits += 1
            return ready[1]
        self.misses += 1
        return record_noise(*key)

    def _work(self) -> None:
        while True:
            with self._cond:
                deadline = time.monotonic() + self.idle_exit_s
                while self._wanted is None:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self._thread = None
                        return
                    self._cond.wait(left)
                key, self._wanted, self._busy = self._wanted, None, self._wanted
            try:
                ready: tuple[NoiseKey, np.ndarray] | None = (key, record_noise(*key))
            except MemoryError:  # take() draws it on the spot (and reports the error)
                ready = None
            with self._cond:
                self._busy, self._ready = None, ready
                self._cond.notify_all()
