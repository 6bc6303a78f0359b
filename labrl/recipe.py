"""Lab recipes: the YAML schema, loading, ``--set`` overrides and validation.

A recipe has the sections ``name``, ``env``, ``reservoir``, ``backend``,
``agent``, ``run`` and ``safety`` (docs/design.md, "Recipe"). Every key has a
default, so a recipe lists only what differs. Unknown keys, wrong types and
out-of-range values raise :class:`~labrl.errors.RecipeError` naming the file,
the dotted key and what was expected, before anything runs.

Each backend validates its own section (``backend.dde``, ``backend.awg_osc``
...) with its ``Settings`` model, found through the backend registry.

What is refused for every section alike, backend sections included:

- files that are not regular (a FIFO, a directory, a device), checked with
  ``os.stat`` before opening and opened non-blocking; files over
  :data:`MAX_RECIPE_BYTES`;
- YAML with a duplicate key at any depth, a key that is not text, nesting
  deeper than :data:`MAX_DEPTH`, or more than :data:`MAX_VALUES` values once
  aliases are expanded (an alias bomb is refused from its node graph, before
  anything is expanded);
- numbers that are not finite, integers beyond 64 bits, and non-zero floats
  outside [1e-100, 1e100] in magnitude (no setting is that large or small;
  such values overflow in the models' arithmetic);
- a boolean or a string where a number is meant, and a number or a string
  where a boolean is meant (sections are validated in pydantic's strict mode;
  ``1e-5`` is read as a float, as YAML 1.2 reads it).

The replay memory's size is checked against the memory the machine has by
:func:`check_memory` (called by :func:`labrl.task.check_task`).
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import re
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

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

AWG_VPP = awg_amplitude_vpp()

#: Largest recipe file read, bytes (a recipe is a few hundred).
MAX_RECIPE_BYTES = 1 << 20
#: Deepest nesting of mappings and lists, aliases expanded (a recipe needs 4).
MAX_DEPTH = 32
#: Most values (mappings, lists, scalars) in a recipe, aliases expanded.
MAX_VALUES = 100_000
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
def _printable(text: str, limit: int) -> str:
    """``text`` on one line: control and line-break characters escaped, cut to ``limit``."""
    if not text.isprintable():
        text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def recipe_error(source: str, key: str, message: str) -> RecipeError:
    """A :class:`RecipeError` whose text is one line, whatever the file name, key or value."""
    return RecipeError(
        _printable(source, 400), _printable(key, 120), _printable(" ".join(message.split()), 400)
    )


def _where(key: str, source: str, overridden: frozenset[str]) -> str:
    """``--set K`` if the override of K set ``key`` (or a section around it), else ``source``."""
    hit = sorted(
        k for k in overridden if key == k or key.startswith(k + ".") or k.startswith(key + ".")
    )
    return f"--set {hit[0]}" if hit else source


def _dotted(path: tuple[Any, ...]) -> str:
    return ".".join(str(p) for p in path)


def _describe_error(err: dict[str, Any]) -> tuple[str, str]:
    key = _dotted(err["loc"])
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


# -- YAML ------------------------------------------------------------------------
class RecipeLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader that also reads ``1e-5`` and ``4E4`` as floats (YAML 1.2), and
    reports a scalar its tag's constructor refuses (``2024-13-45``, ``!!int x``) with its
    line as a YAML error."""

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, TypeError, AttributeError, OverflowError) as exc:
            shown = (
                _printable(repr(node.value), 40) if isinstance(node, yaml.ScalarNode) else "a value"
            )
            tag = node.tag.replace("tag:yaml.org,2002:", "!!")
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot read {shown} as {tag} ({exc})", node.start_mark
            ) from None


class RecipeDumper(yaml.SafeDumper):
    """PyYAML's SafeDumper that quotes text RecipeLoader would read as a float (``'1e5'``)."""


for _cls in (RecipeLoader, RecipeDumper):
    _cls.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+$"),
        list("-+0123456789."),
    )

_MERGE_TAG = "tag:yaml.org,2002:merge"
_STR_TAG = "tag:yaml.org,2002:str"


def _yaml_problem(exc: yaml.YAMLError) -> str:
    mark = getattr(exc, "problem_mark", None)
    line = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    return f"malformed YAML{line}: {problem}"


def _check_nesting(text: str, source: str, key: str) -> None:
    """Refuse nesting deeper than MAX_DEPTH from the event stream (PyYAML's parser does not
    recurse; its composer does, so this runs first)."""
    depth = 0
    for event in yaml.parse(text, Loader=RecipeLoader):
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                line = event.start_mark.line + 1
                raise recipe_error(
                    source, key, f"nesting deeper than {MAX_DEPTH} levels (line {line})"
                )
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


def _check_graph(root: yaml.Node, source: str, prefix: tuple[str, ...]) -> None:
    """Budgets and keys on the composed node graph, where an alias is one shared node.

    The expanded size and depth are computed once per node (memoised), so an alias bomb
    is measured without being expanded; a node that contains itself is refused. Then each
    mapping is checked once: keys are text and none is given twice.
    """
    key = _dotted(prefix)
    measured: dict[int, tuple[int, int]] = {}  # id(node) -> (values, depth) aliases expanded
    open_: set[int] = set()  # nodes whose children are being measured: the current path
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        nid = id(node)
        if children_done:
            kids = [measured[id(c)] for c in _children(node)]
            values = 1 + sum(k[0] for k in kids)
            depth = (0 if isinstance(node, yaml.ScalarNode) else 1) + max(
                (k[1] for k in kids), default=0
            )
            if values > MAX_VALUES:
                raise recipe_error(
                    source, key, f"more than {MAX_VALUES} values once aliases are expanded"
                )
            if depth > MAX_DEPTH:
                raise recipe_error(
                    source, key, f"nesting deeper than {MAX_DEPTH} levels once aliases are expanded"
                )
            measured[nid] = (values, depth)
            open_.discard(nid)
            continue
        if nid in measured:
            continue
        if nid in open_:
            line = node.start_mark.line + 1
            raise recipe_error(
                source, key, f"an alias at line {line} refers to a value that contains it"
            )
        open_.add(nid)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node) if id(c) not in measured)

    seen_nodes: set[int] = set()
    todo: list[tuple[yaml.Node, tuple[str, ...]]] = [(root, prefix)]
    while todo:
        node, path = todo.pop()
        if id(node) in seen_nodes:
            continue
        seen_nodes.add(id(node))
        if isinstance(node, yaml.SequenceNode):
            todo.extend((c, (*path, str(i))) for i, c in enumerate(node.value))
        elif isinstance(node, yaml.MappingNode):
            lines: dict[str, int] = {}
            for k, v in node.value:
                line = k.start_mark.line + 1
                if k.tag == _MERGE_TAG:
                    todo.append((v, path))
                    continue
                if not isinstance(k, yaml.ScalarNode) or k.tag != _STR_TAG:
                    shown = f"the key {k.value!r}" if isinstance(k, yaml.ScalarNode) else "a key"
                    raise recipe_error(
                        source,
                        _dotted(path),
                        f"{shown} at line {line} is not text; quote it if a name is meant",
                    )
                if k.value in lines:
                    first = lines[k.value]
                    where = f"line {line}, twice" if first == line else f"lines {first} and {line}"
                    raise recipe_error(
                        source, _dotted((*path, k.value)), f"duplicate key ({where})"
                    )
                lines[k.value] = line
                todo.append((v, (*path, k.value)))


def parse_yaml(text: str, source: str, prefix: tuple[str, ...] = ()) -> Any:
    """One YAML document read safely within the budgets (MAX_DEPTH, MAX_VALUES).

    Duplicate keys, keys that are not text, recursive aliases and malformed YAML raise
    :class:`RecipeError` naming ``source`` and the dotted key (below ``prefix``).
    """
    key = _dotted(prefix)
    try:
        _check_nesting(text, source, key)
        loader = RecipeLoader(text)
        try:
            node = loader.get_single_node()
            if node is None:
                return None
            _check_graph(node, source, prefix)
            return loader.construct_document(node)
        finally:
            loader.dispose()
    except yaml.YAMLError as exc:
        raise recipe_error(source, key, _yaml_problem(exc)) from None
    except RecursionError:  # the budgets above keep PyYAML's recursion shallow; never reached
        raise recipe_error(source, key, f"nesting deeper than {MAX_DEPTH} levels") from None


def read_recipe_file(path: str | Path) -> dict[str, Any]:
    """Read a recipe YAML file into a mapping; errors name the file.

    Only a regular file of at most MAX_RECIPE_BYTES is read: its type and size are
    checked with ``os.stat`` first, and it is opened non-blocking, so a FIFO, a
    directory or a device is refused at once.
    """
    path = Path(path)
    name = str(path)

    def refuse(message: str) -> RecipeError:
        return recipe_error(name, "", message)

    try:
        info = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        raise refuse("recipe file not found") from None
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the path
        raise refuse(f"cannot read recipe: {getattr(exc, 'strerror', None) or exc}") from None
    _check_regular(info, refuse)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise refuse(f"cannot read recipe: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "rb") as f:
            _check_regular(os.fstat(f.fileno()), refuse)  # the file stat'ed is the one opened
            raw = f.read(MAX_RECIPE_BYTES + 1)
    except OSError as exc:
        raise refuse(f"cannot read recipe: {exc.strerror or exc}") from None
    if len(raw) > MAX_RECIPE_BYTES:
        raise refuse(f"recipe is larger than {MAX_RECIPE_BYTES} bytes (1 MiB)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise refuse(f"not UTF-8 text (byte {exc.start})") from None
    data = parse_yaml(text, name)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise refuse(f"a recipe must be a mapping of sections, got {type(data).__name__}")
    return data


_NOT_REGULAR = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISCHR, "a device"),
    (stat.S_ISBLK, "a device"),
)


def _check_regular(info: os.stat_result, refuse: Callable[[str], RecipeError]) -> None:
    """Refuse what is not a regular file, or one over MAX_RECIPE_BYTES."""
    if stat.S_ISREG(info.st_mode):
        if info.st_size > MAX_RECIPE_BYTES:
            raise refuse(f"recipe is {info.st_size} bytes; at most {MAX_RECIPE_BYTES} (1 MiB)")
        return
    kind = next((k for test, k in _NOT_REGULAR if test(info.st_mode)), "not a regular file")
    raise refuse(f"{kind}, not a recipe file; give a YAML file")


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
        key = _dotted(path)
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


# -- memory ----------------------------------------------------------------------
#: Bytes of one stored transition besides the node vectors, as labrl.replay.ReplayBank
#: stores them: an int64 action, a float32 reward and a bool ``terminated``.
_TRANSITION_FIELD_BYTES = 8 + 4 + 1


def memory_estimate_bytes(recipe: Recipe, trials: int = 1) -> int:
    """Bytes of the replay memory of ``trials`` trials run together (lockstep groups).

    Per transition: v and v_next, two float32 vectors of ``reservoir.nodes``, plus the
    action, reward and terminated flag; ``agent.memory`` transitions per trial.
    """
    per_transition = 2 * recipe.reservoir.nodes * 4 + _TRANSITION_FIELD_BYTES
    return trials * recipe.agent.memory * per_transition


def available_memory_bytes() -> int | None:
    """Memory this process can still allocate, bytes: /proc/meminfo's MemAvailable (else
    ``SC_AVPHYS_PAGES`` x page size), lowered to what a cgroup limit leaves; None if unknown."""
    have: int | None = None
    with contextlib.suppress(OSError, ValueError), open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                have = int(line.split()[1]) * 1024
                break
    if have is None:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            have = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        with contextlib.suppress(OSError, ValueError):
            limit = int(Path(limit_file).read_text().strip())  # "max": no limit, ValueError
            left = max(limit - int(Path(usage_file).read_text().strip()), 0)
            have = left if have is None else min(have, left)
            break
    return have


def check_memory(recipe: Recipe, trials: int = 1) -> None:
    """Refuse a replay memory larger than the memory available (InputError naming
    ``agent.memory``, the GiB needed and available)."""
    need = memory_estimate_bytes(recipe, trials)
    have = available_memory_bytes()
    if have is None or need <= have:
        return
    gib = 2**30
    group = f" for {trials} trials run together" if trials > 1 else ""
    raise recipe.error(
        "agent.memory",
        f"the replay memory needs {need / gib:.1f} GiB ({recipe.agent.memory} transitions x "
        f"{recipe.reservoir.nodes} nodes{group}); {have / gib:.1f} GiB is available",
    )
