"""The task: a gymnasium environment checked for a linear Q readout, and its score.

``make_env`` builds ``env.id`` with ``env.kwargs`` and refuses what the
readout cannot drive (non-Discrete actions, non-Box observations) and what a
lab run cannot use (a ``render_mode``, a time limit below one step, arguments
the task does not take or of another type than their default);
``check_task`` is every check of a recipe that needs the task or the machine
(the task built, not run; the observation bounds; the replay memory), shared
by ``labrl validate``, ``labrl run`` and ``labrl sweep``. ``standard_score``
is the task's reported return whatever reward shaping trains;
``reward_threshold`` is gymnasium's "solved" level.
"""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym

from labrl.encoding import observation_bounds, task_family
from labrl.memory_budget import check_memory
from labrl.recipe import Recipe

#: Arguments of ``gymnasium.make`` itself (the others go to the task's constructor).
_MAKE_ARGUMENTS = {"max_episode_steps", "disable_env_checker"}


def _kind_of(value: Any) -> str | None:
    """The recipe-level type of a constructor default: a boolean, a number, text (else None)."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "text"
    return None


def _check_kwargs(recipe: Recipe) -> None:
    """Refuse ``env.kwargs`` a lab run cannot use, before the task is built.

    ``render_mode`` must be absent or null (a lab run renders nothing),
    ``max_episode_steps`` a whole number >= 1, and every argument of the task's
    constructor of the type of its default (a boolean for a boolean, a number
    for a number, text for text); an argument the constructor does not take is
    refused with the ones it does.
    """
    env_id, kwargs = recipe.env.id, recipe.env.kwargs
    if kwargs.get("render_mode") is not None:
        raise recipe.error(
            "env.kwargs.render_mode",
            f"a lab run renders nothing; remove it or set it to null "
            f"(got {kwargs['render_mode']!r})",
        )
    steps = kwargs.get("max_episode_steps")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise recipe.error(
            "env.kwargs.max_episode_steps", f"must be a whole number >= 1 (got {steps!r})"
        )
    checker = kwargs.get("disable_env_checker")
    if checker is not None and not isinstance(checker, bool):
        raise recipe.error(
            "env.kwargs.disable_env_checker", f"must be true or false (got {checker!r})"
        )
    try:
        spec = gym.spec(env_id)
    except gym.error.Error as exc:
        raise recipe.error("env.id", f"cannot make task {env_id!r}: {exc}") from None
    params = _constructor_parameters(spec)
    if params is None:
        return
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    names = sorted(
        n
        for n, p in params.items()
        if p.kind is not inspect.Parameter.VAR_KEYWORD and n != "render_mode"
    )
    for name, value in kwargs.items():
        if name in _MAKE_ARGUMENTS or name == "render_mode":
            continue
        param = params.get(name)
        if param is None:
            if takes_any:
                continue
            raise recipe.error(
                f"env.kwargs.{name}",
                f"{env_id} takes no such argument; it takes: {', '.join(names) or 'none'}",
            )
        default = param.default
        if default is inspect.Parameter.empty or value is None:
            continue
        kind = _kind_of(default)
        if kind is not None and _kind_of(value) != kind:
            raise recipe.error(
                f"env.kwargs.{name}", f"must be {kind} like its default {default!r} (got {value!r})"
            )


def _constructor_parameters(spec: gym.envs.registration.EnvSpec) -> dict | None:
    """The parameters of the task's constructor (None if they cannot be read)."""
    try:
        creator = spec.entry_point
        if isinstance(creator, str):
            creator = gym.envs.registration.load_env_creator(creator)
        target = creator.__init__ if inspect.isclass(creator) else creator
        params = dict(inspect.signature(target).parameters)
    except Exception:  # a third-party entry point: make() reports why it fails
        return None
    params.pop("self", None)
    return params


def make_env(recipe: Recipe) -> gym.Env:
    """``gymnasium.make(env.id, **env.kwargs)``, checked: Box observations, Discrete actions.

    Raises:
        RecipeError: naming ``env.id`` or ``env.kwargs.<name>`` and the file or ``--set``.
    """
    env_id = recipe.env.id
    _check_kwargs(recipe)
    try:
        with warnings.catch_warnings():
            # The paper's tasks are the v0 versions; gymnasium flags them as out of date.
            warnings.filterwarnings("ignore", message=".*is out of date.*")
            env = gym.make(env_id, **recipe.env.kwargs)
    except gym.error.Error as exc:
        raise recipe.error("env.id", f"cannot make task {env_id!r}: {exc}") from None
    except ImportError as exc:
        raise recipe.error(
            "env.id", f"task {env_id!r} needs a package that is missing: {exc}"
        ) from None
    except Exception as exc:  # the task's own constructor refusing its arguments
        raise recipe.error(
            "env.kwargs", f"{env_id} refuses them: {type(exc).__name__}: {exc}"
        ) from None
    if not isinstance(env.action_space, gym.spaces.Discrete):
        env.close()
        raise recipe.error(
            "env.id",
            f"{env_id} has a {type(env.action_space).__name__} action space; "
            "the linear Q readout needs a Discrete one",
        )
    if not isinstance(env.observation_space, gym.spaces.Box):
        env.close()
        raise recipe.error(
            "env.id",
            f"{env_id} has a {type(env.observation_space).__name__} observation "
            "space; a Box is needed",
        )
    return env


def check_task(recipe: Recipe, trials: int = 1) -> None:
    """Every check of ``recipe`` that needs the task or the machine, before anything is made.

    Builds the task with gymnasium (without running it), checks the observation
    bounds against its observation space, and the replay memory of ``trials``
    trials run together against the memory available. ``labrl validate``,
    ``labrl run`` and ``labrl sweep`` call it, so the same bad input gives the
    same message.

    Raises:
        RecipeError: naming the file (or ``--set``), the dotted key and what was expected.
    """
    env = make_env(recipe)
    try:
        space = env.observation_space
        key = "env.obs_low" if recipe.env.obs_low is not None else "env.id"
        observation_bounds(
            recipe.env.id,
            space.low,
            space.high,
            recipe.env.obs_low,
            recipe.env.obs_high,
            source=recipe.where(key),
        )
    finally:
        env.close()
    check_memory(recipe, trials)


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
