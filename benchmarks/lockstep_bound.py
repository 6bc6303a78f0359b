"""What a lockstep group could gain at most if Eq. (4) cost it nothing.

``python -m benchmarks.lockstep_bound [--backend sim|dde] [--rounds R]`` runs
the recipes of ``lockstep16.<backend>.MountainCar-v0`` (16 seeds, 8 episodes,
docs/benchmarks.md) four ways in each round, in alternating order: in
lockstep and one after another, each with Eq. (4) and without it
(``agent.learn_start`` above the steps played: nothing is ever learnt, and
MountainCar's episodes last their 200 steps either way, so both play the same
number of steps). It prints the aggregate steps/s of each and, per round,

- ``ratio``: lockstep over one after another, both learning (what
  ``labrl bench`` reports as ``lockstep16.*.ratio``);
- ``bound``: lockstep *without* Eq. (4) over one after another *with* it:
  the ratio the group would reach if its Eq. (4) were free, everything else
  (acting, ``env.step``, the reservoir's answer, storing) as it is.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.training import alone_rate, lockstep_rate

#: The overrides of ``lockstep16.<backend>.MountainCar-v0`` (benchmarks/sim.py, dde.py).
RECIPES = {
    "sim": ["backend.kind=sim"],
    "dde": ["backend.kind=dde", "reservoir.input_scale=0.6", "reservoir.input_bias=0.8"],
}
MOUNTAINCAR = ["env.id=MountainCar-v0", "env.kwargs={}", "agent.alpha=1e-5"]
TRIALS, EPISODES = 16, 8


def no_eq4(episodes: int) -> list[str]:
    """The override that keeps Eq. (4) from ever running in ``episodes`` MountainCar
    episodes (200 steps at most each): learning starts after more transitions."""
    return [f"agent.learn_start={episodes * 200 + 1}"]


def recipe_overrides(backend: str, episodes: int) -> list[str]:
    """The ``lockstep16.<backend>.MountainCar-v0`` recipe for ``episodes`` episodes."""
    return [*RECIPES[backend], *MOUNTAINCAR, f"run.episodes={episodes}",
            "run.state_interval_s=1e9", f"run.checkpoint_every={episodes}"]  # fmt: skip


def measure(
    backend: str, rounds: int, trials: int = TRIALS, episodes: int = EPISODES
) -> dict[str, list[float]]:
    """Aggregate steps/s of the four ways, one value per round."""
    from labrl.recipe import load_recipe

    base = recipe_overrides(backend, episodes)
    with_eq4, without = load_recipe(None, base), load_recipe(None, [*base, *no_eq4(episodes)])
    ways = {
        "lockstep": (lockstep_rate, with_eq4),
        "lockstep, no Eq. (4)": (lockstep_rate, without),
        "one after another": (alone_rate, with_eq4),
        "one after another, no Eq. (4)": (alone_rate, without),
    }
    seeds = list(range(trials))
    rates: dict[str, list[float]] = {name: [] for name in ways}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            order = list(enumerate(ways.items()))
            for k, (name, (rate, recipe)) in order if r % 2 == 0 else reversed(order):
                rates[name].append(rate(recipe, seeds, Path(tmp) / f"round{r}-way{k}"))
    return rates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=sorted(RECIPES), default="sim")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    rates = measure(args.backend, args.rounds)
    for name, v in rates.items():
        print(f"{args.backend} {name:30s} {np.median(v):8.0f} steps/s  {np.round(v).astype(int)}")
    alone = np.asarray(rates["one after another"])
    ratio = np.asarray(rates["lockstep"]) / alone
    bound = np.asarray(rates["lockstep, no Eq. (4)"]) / alone
    print(f"{args.backend} ratio {np.median(ratio):.2f} {np.round(ratio, 2)}")
    print(f"{args.backend} bound {np.median(bound):.2f} {np.round(bound, 2)}")


if __name__ == "__main__":
    main()
