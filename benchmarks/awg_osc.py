"""``labrl bench`` figures of the awg-osc backend: one step against the instruments.

Figures (medians over steps after a warm-up, docs/benchmarks.md):

- ``awg_osc.step_ms``: one ``respond()`` call, wall time;
- ``awg_osc.driver_ms``: of which the driver and node extraction themselves,
  measured as the CPU time of the calling thread (``time.thread_time``): it
  excludes the time spent waiting for the instruments' replies (sleeping in
  ``select``), which is the instruments' own;
- ``awg_osc.upload_ms``, ``awg_osc.trigger_capture_ms`` (arm + trigger +
  ``*OPC?``), ``awg_osc.fetch_ms``, ``awg_osc.extract_ms``: the wall-time split.

With ``LABRL_AWG_RESOURCE`` and ``LABRL_SCOPE_RESOURCE`` set, the step runs
against those instruments (a real lab); otherwise against the emulator of
``sim_backend.emulator``, started in this process. Drivers and emulator are
imported when the figures are measured, so that ``labrl bench --backend sim``
loads neither.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator

import numpy as np

from labrl.bench import Figure, figure


@contextlib.contextmanager
def _instruments() -> Iterator[tuple[str, str]]:
    """The AWG's and the scope's VISA resources: the lab's if given, else an emulator's."""
    awg, scope = os.environ.get("LABRL_AWG_RESOURCE"), os.environ.get("LABRL_SCOPE_RESOURCE")
    if awg and scope:
        yield awg, scope
        return
    from sim_backend.emulator import running_emulator

    with running_emulator() as handle:
        yield handle.awg_resource, handle.scope_resource


def step_timings(awg: str, scope: str, steps: int, warmup: int = 10) -> dict[str, list[float]]:
    """Per-step timings (ms) of ``steps`` ``respond()`` calls on a fresh awg-osc backend."""
    from drivers.awg_osc import AwgOscBackend
    from labrl.recipe import validate_recipe

    recipe = validate_recipe(
        {
            "name": "bench-awg-osc",
            "backend": {
                "kind": "awg-osc",
                "awg_osc": {"awg": {"resource": awg}, "scope": {"resource": scope}},
            },
        },
        "<bench>",
    )
    rng = np.random.default_rng(0)
    backend = AwgOscBackend.from_recipe(recipe, rng)
    out: dict[str, list[float]] = {
        k: [] for k in ("step", "driver", "upload", "trigger_capture", "fetch", "extract")
    }
    u = rng.uniform(-1, 1, (steps + warmup, backend.n_nodes))
    with backend:
        for i in range(steps + warmup):
            c0, w0 = time.thread_time(), time.perf_counter()
            backend.respond(u[i])
            c1, w1 = time.thread_time(), time.perf_counter()
            st = backend.episode_stats()  # one step: the means are this step's values
            if i < warmup:
                continue
            out["step"].append((w1 - w0) * 1e3)
            out["driver"].append((c1 - c0) * 1e3)
            out["upload"].append(st["upload_ms"])
            out["trigger_capture"].append(st["arm_ms"] + st["trigger_ms"] + st["capture_ms"])
            out["fetch"].append(st["fetch_ms"])
            out["extract"].append(st["extract_ms"])
    return out


def figures(backend: str | None, quick: bool) -> dict[str, Figure]:
    """awg-osc step figures (see the module docstring); {} for another backend."""
    if backend not in (None, "awg-osc"):
        return {}
    with _instruments() as resources:
        t = step_timings(*resources, steps=30 if quick else 300)
    return {
        "awg_osc.step_ms": figure(t["step"], "ms"),
        "awg_osc.driver_ms": figure(t["driver"], "ms"),
        "awg_osc.upload_ms": figure(t["upload"], "ms"),
        "awg_osc.trigger_capture_ms": figure(t["trigger_capture"], "ms"),
        "awg_osc.fetch_ms": figure(t["fetch"], "ms"),
        "awg_osc.extract_ms": figure(t["extract"], "ms"),
    }


if __name__ == "__main__":  # pragma: no cover - python -m benchmarks.awg_osc, for profiling
    import json

    print(json.dumps(figures(None, quick=True), indent=2))
