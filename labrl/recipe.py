"""Lab recipes: the YAML schema, loading, ``--set`` overrides and validation.

A recipe has the sections ``name``, ``env``, ``reservoir``, ``backend``,
``agent``, ``run`` and ``safety`` (DESIGN.md, "Recipe"). Every key has a
default, so a recipe lists only what differs. Unknown keys, wrong types and
out-of-range values raise :class:`~labrl.errors.RecipeError` naming the file,
the dotted key and what was expected, before anything runs.

Each backend validates its own section (``backend.dde``, ``backend.awg_osc``
...) with its ``Settings`` model, found through the backend registry.
"""

from __future__ import annotations

import contextlib
import copy
import math
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from labrl.backend import backend_names, get_backend, settings_key
from labrl.errors import BackendUnavailable, RecipeError
from labrl.instrument_limits import awg_amplitude_vpp

AWG_VPP = awg_amplitude_vpp()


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
        None, description="normalisation upper bounds per observation element (state units)"
    )

    @model_validator(mode="after")
    def _bounds_pair(self) -> EnvSection:
        if (self.obs_low is None) != (self.obs_high is None):
            raise ValueError("obs_low and obs_high must be given together")
        if self.obs_low is not None:
            if len(self.obs_low) != len(self.obs_high):
                raise ValueError("obs_low and obs_high must have the same length")
            for lo, hi in zip(self.obs_low, self.obs_high, strict=True):
                if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                    raise ValueError(
                        f"each bound pair must be finite with high > low, got [{lo}, {hi}]"
                    )
        return self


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


class AgentSection(Section):
    """Linear Q readout and Q-learning, Eq. (3)-(4) and Methods."""

    alpha: float = Field(4.0e-4, gt=0, le=10, description="step size of Eq. (4)")
    gamma: float = Field(0.995, ge=0, le=1, description="discount rate of Eq. (4)")
    memory: int = Field(4000, ge=1, le=10_000_000, description="replay memory, transitions")
    batch: int = Field(256, ge=1, description="minibatch sampled per step")
    learn_start: int | None = Field(
        None, ge=1, description="transitions stored before learning starts (default: batch)"
    )
    update: Literal["sequential", "mean"] = Field(
        "sequential",
        description="sequential: Eq. (4) per sample, as the weights stand; mean: one averaged",
    )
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

    @property
    def learning_starts(self) -> int:
        """Transitions stored before Eq. (4) is first applied (``learn_start``, else ``batch``)."""
        return self.learn_start or self.batch

    @model_validator(mode="after")
    def _batch_fits(self) -> AgentSection:
        if self.batch > self.memory:
            raise ValueError(f"batch ({self.batch}) must not exceed memory ({self.memory})")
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

    name: str = Field("cartpole-sim", min_length=1, description="run name, part of the run dir")
    env: EnvSection = Field(default_factory=EnvSection)
    reservoir: ReservoirSection = Field(default_factory=ReservoirSection)
    backend: BackendSection = Field(default_factory=BackendSection)
    agent: AgentSection = Field(default_factory=AgentSection)
    run: RunSection = Field(default_factory=RunSection)
    safety: SafetySection = Field(default_factory=SafetySection)

    _backend_settings: dict[str, BaseModel] = PrivateAttr(default_factory=dict)
    _source: str = PrivateAttr("<recipe>")

    @field_validator("name")
    @classmethod
    def _name_is_path_safe(cls, v: str) -> str:
        if any(c in v for c in "/\\\0") or v in {".", ".."}:
            raise ValueError("must not contain path separators")
        return v

    @property
    def source(self) -> str:
        """The file (or ``<default>``) the recipe was read from."""
        return self._source

    def backend_settings(self, kind: str | None = None) -> BaseModel:
        """The validated settings of ``kind`` (default: the active backend)."""
        kind = kind or self.backend.kind
        if kind not in self._backend_settings:
            cls = get_backend(kind)
            raw = getattr(self.backend, settings_key(kind), None) or {}
            self._backend_settings[kind] = cls.Settings.model_validate(
                raw, context={"reservoir": self.reservoir, "safety": self.safety}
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
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


#: The packaged default: CartPole-v0 on ``sim`` with the experiment's drive.
DEFAULT_RECIPE: dict[str, Any] = {
    "name": "cartpole-sim",
    "env": {"id": "CartPole-v0", "kwargs": {"sutton_barto_reward": True}},
}


def _describe_error(err: dict[str, Any]) -> tuple[str, str]:
    key = ".".join(str(p) for p in err["loc"])
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif "input" in err and err["type"] not in {"missing"}:
        shown = repr(err["input"])
        if len(shown) > 60:
            shown = shown[:57] + "..."
        msg = f"{msg} (got {shown})"
    return key, msg


def _split_override(item: str) -> tuple[str, Any]:
    if "=" not in item:
        raise RecipeError("--set", item, "expected KEY=VALUE, e.g. reservoir.input_bias=0.0")
    key, _, text = item.partition("=")
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise RecipeError("--set", item, "expected a dotted key, e.g. agent.alpha=1e-4")
    try:
        value = yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError as exc:
        raise RecipeError("--set", key, f"value is not valid YAML: {exc}") from None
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
                raise RecipeError("--set", ".".join(parts[: i + 1]), "is not a section")
            node = nxt
        node[parts[-1]] = value
        keys.add(key)
    return data, keys


def validate_recipe(
    data: Any, source: str = "<recipe>", overridden: set[str] | None = None
) -> Recipe:
    """Validate a recipe mapping; raise :class:`RecipeError` naming source and key."""
    overridden = overridden or set()
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise RecipeError(
            source, "", f"a recipe must be a mapping of sections, got {type(data).__name__}"
        )

    def where(key: str) -> str:
        hit = [
            k for k in overridden if key == k or key.startswith(k + ".") or k.startswith(key + ".")
        ]
        return f"--set {hit[0]}" if hit else source

    try:
        recipe = Recipe.model_validate(data)
    except ValidationError as exc:
        errors = [_describe_error(e) for e in exc.errors()]
        key, msg = errors[0]
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise RecipeError(where(key), key, msg + more) from None
    recipe._source = source

    # The backend sections: the active kind must exist; every section present
    # must be a known backend and validate against that backend's Settings.
    extras = dict(recipe.backend.model_extra or {})
    known = {settings_key(n): n for n in backend_names()}
    try:
        get_backend(recipe.backend.kind)
    except BackendUnavailable as exc:
        raise RecipeError(where("backend.kind"), "backend.kind", str(exc)) from None
    kinds = {settings_key(recipe.backend.kind): recipe.backend.kind}
    for section in extras:
        if section not in known:
            raise RecipeError(
                where(f"backend.{section}"),
                f"backend.{section}",
                f"unknown backend section; known: {', '.join(sorted(known))}",
            )
        kinds[section] = known[section]
    for section, kind in kinds.items():
        try:
            recipe.backend_settings(kind)
        except BackendUnavailable as exc:
            if kind == recipe.backend.kind:
                raise RecipeError(where("backend.kind"), "backend.kind", str(exc)) from None
        except ValidationError as exc:
            errors = [_describe_error(e) for e in exc.errors()]
            key, msg = errors[0]
            key = f"backend.{section}" + (f".{key}" if key else "")
            more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
            raise RecipeError(where(key), key, msg + more) from None
    return recipe


def read_recipe_file(path: str | Path) -> dict[str, Any]:
    """Read a recipe YAML file into a mapping; errors name the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise RecipeError(str(path), "", "recipe file not found") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise RecipeError(str(path), "", f"cannot read recipe: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise RecipeError(str(path), "", f"malformed YAML{line}: {problem}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise RecipeError(str(path), "", "a recipe must be a mapping of sections")
    return data


def load_recipe(path: str | Path | None = None, overrides: list[str] | None = None) -> Recipe:
    """Load and validate a recipe file (or the packaged default) with ``--set`` overrides."""
    if path is None:
        data, source = copy.deepcopy(DEFAULT_RECIPE), "<default recipe>"
    else:
        data, source = read_recipe_file(path), str(path)
    data, keys = apply_overrides(data, overrides or [])
    return validate_recipe(data, source, keys)
