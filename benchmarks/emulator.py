"""``labrl bench`` figure ``emulator.step_ms``: one step round trip against the emulator.

The plain-socket client of :mod:`sim_backend.emulator.raw_client` (no pyvisa,
so only the emulator and loopback TCP are timed) does what the ``awg-osc``
driver does per step: upload 6,000 float32 samples (``WLISt:WAVeform:DATA``),
arm the scope (``ACQuire:STATE ON``, poll ``TRIGger:STATE?`` until READY:
includes the 1 ms arming time), trigger the AWG, ``*OPC?``, download 12,000
one-byte samples (``CURVe?``).
"""

from __future__ import annotations

import time

import numpy as np

from labrl.bench import Figure, figure


def measure_step_ms(steps: int = 50, warmup: int = 5, seed: int = 0) -> list[float]:
    """Round-trip times of ``steps`` steps against a fresh emulator, ms."""
    from sim_backend.emulator import running_emulator
    from sim_backend.emulator.raw_client import N_AWG, N_SCOPE, RawClient, configure, step

    rng = np.random.default_rng(seed)
    with running_emulator() as emu:
        awg, scope = RawClient(emu.awg_resource), RawClient(emu.scope_resource)
        try:
            configure(awg, scope)
            times = []
            for i in range(warmup + steps):
                u = rng.uniform(-1, 1, N_AWG).astype(np.float32)
                t0 = time.perf_counter()
                data = step(awg, scope, u)
                if i >= warmup:
                    times.append((time.perf_counter() - t0) * 1e3)
                if len(data) != N_SCOPE:
                    raise RuntimeError(f"CURVe? returned {len(data)} bytes")
        finally:
            awg.close()
            scope.close()
    return times


def figures(backend: str | None, quick: bool) -> dict[str, Figure]:
    """``emulator.step_ms``: median/min/max of one step over loopback; {} for another backend."""
    if backend is not None and backend not in ("emulator", "awg-osc"):
        return {}
    times = measure_step_ms(steps=20 if quick else 100)
    return {"emulator.step_ms": figure(times, "ms")}
