"""``labrl bench`` figures of the awg-osc backend: one step against the instruments.

Figures (medians over steps after a warm-up, docs/benchmarks.md):

- ``awg_osc.step_ms``: one ``respond()`` call, wall time;
- ``awg_osc.driver_ms``: of which the driver and node extraction themselves,
  measured as the CPU time of the calling thread (``time.thread_time``): it
  excludes the time spent waiting for the instruments' replies (sleeping in
  ``select``), which is the instruments' own;
- ``awg_osc.upload_ms``, ``awg_osc.trigger_capture_ms`` (arm + trigger +
  ``*OPC?``), ``awg_osc.fetch_ms``, ``awg_osc.extract_ms``: the wall-time split;
- ``awg_osc.per_trial_ms.B1``, ``.B10``, ``.B16``, ``.B64``: one ``respond_batch`` of B
  trials multiplexed in one waveform and one capture, wall time / B (each
  step of a fresh backend whose waveform holds B segments), and
  ``awg_osc.per_trial_ratio.B10``, ``.B16``, ``.B64``: its median over B1's (B = 10:
  Fig. 3b's ten seeds in one lockstep group).

:func:`lockstep_split` (not a ``labrl bench`` figure: it trains) splits a lockstep
group's step into the round trip and the training loop's share, from a
checkout of the repository.

The emulator runs with the timing profile ``LABRL_TIMING`` names (``none``,
``lan`` or ``paper``, :mod:`sim_backend.emulator.timing`; ``labrl bench
--timing`` sets it).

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
from pathlib import Path

import numpy as np

from labrl.bench import Figure, figure

#: Trials per round trip of the per-trial figures.
BATCHES = (1, 10, 16, 64)


@contextlib.contextmanager
def _instruments(timing: str = "none") -> Iterator[tuple[str, str]]:
    """The AWG's and the scope's VISA resources: the lab's if given, else an emulator's."""
    awg, scope = os.environ.get("LABRL_AWG_RESOURCE"), os.environ.get("LABRL_SCOPE_RESOURCE")
    if awg and scope:
        yield awg, scope
        return
    from sim_backend.emulator import EmulatorConfig, running_emulator

    with running_emulator(EmulatorConfig(timing=timing)) as handle:
        yield handle.awg_resource, handle.scope_resource


def _backend(awg: str, scope: str, rng: np.random.Generator, timeout_s: float = 2.0):
    from drivers.awg_osc import AwgOscBackend
    from labrl.recipe import validate_recipe

    recipe = validate_recipe(
        {
            "name": "bench-awg-osc",
            "backend": {
                "kind": "awg-osc",
                "awg_osc": {
                    "awg": {"resource": awg, "timeout_s": timeout_s},
                    "scope": {"resource": scope, "timeout_s": timeout_s},
                },
            },
        },
        "<bench>",
    )
    backend = AwgOscBackend.from_recipe(recipe, rng)
    backend.warn_nominal = False
    return backend


def per_trial_timings(
    awg: str, scope: str, trials: int, steps: int, warmup: int = 2
) -> list[float]:
    """Wall time per trial (ms) of ``steps`` round trips of ``trials`` multiplexed inputs."""
    rng = np.random.default_rng(0)
    backend = _backend(awg, scope, rng, timeout_s=10.0)
    out = []
    with backend:
        U = rng.uniform(-1, 1, (steps + warmup, trials, backend.n_nodes))
        for i in range(steps + warmup):
            t0 = time.perf_counter()
            if trials == 1:
                backend.respond(U[i, 0])
            else:
                backend.respond_batch(U[i])
            if i >= warmup:
                out.append((time.perf_counter() - t0) * 1e3 / trials)
    return out


def lockstep_split(
    awg: str, scope: str, trials: int, episodes: int, out_dir: str
) -> dict[str, float]:
    """Train ``trials`` seeds of ``lab_configs/cartpole_awg_osc.yaml`` in lockstep, timed.

    Returns ms per global step: ``step_ms`` in all, ``respond_ms`` in
    ``start_batch`` and ``finish_batch`` (the round trip of all trials' segments
    but what the loop computes between the two), ``rest_ms`` the training
    loop's share (env steps, Eq. (3)-(4), records) and
    ``rest_per_trial_ms``; ``steps`` counts the global steps. In this process,
    with numba's threads as a sweep's group has them
    (:func:`labrl.sweep.trial.update_threads`: one on the instruments), run
    directories under ``out_dir``.
    """
    from labrl.loop import make_backend, train_trials, trial_recipe
    from labrl.recipe import load_recipe
    from labrl.runs import RunDirectory
    from labrl.sweep.trial import update_threads

    root = Path(__file__).resolve().parents[1]
    recipe = load_recipe(
        root / "lab_configs" / "cartpole_awg_osc.yaml",
        [
            f"backend.awg_osc.awg.resource={awg}",
            f"backend.awg_osc.scope.resource={scope}",
            f"run.episodes={episodes}",
        ],
    )
    seeds = list(range(trials))
    dirs = [RunDirectory.create(out_dir, f"s{s}") for s in seeds]
    with make_backend(recipe, trial_seeds=seeds) as backend:
        backend.warn_nominal = False
        start, finish, spent = backend.start_batch, backend.finish_batch, [0.0, 0]

        def timed_start(U: np.ndarray, active=None) -> object:
            t0 = time.perf_counter()
            try:
                return start(U, active)
            finally:
                spent[0] += time.perf_counter() - t0

        def timed_finish(pending: object) -> np.ndarray:
            t0 = time.perf_counter()
            try:
                return finish(pending)
            finally:
                spent[0] += time.perf_counter() - t0
                spent[1] += 1

        backend.start_batch, backend.finish_batch = timed_start, timed_finish
        t0 = time.perf_counter()
        with update_threads(backend):
            train_trials([trial_recipe(recipe, s) for s in seeds], backend, dirs)
        wall = time.perf_counter() - t0
    steps = max(spent[1], 1)
    rest = (wall - spent[0]) / steps * 1e3
    return {
        "steps": steps,
        "step_ms": wall / steps * 1e3,
        "respond_ms": spent[0] / steps * 1e3,
        "rest_ms": rest,
        "rest_per_trial_ms": rest / trials,
    }


def step_timings(awg: str, scope: str, steps: int, warmup: int = 10) -> dict[str, list[float]]:
    """Per-step timings (ms) of ``steps`` ``respond()`` calls on a fresh awg-osc backend."""
    rng = np.random.default_rng(0)
    backend = _backend(awg, scope, rng)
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
    timing = os.environ.get("LABRL_TIMING", "none")
    slow = timing != "none"
    with _instruments(timing) as resources:
        t = step_timings(*resources, steps=(5 if slow else 30) if quick else (30 if slow else 300))
        per_trial = {
            b: per_trial_timings(*resources, trials=b, steps=(3 if quick else 10)) for b in BATCHES
        }
    figs = {f"awg_osc.per_trial_ms.B{b}": figure(v, "ms") for b, v in per_trial.items()}
    base = figs["awg_osc.per_trial_ms.B1"]["median"]
    for b in BATCHES[1:]:
        r = figs[f"awg_osc.per_trial_ms.B{b}"]["median"] / base
        figs[f"awg_osc.per_trial_ratio.B{b}"] = {"median": r, "min": r, "max": r, "unit": "ratio"}
    return figs | {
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
