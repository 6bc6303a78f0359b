"""Lab recipes: the YAML schema, loading, ``--set`` overrides and validation.

A recipe has the sections ``name``, ``env``, ``reservoir``, ``backend``,
``agent``, ``run`` and ``safety`` (docs/design.md, "Recipe"). Every key has a
default, so a recipe lists only what differs. Unknown keys, wrong types and
out-of-range values raise :class:`~labrl.errors.RecipeError` naming the file,
the dotted key and what was expected, before anything runs.

Each backend validates its own section (``backend.dde``, ``backend.awg_osc``
...) with its ``Settings`` model, found through the backend registry.

What is refused for every section alike, backend sections included:

- files and YAML outside the budgets of :mod:`labrl.recipe_file` (not a
  regular file, too large, too deep, an alias bomb, duplicate keys);
- numbers that are not finite, integers beyond 64 bits, and non-zero floats
  outside [1e-100, 1e100] in magnitude (no setting is that large or small;
  such values overflow in the models' arithmetic);
- a boolean or a string where a number is meant, and a number or a string
  where a boolean is meant (sections are validated in pydantic's strict mode;
  ``1e-5`` is read as a float, as YAML 1.2 reads it).

The replay memory's size is checked against the memory the machine has by
:func:`labrl.memory_budget.check_memory` (called by :func:`labrl.task.check_task`).
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from labrl.backend import backend_names, get_backend, settings_key
from labrl.errors import BackendUnavailable, RecipeError
from labrl.instrument_limits import awg_amplitude_vpp
from labrl.recipe_file import (
    MAX_DEPTH,
    MAX_VALUES,
    RecipeDumper,
    dotted,
    parse_yaml,
    read_recipe_file,
    recipe_error,
)
from labrl.recipe_steps import StepSchedule

AWG_VPP = awg_amplitude_vpp()

#: Magnitude limits of a non-zero float anywhere in a recipe.
MAX_MAGNITUDE, MIN_MAGNITUDE = 1e100, 1e-100
#: Integers anywhere in a recipe fit in 64 bits (numpy's int64).
MAX_INT = 2**63 - 1


class Section(BaseModel):
    """A recipe section: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid")


class EnvSection(Section):
    """The gymnasium task."""

    id: str = Field("CartPole-v0", description="gymnasium task id, e.g. CartPole-v0")
    kwargs: dict[str, Any] = Field(
        default_factory=dict,
        description="passed to gymnasium.make; e.g. {sutton_barto_reward: true} for CartPole",
    )
    obs_low: list[float] | None = Field(
        None, description="normalisation lower bounds per observation element (state units)"
    )
    obs_high: list[float] | None = Field(
        None,
        validate_default=True,
        description="normalisation upper bounds per observation element (state units)",
    )

    @field_validator("obs_high")
    @classmethod
    def _bounds_pair(cls, high: list[float] | None, info: ValidationInfo) -> list[float] | None:
        if "obs_low" not in info.data:  # obs_low itself failed; its error is reported
            return high
        low = info.data["obs_low"]
        if (low is None) != (high is None):
            raise ValueError("obs_low and obs_high must be given together")
        if low is not None:
            if len(low) != len(high):
                raise ValueError(
                    f"obs_low and obs_high must have the same length ({len(low)} and {len(high)})"
                )
            for i, (lo, hi) in enumerate(zip(low, high, strict=True)):
                if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                    raise ValueError(
                        f"each bound pair must be finite with high > low; element {i} has "
                        f"low {lo:g}, high {hi:g}"
                    )
        return high


class ReservoirSection(Section):
    """Input layer and virtual nodes, Eq. (1)-(2); the same meaning on every backend."""

    nodes: int = Field(600, ge=1, le=100_000, description="N, virtual nodes per input")
    node_interval_ns: float = Field(0.4, gt=0, le=1e6, description="theta, ns per node")
    input_scale: float = Field(
        1.18, ge=0, le=100, description="mu of Eq. (1), model units (MZM phase (pi/4) u)"
    )
    input_bias: float = Field(
        0.95, ge=-100, le=100, description="b of Eq. (1), model units (MZM phase (pi/4) u)"
    )
    mask_seed: int | None = Field(
        0,
        ge=0,
        description="seed of the (N_s+1) x N input mask; null: one mask per run.seed",
    )

    @property
    def input_period_ns(self) -> float:
        """T_m = N theta, the duration of one input in ns."""
        return self.nodes * self.node_interval_ns


class BackendSection(BaseModel):
    """Which reservoir runs, and each backend's own settings (``backend.<kind>``)."""

    model_config = ConfigDict(extra="allow")

    kind: str = Field("sim", description="sim | dde | awg-osc | a plugin's name")


class AgentSection(Section, StepSchedule):
    """Linear Q readout and Q-learning, Eq. (3)-(4) and Methods (its step schedule:
    :class:`~labrl.recipe_steps.StepSchedule`)."""

    alpha: float = Field(4.0e-4, gt=0, le=10, description="step size of Eq. (4)")
    gamma: float = Field(0.995, ge=0, le=1, description="discount rate of Eq. (4)")
    memory: int = Field(4000, ge=1, le=10_000_000, description="replay memory, transitions")
    batch: int = Field(256, ge=1, description="minibatch sampled per step")
    learn_start: int | None = Field(
        None, ge=1, description="transitions stored before learning starts (default: batch)"
    )
    readout: Literal["paper", "centered", "standardized"] = Field(
        "paper",
        description="what Eq. (3)-(4) see: paper: the raw node states v; centered: v - c and a "
        "constant 1, c each node's mean over readout_probes responses to random inputs, measured "
        "at the run's start; standardized: (v - c) / sigma and a constant 1 (labrl/readout.py)",
    )
    readout_bias: Annotated[float, Field(gt=0, allow_inf_nan=False)] | Literal["norm"] = Field(
        1.0,
        description="beta, the constant feature's size next to the centred node features: "
        "x = ((v - c) / beta, 1); norm: beta = ||c||, the size the node mean had in the "
        "paper's readout (alpha applies to x as it stands)",
    )
    readout_probes: int = Field(
        256, ge=2, le=100_000, description="random inputs whose responses give c (and sigma)"
    )
    update: Literal["sequential", "mean", "target", "double", "lstdq", "fqi"] = Field(
        "sequential",
        description="sequential: Eq. (4) per sample, as the weights stand (the paper's); mean: "
        "one averaged step per minibatch; target: Eq. (4) per sample with the max term from "
        "target weights copied every target_every minibatches; double: Double Q, the argmax by "
        "the live weights, its value by the target weights; lstdq, fqi: LSTD-Q or fitted Q "
        "iteration on the replay memory every solve_every steps (labrl/least_squares.py)",
    )
    solve_every: int = Field(2000, ge=1, description="lstdq/fqi: steps between solves")
    ridge: float = Field(10.0, gt=0, description="lstdq/fqi: lambda, units of sum x x^T")
    solve_rounds: int = Field(3, ge=1, description="LSPI rounds (lstdq) or iterations (fqi)")
    target_every: int = Field(
        100, ge=1, le=10_000_000, description="minibatches between target-weight refreshes, K"
    )
    nlms: bool = Field(
        False,
        description="normalised step: alpha / (nlms_eps + ||x||^2) instead of alpha (NLMS)",
    )
    nlms_eps: float = Field(1.0, gt=0, description="NLMS regulariser, units of ||x||^2")
    epsilon_min: float = Field(0.01, ge=0, le=1, description="eps0 of the epsilon schedule")
    epsilon_decay: float = Field(
        0.04, ge=0, description="k_eps: eps = eps0 + (1-eps0) exp(-k n_ep)"
    )
    eval_epsilon: float = Field(0.0, ge=0, le=1, description="epsilon for frozen-weight evaluation")
    bootstrap_truncated: bool = Field(
        True,
        description="bootstrap at the time limit (gymnasium >= 1.0); false: treat it as "
        "terminal, as gym's single done flag did when the paper was written",
    )
    weight_init: float = Field(0.1, ge=0, description="initial weights uniform in [-w, w]")
    replay_storage: Literal["auto", "float32", "codes"] = Field(
        "auto",
        description="node states in the replay memory: codes (the backend's ADC codes where "
        "exact: sim's uint8, 4x less memory and state, identical results), float32, or auto: "
        "codes where the compiled update decodes them with one multiply-add (sim's ADC "
        "grid, awg-osc's uint16 code sums), else float32 (docs/benchmarks.md)",
    )

    @property
    def learning_starts(self) -> int:
        """Transitions stored before Eq. (4) is first applied (``learn_start``, else ``batch``)."""
        return self.learn_start or self.batch

    @model_validator(mode="after")
    def _batch_fits(self) -> AgentSection:
        if self.batch > self.memory:
            raise ValueError(f"batch ({self.batch}) must not exceed memory ({self.memory})")
        if self.update == "mean" and (self.readout != "paper" or self.nlms):
            raise ValueError("update 'mean' (the averaged step) takes the paper's readout only")
        return self


class RunSection(Section):
    """Length, seed and records of a run."""

    episodes: int = Field(300, ge=1, le=10_000_000, description="training episodes")
    seed: int = Field(0, ge=0, description="seed of the run (environment, agent, noise)")
    checkpoint_every: int = Field(1, ge=1, description="save readout weights every N episodes")
    state_interval_s: float = Field(
        2.0,
        ge=0,
        description="save the resumable state at an episode end at most this often, s "
        "(0: every episode); a resumed run re-plays the episodes after the last save",
    )


class SafetySection(Section):
    """Hardware limits, enforced before anything is sent."""

    max_awg_vpp: float = Field(
        AWG_VPP[1],
        ge=AWG_VPP[0],
        le=AWG_VPP[1],
        description=f"AWG channel amplitude limit, Vpp (instrument: {AWG_VPP[0]}-{AWG_VPP[1]})",
    )


class Recipe(Section):
    """A fully validated lab recipe."""

    name: str = Field(
        "cartpole-sim", min_length=1, max_length=100, description="run name, part of the run dir"
    )
    env: EnvSection = Field(default_factory=EnvSection)
    reservoir: ReservoirSection = Field(default_factory=ReservoirSection)
    backend: BackendSection = Field(default_factory=BackendSection)
    agent: AgentSection = Field(default_factory=AgentSection)
    run: RunSection = Field(default_factory=RunSection)
    safety: SafetySection = Field(default_factory=SafetySection)

    _backend_settings: dict[str, BaseModel] = PrivateAttr(default_factory=dict)
    _source: str = PrivateAttr("<recipe>")
    _overridden: frozenset[str] = PrivateAttr(frozenset())

    @field_validator("name")
    @classmethod
    def _name_is_path_safe(cls, v: str) -> str:
        if any(c in v for c in "/\\\0") or v in {".", ".."}:
            raise ValueError("must not contain path separators")
        if not v.isprintable():
            raise ValueError("must not contain control characters")
        return v

    @property
    def source(self) -> str:
        """The file (or ``<default>``) the recipe was read from."""
        return self._source

    def where(self, key: str) -> str:
        """Where the value of ``key`` came from: ``--set K`` if an override touched it, else
        the recipe's file."""
        return _where(key, self._source, self._overridden)

    def error(self, key: str, message: str) -> RecipeError:
        """A :class:`RecipeError` for ``key``, naming the file or ``--set`` it came from."""
        return recipe_error(self.where(key), key, message)

    def backend_settings(self, kind: str | None = None) -> BaseModel:
        """The validated settings of ``kind`` (default: the active backend), in strict mode."""
        kind = kind or self.backend.kind
        if kind not in self._backend_settings:
            cls = get_backend(kind)
            raw = getattr(self.backend, settings_key(kind), None)
            self._backend_settings[kind] = cls.Settings.model_validate(
                {} if raw is None else raw,
                strict=True,
                context={"reservoir": self.reservoir, "safety": self.safety},
            )
        return self._backend_settings[kind]

    def to_dict(self) -> dict[str, Any]:
        """The fully resolved recipe, with the active backend's settings filled in."""
        data = self.model_dump(mode="json")
        key = settings_key(self.backend.kind)
        with contextlib.suppress(BackendUnavailable):
            data["backend"][key] = self.backend_settings().model_dump(mode="json")
        return data

    def to_yaml(self) -> str:
        """The fully resolved recipe as YAML (what ``recipe.yaml`` stores)."""
        return yaml.dump(self.to_dict(), Dumper=RecipeDumper, sort_keys=False)


#: The packaged default: CartPole-v0 on ``sim`` with the experiment's drive.
DEFAULT_RECIPE: dict[str, Any] = {
    "name": "cartpole-sim",
    "env": {"id": "CartPole-v0", "kwargs": {"sutton_barto_reward": True}},
}


# -- messages --------------------------------------------------------------------
def _where(key: str, source: str, overridden: frozenset[str]) -> str:
    """``--set K`` if the override of K set ``key`` (or a section around it), else ``source``."""
    hit = sorted(
        k for k in overridden if key == k or key.startswith(k + ".") or k.startswith(key + ".")
    )
    return f"--set {hit[0]}" if hit else source


def _describe_error(err: dict[str, Any]) -> tuple[str, str]:
    key = dotted(err["loc"])
    msg = err["msg"]
    if err["type"] == "value_error" and "error" in err.get("ctx", {}):
        msg = str(err["ctx"]["error"])  # a validator's own words, without "Value error, "
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif "input" in err and err["type"] != "missing" and not isinstance(err["input"], dict):
        shown = repr(err["input"])
        if len(shown) > 60:
            shown = shown[:57] + "..."
        msg = f"{msg} (got {shown})"
    return key, msg


# -- --set -----------------------------------------------------------------------
def _split_override(item: str) -> tuple[str, Any]:
    if "=" not in item:
        raise recipe_error("--set", item, "expected KEY=VALUE, e.g. reservoir.input_bias=0.0")
    key, _, text = item.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not key or any(not part.strip() for part in parts):
        raise recipe_error("--set", item, "expected a dotted key, e.g. agent.alpha=1e-4")
    if len(parts) > MAX_DEPTH:
        raise recipe_error("--set", key, f"a key nested deeper than {MAX_DEPTH} levels")
    value = parse_yaml(text, f"--set {key}", tuple(parts)) if text.strip() else None
    return key, value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> tuple[dict[str, Any], set[str]]:
    """Apply ``KEY=VALUE`` items (dotted keys, YAML values) to a copy of ``data``.

    Returns the new dict and the set of keys that were overridden.
    """
    data = copy.deepcopy(data)
    keys = set()
    for item in overrides:
        key, value = _split_override(item)
        node = data
        parts = key.split(".")
        for i, part in enumerate(parts[:-1]):
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise recipe_error("--set", ".".join(parts[: i + 1]), "is not a section")
            node = nxt
        node[parts[-1]] = value
        keys.add(key)
    return data, keys


# -- validation ------------------------------------------------------------------
def _check_values(data: dict[str, Any], where: Callable[[str], str]) -> None:
    """Refuse, in every section alike: non-finite numbers, floats beyond
    MIN_MAGNITUDE..MAX_MAGNITUDE, integers beyond 64 bits, keys that are not text,
    nesting deeper than MAX_DEPTH and more than MAX_VALUES values. Iterative, so any
    depth is refused without recursion."""
    stack: list[tuple[tuple[Any, ...], Any, int]] = [((), data, 0)]
    count = 0

    def refuse(path: tuple[Any, ...], message: str) -> RecipeError:
        key = dotted(path)
        return recipe_error(where(key), key, message)

    while stack:
        path, value, depth = stack.pop()
        count += 1
        if count > MAX_VALUES:
            raise refuse((), f"more than {MAX_VALUES} values")
        if isinstance(value, dict | list | tuple):
            if depth >= MAX_DEPTH:
                raise refuse(path, f"nesting deeper than {MAX_DEPTH} levels")
            if isinstance(value, dict):
                for k, v in value.items():
                    if not isinstance(k, str):
                        raise refuse(path, f"the key {k!r} is not text")
                    stack.append(((*path, k), v, depth + 1))
            else:
                stack.extend(((*path, i), v, depth + 1) for i, v in enumerate(value))
        elif isinstance(value, bool):
            continue
        elif isinstance(value, int):
            if abs(value) > MAX_INT:
                raise refuse(path, "integer out of range (more than 64 bits)")
        elif isinstance(value, float):
            if not math.isfinite(value):
                raise refuse(path, f"must be a finite number (got {value})")
            if value and not MIN_MAGNITUDE <= abs(value) <= MAX_MAGNITUDE:
                raise refuse(
                    path,
                    f"{value:g} is out of range: numbers are 0 or "
                    f"{MIN_MAGNITUDE:g} to {MAX_MAGNITUDE:g} in magnitude",
                )


def validate_recipe(
    data: Any, source: str = "<recipe>", overridden: set[str] | None = None
) -> Recipe:
    """Validate a recipe mapping; raise :class:`RecipeError` naming source and key.

    Every section, backend sections included, is validated in pydantic's strict
    mode after the checks every value passes (finite numbers within range, text
    keys, bounded nesting).
    """
    done = frozenset(overridden or ())
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise recipe_error(
            source, "", f"a recipe must be a mapping of sections, got {type(data).__name__}"
        )

    def where(key: str) -> str:
        return _where(key, source, done)

    _check_values(data, where)
    try:
        recipe = Recipe.model_validate(data, strict=True)
    except ValidationError as exc:
        errors = [_describe_error(e) for e in exc.errors()]
        key, msg = errors[0]
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise recipe_error(where(key), key, msg + more) from None
    recipe._source = source
    recipe._overridden = done

    # The backend sections: the active kind must exist; every section present
    # must be a known backend and validate against that backend's Settings.
    extras = dict(recipe.backend.model_extra or {})
    known = {settings_key(n): n for n in backend_names()}
    try:
        get_backend(recipe.backend.kind)
    except BackendUnavailable as exc:
        raise recipe.error("backend.kind", str(exc)) from None
    kinds = {settings_key(recipe.backend.kind): recipe.backend.kind}
    for section in extras:
        if section not in known:
            raise recipe.error(
                f"backend.{section}", f"unknown backend section; known: {', '.join(sorted(known))}"
            )
        kinds[section] = known[section]
    for section, kind in kinds.items():
        try:
            recipe.backend_settings(kind)
        except BackendUnavailable as exc:
            if kind == recipe.backend.kind:
                raise recipe.error("backend.kind", str(exc)) from None
        except ValidationError as exc:
            errors = [_describe_error(e) for e in exc.errors()]
            key, msg = errors[0]
            key = f"backend.{section}" + (f".{key}" if key else "")
            more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
            raise recipe.error(key, msg + more) from None
    return recipe


def load_recipe(path: str | Path | None = None, overrides: list[str] | None = None) -> Recipe:
    """Load and validate a recipe file (or the packaged default) with ``--set`` overrides.

    The checks that need the task or the machine are :func:`labrl.task.check_task`'s.
    """
    if path is None:
        data, source = copy.deepcopy(DEFAULT_RECIPE), "<default recipe>"
    else:
        data, source = read_recipe_file(path), str(path)
    data, keys = apply_overrides(data, overrides or [])
    return validate_recipe(data, source, keys)
