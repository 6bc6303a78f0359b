"""The task: a gymnasium environment checked for a linear Q readout, and its score.

``make_env`` builds ``env.id`` with ``env.kwargs`` and refuses what the
readout cannot drive (non-Discrete actions, non-Box observations);
``standard_score`` is the task's reported return whatever reward shaping
trains; ``reward_threshold`` is gymnasium's "solved" level.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import gymnasium as gym

from labrl.encoding import task_family
from labrl.errors import InputError
from labrl.recipe import Recipe


def make_env(recipe: Recipe) -> gym.Env:
    """``gymnasium.make(env.id, **env.kwargs)``, checked: Box observations, Discrete actions."""
    env_id = recipe.env.id
    try:
        with warnings.catch_warnings():
            # The paper's tasks are the v0 versions; gymnasium flags them as out of date.
            warnings.filterwarnings("ignore", message=".*is out of date.*")
            env = gym.make(env_id, **recipe.env.kwargs)
    except gym.error.Error as exc:
        raise InputError(f"env.id: cannot make task {env_id!r}: {exc}") from None
    except TypeError as exc:
        raise InputError(f"env.kwargs: {env_id} does not accept them: {exc}") from None
    except ImportError as exc:
        raise InputError(
            f"env.id: task {env_id!r} needs a package that is missing: {exc}"
        ) from None
    if not isinstance(env.action_space, gym.spaces.Discrete):
        env.close()
        raise InputError(
            f"env.id: {env_id} has a {type(env.action_space).__name__} action space; "
            "the linear Q readout needs a Discrete one"
        )
    if not isinstance(env.observation_space, gym.spaces.Box):
        env.close()
        raise InputError(
            f"env.id: {env_id} has a {type(env.observation_space).__name__} observation "
            "space; a Box is needed"
        )
    return env


def standard_score(env_id: str) -> Callable[[int, float], float]:
    """The task's standard score of an episode from (steps, summed training reward).

    CartPole: steps balanced (whatever reward shaping trains); MountainCar:
    -steps. Other tasks: the summed reward as the environment gives it.
    """
    family = task_family(env_id)
    if family == "CartPole":
        return lambda steps, reward: float(steps)
    if family == "MountainCar":
        return lambda steps, reward: -float(steps)
    return lambda steps, reward: float(reward)


def reward_threshold(env_id: str) -> float | None:
    """gymnasium's reward_threshold of the task (CartPole-v0 195, MountainCar-v0 -110)."""
    try:
        return gym.spec(env_id).reward_threshold
    except gym.error.Error:
        return None
