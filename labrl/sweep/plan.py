"""The sweep plan: every trial named, its recipe validated, before anything is written.

:func:`plan_sweep` loads the recipe of every grid point as ``labrl run``
would, builds each distinct task once, and names each trial
``<point-id>-seed<S>``; :func:`still_to_do` compares the plan with the rows
trials.csv already holds.
"""

from __future__ import annotations

import hashlib
import re
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from labrl.errors import InputError, RecipeError
from labrl.recipe import Recipe, load_recipe
from labrl.sweep.checks import trial_bytes
from labrl.sweep.grid import (
    Axis,
    axis_length,
    check_size,
    expand,
    grid_value_key,
    parse_grid,
    parse_seeds,
)
from labrl.sweep.ledger import LEAD_COLUMNS, TAIL_COLUMNS
from labrl.task import check_task

#: Seeds per grid point without ``--trials`` or ``--seeds`` (the paper's trial count).
DEFAULT_TRIALS = 10


@dataclass
class TrialSpec:
    """Everything a worker needs to run one trial (picklable, paths absolute)."""

    recipe: str | None
    overrides: list[str]
    point: dict[str, str]
    point_id: str
    seed: int
    run_dir: str
    recipe_sha: str
    fresh: bool = False  # the last attempt failed: start over instead of resuming

    @property
    def name(self) -> str:
        return f"{self.point_id}-seed{self.seed}"

    @property
    def row_values(self) -> dict[str, Any]:
        """Grid values and seed, as in this trial's trials.csv row."""
        return {**self.point, "seed": self.seed}


@dataclass
class SweepPlan:
    """The validated sweep: its trials, in submission order, and the resolved base recipe.

    ``sequential``: a backend drives instruments, so trials run one at a time here.
    ``updates``: the ``agent.update`` rules of the grid points. ``trial_bytes``:
    the largest memory estimate of one trial (:func:`labrl.sweep.checks.trial_bytes`).
    """

    out: Path
    axes: list[Axis]
    seeds: list[int]
    trials: list[TrialSpec]
    recipe: Recipe
    sequential: bool
    meta: dict[str, Any] = field(default_factory=dict)
    updates: set[str] = field(default_factory=set)
    trial_bytes: int = 0

    @property
    def columns(self) -> list[str]:
        return [*LEAD_COLUMNS, *(a.key for a in self.axes), *TAIL_COLUMNS]

    def row_key(self, values: dict[str, Any]) -> tuple:
        """(grid values by identity, seed) of a trials.csv row or a trial's ``row_values``.

        Matching by value, not by the point's name, lets ``--grid x=0,0.3`` find the
        trials that ``--grid x=0:0.3:0.3`` (values ``0.0``, ``0.3``) completed.
        """
        axes = (grid_value_key(str(values.get(a.key, ""))) for a in self.axes)
        return (*axes, str(values["seed"]))


# -- names ----------------------------------------------------------------------------
def _short_keys(keys: Sequence[str]) -> dict[str, str]:
    """Last component of each dotted key, or the full key where two would clash."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return {k: (s if last.count(s) == 1 else k) for k, s in zip(keys, last, strict=True)}


def point_id(point: dict[str, str]) -> str:
    """A path-safe name for a grid point, e.g. ``input_bias=0.8_feedback_strength=0.9``."""
    if not point:
        return "base"
    short = _short_keys(list(point))
    parts = [f"{short[k]}={v}" for k, v in point.items()]
    return re.sub(r"[^A-Za-z0-9._=+-]", "-", "_".join(parts))


def recipe_sha(recipe: Recipe) -> str:
    """Short digest of the fully resolved recipe: a trial is the same trial iff it matches."""
    return hashlib.sha256(recipe.to_yaml().encode()).hexdigest()[:16]


# -- planning ---------------------------------------------------------------------------
#: A run.seed no recipe holds: its text in a dumped recipe is replaced by each seed's.
_SEED_MARK = "918273645546372819"


def _seed_yamls(recipe: Recipe, seeds: Sequence[int]) -> Iterator[str]:
    """Each seed's recipe.yaml (``Recipe.to_yaml`` with ``run.seed``), from one dump."""
    resolved = recipe.to_dict()
    resolved["run"]["seed"] = int(_SEED_MARK)
    text = yaml.safe_dump(resolved, sort_keys=False)
    for s in seeds:
        if text.count(_SEED_MARK) == 1:
            yield text.replace(_SEED_MARK, str(s))
        else:  # another value holds the mark's digits: dump each seed's recipe
            resolved["run"]["seed"] = s
            yield yaml.safe_dump(resolved, sort_keys=False)


def _seed_list(trials: int | None, seeds: str | None) -> list[int]:
    if seeds is not None:
        seed_list = parse_seeds(seeds)
        if trials is not None and trials != len(seed_list):
            raise InputError(f"--trials {trials} but --seeds gives {len(seed_list)} seeds")
        return seed_list
    n = DEFAULT_TRIALS if trials is None else trials
    if n < 1:
        raise InputError(f"--trials {n}: at least one trial per point")
    return list(range(n))


def _check_options(axes: list[Axis], sets: Sequence[str]) -> None:
    keys = [a.key for a in axes]
    dup = {k for k in keys if keys.count(k) > 1}
    if dup:
        raise InputError(f"--grid {sorted(dup)[0]}: given twice; list all its values in one --grid")
    set_keys = {s.partition("=")[0].strip() for s in sets}
    clash = set_keys & set(keys)
    if clash:
        raise InputError(f"--grid {sorted(clash)[0]}: also given with --set; give it once")
    if "run.seed" in set_keys:
        raise InputError("--set run.seed: the seeds are the trials; use --trials N or --seeds")


def _load_point(
    recipe: str | None, overrides: list[str], grid_keys: set[str], episodes: bool
) -> Recipe:
    """load_recipe, with errors in grid keys attributed to ``--grid`` (and ``--episodes``)."""
    try:
        return load_recipe(recipe, overrides)
    except RecipeError as exc:
        src = exc.source
        if src.startswith("--set "):
            k = src[len("--set ") :]
            if k in grid_keys:
                src = f"--grid {k}"
            elif k == "run.episodes" and episodes:
                src = "--episodes"
        raise RecipeError(src, exc.key, exc.message) from None


def _check_backend_keys(keys: Sequence[str], kind: str) -> None:
    """A grid key in another backend's section would change nothing: refuse it."""
    from labrl.backend import settings_key

    for k in keys:
        parts = k.split(".")
        if parts[0] == "backend" and len(parts) > 2 and parts[1] != settings_key(kind):
            raise InputError(
                f"--grid {k}: the active backend is {kind!r}; this key has no effect "
                f"(sweep backend.{settings_key(kind)}.* or set backend.kind)"
            )


def plan_sweep(
    recipe: str | Path | None,
    grid: Sequence[str],
    out: str | Path,
    trials: int | None = None,
    seeds: str | None = None,
    sets: Sequence[str] = (),
    episodes: int | None = None,
) -> SweepPlan:
    """Parse and validate the whole sweep before anything runs; writes nothing.

    Every grid point's recipe is loaded with ``load_recipe(recipe, overrides)``,
    so a bad key or value raises the recipe's own error naming the key; every
    distinct task is built once (:func:`labrl.task.check_task`). The
    size (points x seeds) is checked before the grid is expanded.

    Raises:
        InputError: bad grid, seeds or options, over MAX_TRIALS trials, or a point
            whose recipe or task does not validate.
    """
    from labrl.backend import get_backend
    from labrl.task import reward_threshold

    lengths = [axis_length(g) for g in grid]
    n_seeds = axis_length(f"seeds={seeds}")[1] if seeds is not None else trials
    check_size(lengths, max(1, DEFAULT_TRIALS if n_seeds is None else n_seeds))
    axes = [parse_grid(g) for g in grid]
    _check_options(axes, sets)
    seed_list = _seed_list(trials, seeds)

    base = list(sets) + ([f"run.episodes={episodes}"] if episodes is not None else [])
    recipe_str = None if recipe is None else str(Path(recipe).resolve())
    out = Path(out).resolve()
    keys = [a.key for a in axes]
    specs: list[TrialSpec] = []
    sequential, updates, most_bytes = False, set(), 0
    tasks_checked: set[str] = set()
    first: Recipe | None = None
    for point in expand(axes):
        point_over = [f"{k}={v}" for k, v in point.items()]
        rec = _load_point(recipe_str, [*base, *point_over], set(keys), episodes is not None)
        first = first or rec
        _check_backend_keys(keys, rec.backend.kind)
        if not get_backend(rec.backend.kind).deterministic:
            sequential = True  # one set of instruments: one trial at a time
        updates.add(rec.agent.update)
        most_bytes = max(most_bytes, trial_bytes(rec))
        task = yaml.safe_dump(rec.env.model_dump(mode="json"), sort_keys=True)
        if task not in tasks_checked:
            check_task(rec)  # a bad task is bad input: fail before anything runs
            tasks_checked.add(task)
        pid = point_id(point)
        # Seeds change only run.seed: each seed's recipe.yaml without a reload.
        for s, text in zip(seed_list, _seed_yamls(rec, seed_list), strict=True):
            sha = hashlib.sha256(text.encode()).hexdigest()
            specs.append(
                TrialSpec(
                    recipe=recipe_str,
                    overrides=[*base, *point_over, f"run.seed={s}"],
                    point=dict(point),
                    point_id=pid,
                    seed=s,
                    run_dir=str(out / "trials" / f"{pid}-seed{s}"),
                    recipe_sha=sha[:16],
                )
            )
    ids = [s.name for s in specs]
    if len(set(ids)) != len(ids):
        raise InputError("--grid: two grid points map to the same trial name; rename the values")
    if first is None:  # pragma: no cover - expand() gives at least one point
        raise InputError("--grid: no grid point")
    meta = {
        "recipe": recipe_str,
        "grid": {a.key: list(a.texts) for a in axes},
        "seeds": seed_list,
        "set": list(sets),
        "episodes": first.run.episodes,
        "env_id": first.env.id,
        "backend": first.backend.kind,
        "reward_threshold": reward_threshold(first.env.id),
        "trials": len(specs),
        "argv": sys.argv,
    }
    return SweepPlan(out, axes, seed_list, specs, first, sequential, meta, updates, most_bytes)


# -- what is still to do -------------------------------------------------------------------
def still_to_do(plan: SweepPlan, rows: list[dict[str, str]]) -> tuple[list[TrialSpec], int]:
    """Trials still to run (and how many are done), from the rows already recorded.

    A trial whose latest row failed or diverged is marked ``fresh`` (started over).

    Raises:
        InputError: a completed row of the same trial was run with another recipe.
    """
    last: dict[tuple, dict[str, str]] = {}
    completed: dict[tuple, dict[str, str]] = {}
    for r in rows:
        k = plan.row_key(r)
        last[k] = r
        if r["status"] == "completed":
            completed[k] = r
    todo, done = [], 0
    for spec in plan.trials:
        k = plan.row_key(spec.row_values)
        if k in completed:
            if completed[k]["recipe_sha"] != spec.recipe_sha:
                raise InputError(
                    f"{plan.out}: trial {spec.name} was completed with another recipe "
                    "(other --set, --episodes or recipe file); use another --out"
                )
            done += 1
            continue
        spec.fresh = k in last and last[k]["status"] in {"failed", "diverged"}
        todo.append(spec)
    return todo, done


__all__ = ["SweepPlan", "TrialSpec", "plan_sweep", "point_id", "recipe_sha", "still_to_do"]
