"""``labrl bench`` figures of the ``dde`` backend (docs/benchmarks.md).

- ``dde.respond_us``: one ``respond`` call, one 240 ns input (600 nodes) at
  ``samples_per_node`` 8, i.e. 4,800 integration steps, Table 2's settings.
- ``dde.respond_batch_us_per_input.B1`` / ``.B16`` / ``.B64``: one
  ``respond_batch`` call of a backend for B trials, divided by B.
- ``dde.simulated_s_per_wall_s``: simulated time per wall-clock second for
  one reservoir (240 ns / ``dde.respond_us``); ``.B64``: reservoir-seconds per
  second with 64 in lockstep.
- ``train.dde.CartPole-v0.steps_per_s`` and ``lockstep16.dde.MountainCar-v0.*``
  (:mod:`benchmarks.training`).
"""

from __future__ import annotations

import numpy as np

from benchmarks.training import lockstep_throughput, training_throughput
from labrl.bench import Figure, time_per_call
from labrl.recipe import validate_recipe
from sim_backend.dde import DdeBackend


def _backend(trials: int = 1) -> DdeBackend:
    recipe = validate_recipe(
        {"reservoir": {"input_scale": 0.6, "input_bias": 0.8}, "backend": {"kind": "dde"}},
        "<bench>",
    )
    return DdeBackend.from_recipe(recipe, [np.random.default_rng(i) for i in range(trials)])


def _scaled(fig: Figure, fn, unit: str) -> Figure:
    """A figure mapped through ``fn`` (min and max swap if ``fn`` decreases)."""
    lo, hi = sorted((fn(fig["min"]), fn(fig["max"])))
    return {"median": fn(fig["median"]), "min": lo, "max": hi, "unit": unit}


def figures(backend: str | None, quick: bool) -> dict[str, Figure]:
    """Timing figures of the dde backend; {} if another backend was asked for."""
    if backend not in (None, "dde"):
        return {}
    be = _backend()
    rng = np.random.default_rng(1)
    n = be.n_nodes
    mask = rng.uniform(-1, 1, (5, n))
    states = rng.uniform(-1, 1, (64, 4))
    inputs = 0.6 * states @ mask[:4] + 0.8 * mask[4]
    period_s = n * be.theta_ns * 1e-9
    repeats = 3 if quick else 7

    it = iter(range(1 << 62))
    out: dict[str, Figure] = {}
    out["dde.respond_us"] = time_per_call(
        lambda: be.respond(inputs[next(it) % 64]), calls=20 if quick else 200, repeats=repeats
    )
    for size in (1, 16, 64):
        batch = inputs[:size].copy()
        calls = max(2, (40 if quick else 400) // size)
        many = _backend(size)  # one reservoir per trial
        fig = time_per_call(
            lambda b=batch, m=many: m.respond_batch(b), calls=calls, repeats=repeats
        )
        out[f"dde.respond_batch_us_per_input.B{size}"] = _scaled(fig, lambda t, n=size: t / n, "us")
    out["dde.simulated_s_per_wall_s"] = _scaled(
        out["dde.respond_us"], lambda t: period_s / (t * 1e-6), "s/s"
    )
    # 64 reservoirs each advance 240 ns per call: simulated reservoir-seconds per second.
    out["dde.simulated_s_per_wall_s.B64"] = _scaled(
        out["dde.respond_batch_us_per_input.B64"], lambda t: period_s / (t * 1e-6), "s/s"
    )
    dde = ["backend.kind=dde", "reservoir.input_scale=0.6", "reservoir.input_bias=0.8"]
    out["train.dde.CartPole-v0.steps_per_s"] = training_throughput(dde, quick)
    mountaincar = [*dde, "env.id=MountainCar-v0", "env.kwargs={}", "agent.alpha=1e-5"]
    lock = lockstep_throughput(mountaincar, trials=16, episodes=8, quick=quick)
    out.update({f"lockstep16.dde.MountainCar-v0.{k}": v for k, v in lock.items()})
    return out
