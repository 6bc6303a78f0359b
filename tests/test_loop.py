"""play_episode(): what one episode stores in the replay memory at its end."""

from __future__ import annotations

import numpy as np
import pytest

from labrl.backend import get_backend
from labrl.loop import Seeds, make_encoder, make_learner, play_episode
from labrl.recipe import load_recipe
from labrl.task import make_env


@pytest.mark.parametrize("bootstrap_truncated", [True, False])
def test_time_limit_is_terminal_only_when_the_recipe_says_so(bootstrap_truncated):
    # MountainCar never reaches the flag in 6 steps: the episode ends by its time limit
    recipe = load_recipe(
        None,
        [
            "env.id=MountainCar-v0",
            "env.kwargs={max_episode_steps: 6}",
            f"agent.bootstrap_truncated={str(bootstrap_truncated).lower()}",
            "agent.batch=2",
        ],
    )
    env = make_env(recipe)
    encoder = make_encoder(recipe, env)
    seeds = Seeds(0)
    backend = get_backend("sim").from_recipe(recipe, seeds.backend())
    backend.open()
    agent, memory = make_learner(recipe, seeds, 3, recipe.reservoir.nodes)
    steps, reward_sum = play_episode(env, encoder, backend, agent, 1.0, 0, memory, recipe.agent)
    backend.close()
    assert (steps, reward_sum, memory.size) == (6, -6.0, 6)
    # only the time-limit step may be stored as terminal, and only when asked
    assert not memory.terminated[:5].any()
    assert bool(memory.terminated[5]) is (not bootstrap_truncated)
    # the stored next state is the one the next step acted on
    assert np.array_equal(memory.v_next[:5], memory.v[1:6])
