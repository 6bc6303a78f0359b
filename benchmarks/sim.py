"""``labrl bench`` figures of the ``sim`` backend (docs/benchmarks.md)."""

from __future__ import annotations

import numpy as np

from benchmarks.training import lockstep_throughput, training_throughput
from labrl.bench import Figure, time_per_call

CARTPOLE = ["env.id=CartPole-v0", "env.kwargs={sutton_barto_reward: true}", "backend.kind=sim"]
MOUNTAINCAR = ["env.id=MountainCar-v0", "env.kwargs={}", "agent.alpha=1e-5", "backend.kind=sim"]


def figures(backend: str | None, quick: bool) -> dict[str, Figure]:
    """sim.respond_us, sim.decision_us, train.sim.<task>.steps_per_s, lockstep16.sim.*."""
    if backend not in (None, "sim"):
        return {}
    from labrl.agent import LinearQAgent, initial_weights
    from labrl.loop import make_encoder
    from labrl.recipe import load_recipe
    from labrl.task import make_env
    from sim_backend.elm import SimBackend

    recipe = load_recipe(None)
    rng = np.random.default_rng(0)
    sim = SimBackend.from_recipe(recipe, rng)
    env = make_env(recipe)
    obs, _ = env.reset(seed=0)
    env.close()
    encoder = make_encoder(recipe, env)
    agent = LinearQAgent(initial_weights(rng, 2, sim.n_nodes), 4e-4, 0.995, rng)
    u = encoder.encode(obs)
    calls = 2000 if quick else 20000
    reps = 3 if quick else 7
    out = {
        "sim.respond_us": time_per_call(lambda: sim.respond(u), calls=calls, repeats=reps),
        "sim.decision_us": time_per_call(
            lambda: agent.act(sim.respond(encoder.encode(obs)), 0.0), calls=calls, repeats=reps
        ),
        "train.sim.CartPole-v0.steps_per_s": training_throughput(CARTPOLE, quick),
        "train.sim.MountainCar-v0.steps_per_s": training_throughput(MOUNTAINCAR, quick),
    }
    lock = lockstep_throughput(MOUNTAINCAR, trials=16, episodes=8, quick=quick)
    out.update({f"lockstep16.sim.MountainCar-v0.{k}": v for k, v in lock.items()})
    return out
