"""Where one training step's time goes: ``python -m benchmarks.step_profile [--set K=V]...``.

Times each part of a `sim` CartPole-v0 training step alone, in one process,
with the replay memory full (4,000 transitions): the reservoir's answer,
``env.step``, Eq. (1)'s encoding, acting, storing the transition, drawing
the minibatch's indices and the compiled Eq. (4) update; then a whole
training step through :func:`benchmarks.training.training_throughput`.
The whole step minus the parts is the loop's own Python (docs/benchmarks.md).
"""

from __future__ import annotations

import sys

import numpy as np

from benchmarks.training import training_throughput
from labrl.bench import time_per_call


def parts_us(overrides: list[str]) -> dict[str, float]:
    """Median us per call of each part of a training step, and the whole step."""
    from labrl.agent import Readouts, initial_weights
    from labrl.loop import Seeds, make_backend, make_encoder
    from labrl.recipe import load_recipe
    from labrl.replay import stored_levels
    from labrl.task import make_env

    recipe = load_recipe(None, overrides)
    ag = recipe.agent
    env = make_env(recipe)
    obs, _ = env.reset(seed=0)
    encoder = make_encoder(recipe, env)
    s = Seeds(0)
    with make_backend(recipe) as backend:
        n = backend.n_nodes
        w = initial_weights(s.weights(), int(env.action_space.n), n, ag.weight_init)[None]
        levels = stored_levels(ag.replay_storage, backend.node_levels)
        ro = Readouts(w, [s.agent()], ag.alpha, ag.gamma, ag.update, ag.memory, ag.batch,
                      node_levels=levels)  # fmt: skip
        agent, memory = ro.agents[0], ro.memories[0]
        rng = np.random.default_rng(0)
        v = backend.respond(encoder.encode(obs))
        for k in range(ag.memory):  # full memory of episodes of 20 steps
            v_next = backend.respond(rng.uniform(-1, 1, n))
            memory.add(v, k % 2, 1.0, v_next, k % 20 == 19)
            v = backend.respond(rng.uniform(-1, 1, n)) if k % 20 == 19 else v_next
        u = encoder.encode(obs)
        state = {"obs": obs}

        def env_step() -> None:
            o, _, term, trunc, _ = env.step(int(rng.integers(2)))
            if term or trunc:
                o, _ = env.reset()
            state["obs"] = o

        V = np.asarray(backend.respond_batch(u[None]), np.float32)
        parts = {
            "respond_batch": lambda: backend.respond_batch(u[None]),
            "env.step": env_step,
            "encode": lambda: encoder.encode(state["obs"]),
            "act": lambda: agent.act(V[0], 0.01),
            "memory.add": lambda: memory.add(V[0], 1, 1.0, V[0], False),
            "sample_indices": lambda: memory.sample_indices(agent.rng, ag.batch),
            "learn (sample + Eq. 4 + check)": lambda: ro.learn([0]),
        }
        out = {k: time_per_call(f, calls=300, repeats=5)["median"] for k, f in parts.items()}
    env.close()
    out["whole step"] = 1e6 / training_throughput(overrides, quick=True)["median"]
    return out


if __name__ == "__main__":
    sets = [a for i, a in enumerate(sys.argv[1:]) if sys.argv[i] == "--set"]
    res = parts_us(sets)
    parts = sum(v for k, v in res.items() if k not in ("whole step", "sample_indices"))
    for k, v in res.items():
        print(f"{k:32s} {v:7.1f} us")
    print(f"{'loop Python (whole - parts)':32s} {res['whole step'] - parts:7.1f} us")
