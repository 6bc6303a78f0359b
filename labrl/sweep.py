"""Parameter sweeps on Dask: ``labrl sweep`` (the paper's Fig. 5a/5b).

A sweep is the product of ``--grid KEY=V1,V2,...`` axes (dotted recipe keys,
as ``--set``), each point run for N seeds (``run.seed`` = 0..N-1 or
``--seeds``). Every trial is an ordinary labrl run in its own directory::

    DIR/
      sweep.json                     the command: recipe, grid, seeds, overrides, task threshold
      trials.csv                     one row per finished trial, appended and flushed
      trials/<point-id>-seed<S>/     the trial's run directory (DESIGN.md, "Run directory")
      sweep.png                      best 100-episode average against the first grid key

Trials run on a Dask ``LocalCluster`` (one single-threaded worker process per
core) or on an existing cluster (``--scheduler tcp://host:8786``). A row of
trials.csv with status ``completed`` (and the same resolved recipe) is never
run again, so re-running a killed sweep resumes it; a trial directory without
a row resumes from its saved state. A worker that dies loses only its trial,
which the scheduler runs again (up to ``--retries`` times); a trial that fails
is recorded with its message and the sweep goes on. Backends that drive
instruments (``deterministic = False``, e.g. ``awg-osc``) own one set of
instruments, so their trials run one at a time in this process.

Dask is imported only when a sweep starts: ``labrl run`` never loads it.

Exit codes: 0 every trial completed, 1 some failed, 2 bad input (nothing
ran), 130 interrupted (the sweep can be resumed).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import itertools
import json
import os
import re
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Annotated, Any

import typer
import yaml

from labrl.errors import Error, InputError, RecipeError
from labrl.recipe import Recipe, load_recipe

#: Columns of trials.csv around the grid keys (which come after ``point``).
LEAD_COLUMNS = ["point"]
TAIL_COLUMNS = [
    "seed",
    "status",
    "best_ma100",
    "solved_at",
    "mean_return",
    "episodes",
    "steps",
    "wall_s",
    "run_dir",
    "recipe_sha",
    "message",
]
TRIALS_FILE = "trials.csv"
SWEEP_FILE = "sweep.json"
FIGURE_FILE = "sweep.png"
#: ``start:stop:step``, three decimal numbers (``0:1.2:0.1``, ``1e-5:5e-5:1e-5``).
_NUMBER = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_RANGE = re.compile(rf"^\s*({_NUMBER})\s*:\s*({_NUMBER})\s*:\s*({_NUMBER})\s*$")


# -- the grid -------------------------------------------------------------------
@dataclass(frozen=True)
class Axis:
    """One ``--grid`` key and its values, as YAML texts (what ``--set`` receives)."""

    key: str
    texts: tuple[str, ...]

    @property
    def values(self) -> list[Any]:
        """The values as YAML reads them (numbers, booleans, strings)."""
        return [yaml.safe_load(t) for t in self.texts]


def expand_range(text: str) -> list[str] | None:
    """``start:stop:step`` -> the values from start to stop inclusive, as decimal texts.

    Decimal arithmetic keeps ``0:1.2:0.1`` at exactly 13 values (0.0 ... 1.2)
    with no 0.30000000000000004; ``None`` when ``text`` is not a range.

    Raises:
        InputError: a zero step, or a step that points away from stop.
    """
    m = _RANGE.match(text)
    if m is None:
        return None
    try:
        start, stop, step = (Decimal(g) for g in m.groups())
    except InvalidOperation:  # pragma: no cover - the regex admits only numbers
        return None
    if step == 0:
        raise InputError(f"range {text!r}: step must not be 0")
    if (stop - start) * step < 0:
        raise InputError(f"range {text!r}: the step points away from stop")
    n = int((stop - start) / step) + 1
    if n > 100_000:
        raise InputError(f"range {text!r}: {n} values; that is not a sweep")
    # Fixed-point texts: YAML 1.1 reads "1e-05" as a string, "0.00001" as a float.
    integral = not any(c in g for g in m.groups() for c in ".eE")
    return [
        format(start + i * step, "f") if integral else _float_text(start + i * step)
        for i in range(n)
    ]


def _float_text(v: Decimal) -> str:
    """A decimal as a fixed-point text YAML reads as a float (``0.1``, ``2.0``)."""
    s = format(v.normalize(), "f") if v != 0 else "0"
    return s if "." in s else s + ".0"


def parse_grid(item: str) -> Axis:
    """``KEY=V1,V2,...`` (each ``Vi`` a YAML value or a ``start:stop:step`` range) -> Axis.

    Raises:
        InputError: no ``=``, a malformed key, no values, a repeated value.
    """
    if "=" not in item:
        raise InputError(f"--grid {item!r}: expected KEY=V1,V2,... or KEY=start:stop:step")
    key, _, rest = item.partition("=")
    key = key.strip()
    if not key or any(not part.strip() for part in key.split(".")) or " " in key:
        raise InputError(
            f"--grid {item!r}: expected a dotted recipe key, e.g. reservoir.input_bias"
        )
    if key == "run.seed":
        raise InputError("--grid run.seed: the seeds are the trials; use --trials N or --seeds")
    texts: list[str] = []
    for piece in rest.split(","):
        piece = piece.strip()
        if not piece:
            raise InputError(f"--grid {key}: empty value in {rest!r}")
        expanded = expand_range(piece)
        if expanded is None and re.fullmatch(_NUMBER, piece):
            # One canonical text per number: "4e-4" (a string to YAML 1.1) -> "0.0004".
            integral = not any(c in piece for c in ".eE")
            d = Decimal(piece)
            texts.append(format(d, "f") if integral else _float_text(d))
        elif expanded is None:
            try:
                yaml.safe_load(piece)
            except yaml.YAMLError as exc:
                raise InputError(
                    f"--grid {key}: value {piece!r} is not valid YAML: {exc}"
                ) from None
            texts.append(piece)
        else:
            texts.extend(expanded)
    seen: set[str] = set()
    for t in texts:
        canon = grid_value_key(t)
        if canon in seen:
            raise InputError(f"--grid {key}: value {t} is given twice")
        seen.add(canon)
    return Axis(key, tuple(texts))


def parse_seeds(text: str) -> list[int]:
    """``--seeds 0,1,2`` or ``0:9:1`` -> a list of distinct seeds >= 0."""
    axis = parse_grid(f"seeds={text}")
    seeds = axis.values
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
        raise InputError(f"--seeds {text!r}: seeds are integers >= 0")
    return seeds


def expand(axes: Sequence[Axis]) -> list[dict[str, str]]:
    """The grid points: the product of the axes, first axis slowest; ``[{}]`` for no axes."""
    return [
        dict(zip([a.key for a in axes], combo, strict=True))
        for combo in itertools.product(*(a.texts for a in axes))
    ]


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


# -- the plan ---------------------------------------------------------------------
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
    """The validated sweep: its trials, in submission order, and the resolved base recipe."""

    out: Path
    axes: list[Axis]
    seeds: list[int]
    trials: list[TrialSpec]
    recipe: Recipe
    sequential: bool
    meta: dict[str, Any] = field(default_factory=dict)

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


def recipe_sha(recipe: Recipe) -> str:
    """Short digest of the fully resolved recipe: a trial is the same trial iff it matches."""
    return hashlib.sha256(recipe.to_yaml().encode()).hexdigest()[:16]


def _load_point(recipe: str | None, overrides: list[str], grid_keys: set[str]) -> Recipe:
    """load_recipe, with errors in grid keys attributed to ``--grid``."""
    try:
        return load_recipe(recipe, overrides)
    except RecipeError as exc:
        src = exc.source
        if src.startswith("--set "):
            k = src[len("--set ") :]
            if k in grid_keys:
                src = f"--grid {k}"
        raise RecipeError(src, exc.key, exc.message) from None


def plan_sweep(
    recipe: str | Path | None,
    grid: Sequence[str],
    out: str | Path,
    trials: int | None = None,
    seeds: str | None = None,
    sets: Sequence[str] = (),
    episodes: int | None = None,
) -> SweepPlan:
    """Parse and validate the whole sweep before anything runs.

    Every grid point's recipe is loaded with ``load_recipe(recipe, overrides)``,
    so a bad key or value raises the recipe's own error naming the key.

    Raises:
        InputError: bad grid, seeds, or a point whose recipe does not validate.
    """
    from labrl.backend import get_backend, settings_key
    from labrl.task import make_env, reward_threshold

    axes = [parse_grid(g) for g in grid]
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
    if seeds is not None:
        seed_list = parse_seeds(seeds)
        if trials is not None and trials != len(seed_list):
            raise InputError(f"--trials {trials} but --seeds gives {len(seed_list)} seeds")
    else:
        n = 10 if trials is None else trials
        if n < 1:
            raise InputError(f"--trials {n}: at least one trial per point")
        seed_list = list(range(n))

    base = list(sets) + ([f"run.episodes={episodes}"] if episodes is not None else [])
    recipe_str = None if recipe is None else str(Path(recipe).resolve())
    out = Path(out).resolve()
    points = expand(axes)
    grid_keys = set(keys)
    specs: list[TrialSpec] = []
    sequential = False
    envs_checked: set[str] = set()
    first: Recipe | None = None
    for point in points:
        point_over = [f"{k}={v}" for k, v in point.items()]
        rec = _load_point(recipe_str, [*base, *point_over], grid_keys)
        first = first or rec
        kind = rec.backend.kind
        # A grid key in another backend's section would change nothing: say so now.
        for k in keys:
            parts = k.split(".")
            if parts[0] == "backend" and len(parts) > 2 and parts[1] != settings_key(kind):
                raise InputError(
                    f"--grid {k}: the active backend is {kind!r}; this key has no effect "
                    f"(sweep backend.{settings_key(kind)}.* or set backend.kind)"
                )
        if not get_backend(kind).deterministic:
            sequential = True  # one set of instruments: one trial at a time
        if rec.env.id not in envs_checked:
            make_env(rec).close()  # a bad task is bad input: fail before anything runs
            envs_checked.add(rec.env.id)
        pid = point_id(point)
        resolved = rec.to_dict()
        for s in seed_list:
            # Seeds change only run.seed: the digest of each seed's recipe.yaml without a reload.
            resolved["run"]["seed"] = s
            sha = hashlib.sha256(yaml.safe_dump(resolved, sort_keys=False).encode()).hexdigest()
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
    assert first is not None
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
    return SweepPlan(out, axes, seed_list, specs, first, sequential, meta)


# -- one trial (runs on a worker) -----------------------------------------------------
def _prepare_run_dir(rec: Recipe, path: Path, fresh: bool) -> tuple[Any, bool, int]:
    """The trial's run directory: resume it if it holds this recipe, else start it afresh.

    Returns (RunDirectory, resume, episodes already done).
    """
    from labrl.runs import RunDirectory

    text = rec.to_yaml()
    rd = RunDirectory(path)
    if not fresh and rd.recipe_path.is_file() and rd.recipe_path.read_text() == text:
        state = rd.load_state()
        if state is not None:
            return rd, True, int(state["episode"])
    if path.exists():
        shutil.rmtree(path)
    (path / "checkpoints").mkdir(parents=True)
    (path / "state").mkdir()
    rd.write_recipe(text)
    return rd, False, 0


def run_trial(spec: TrialSpec) -> dict[str, Any]:
    """Run one trial as ``labrl run`` would, in its own run directory; never raises.

    Loads the recipe with the trial's overrides, opens the backend here (in
    the worker), trains (Algorithm 1) through :func:`labrl.cli.execute`, which
    closes the backend on every path and writes summary.json. A directory
    left by a killed attempt with the same recipe resumes from its saved state.

    Returns:
        the trials.csv row: grid values, seed, status (completed, diverged,
        failed, interrupted), best_ma100, solved_at, mean_return, episodes,
        steps (total environment steps), wall_s (this attempt), run_dir, message.
    """
    t0 = time.perf_counter()
    row: dict[str, Any] = {
        "point": spec.point_id,
        **spec.point,
        "seed": spec.seed,
        "run_dir": spec.run_dir,
        "recipe_sha": spec.recipe_sha,
    }
    try:
        from labrl.lifecycle import run_with_cleanup
        from labrl.loop import train

        rec = load_recipe(spec.recipe, spec.overrides)
        rd, resume, done = _prepare_run_dir(rec, Path(spec.run_dir), spec.fresh)
        summary = rd.read_summary()
        if done >= rec.run.episodes and summary.get("status") == "completed":
            code, message = 0, None  # finished before the sweep was killed: nothing to run
        else:

            def body(be: Any, run_dir: Any, progress: Callable[[dict], None]) -> dict:
                return train(rec, be, run_dir, on_episode=progress, resume=resume)

            outcome = run_with_cleanup(rec, rd.path.parent, body, run_dir=rd)
            code, message = outcome.code, outcome.message
            summary = outcome.summary or {}
        episodes = rd.read_episodes()
        row.update(
            status=summary.get("status", "failed" if code else "completed"),
            best_ma100=summary.get("best_ma100"),
            solved_at=summary.get("solved_at"),
            mean_return=summary.get("mean_return"),
            episodes=summary.get("episodes", len(episodes)),
            steps=int(episodes[-1]["total_steps"]) if episodes else 0,
            message=message,
        )
        if code and row["status"] == "completed":
            row["status"] = "failed"
    except Exception as exc:  # recorded, never raised: one bad trial must not stop a sweep
        row.update(status="failed", message=f"{type(exc).__name__}: {exc}")
    row["wall_s"] = round(time.perf_counter() - t0, 3)
    return row


def _base_row(spec: TrialSpec) -> dict[str, Any]:
    return {
        "point": spec.point_id,
        **spec.point,
        "seed": spec.seed,
        "run_dir": spec.run_dir,
        "recipe_sha": spec.recipe_sha,
    }


def run_trials_lockstep(specs: list[TrialSpec]) -> list[dict[str, Any]]:
    """Run several seeds of one grid point together (:func:`labrl.loop.train_trials`).

    Each trial sees exactly what it would see alone (same episodes.csv but
    ``wall_s``); the reservoirs of all trials answer in one batched call per
    step. Lockstep trials do not resume: a trial directory left by a killed
    attempt starts over, except one that had already completed.

    Returns:
        one trials.csv row per spec (``wall_s``: the group's time, shared).
    """
    t0 = time.perf_counter()
    rows = [_base_row(s) for s in specs]
    try:
        from labrl.loop import make_backend, train_trials, trial_recipe
        from labrl.plots import plot_rewards
        from labrl.runs import RunDirectory
        from labrl.task import reward_threshold

        recipes = [load_recipe(s.recipe, s.overrides) for s in specs]
        todo, dirs = [], []
        for i, (spec, rec) in enumerate(zip(specs, recipes, strict=True)):
            rd = RunDirectory(Path(spec.run_dir))
            summary = rd.read_summary()
            if (
                not spec.fresh
                and summary.get("status") == "completed"
                and summary.get("episodes") == rec.run.episodes
                and rd.recipe_path.is_file()
                and rd.recipe_path.read_text() == rec.to_yaml()
            ):
                continue  # finished before the sweep was killed
            if rd.path.exists():
                shutil.rmtree(rd.path)
            (rd.path / "checkpoints").mkdir(parents=True)
            (rd.path / "state").mkdir()
            todo.append(i)
            dirs.append(rd)
        if todo:
            seeds = [specs[i].seed for i in todo]
            group = [trial_recipe(recipes[todo[0]], seed) for seed in seeds]
            for r, rd in zip(group, dirs, strict=True):
                rd.write_recipe(r.to_yaml())
            with make_backend(group[0], trial_seeds=seeds) as backend:
                summaries = train_trials(group, backend, dirs)
            for rd, summary in zip(dirs, summaries, strict=True):
                rd.write_summary(summary)
        threshold = reward_threshold(recipes[0].env.id)
        for i, spec in enumerate(specs):
            rd = RunDirectory(Path(spec.run_dir))
            summary = rd.read_summary()
            episodes = rd.read_episodes()
            returns = rd.returns()
            if i in todo and returns.size:
                plot_rewards(
                    [(rd.path.name, returns)],
                    rd.plot_path,
                    title=f"{recipes[i].env.id} on {recipes[i].backend.kind} ({rd.path.name})",
                    threshold=threshold,
                )
            status = summary.get("status", "failed")
            rows[i].update(
                status=status,
                best_ma100=summary.get("best_ma100"),
                solved_at=summary.get("solved_at"),
                mean_return=summary.get("mean_return"),
                episodes=summary.get("episodes", len(episodes)),
                steps=int(episodes[-1]["total_steps"]) if episodes else 0,
                message=None if status == "completed" else "the readout weights became NaN/inf",
            )
    except Exception as exc:  # recorded, never raised
        for r in rows:
            r.update(status="failed", message=f"{type(exc).__name__}: {exc}")
    wall = round(time.perf_counter() - t0, 3)
    for r in rows:
        r["wall_s"] = wall
    return rows


# -- trials.csv -------------------------------------------------------------------------
class TrialsFile:
    """DIR/trials.csv: rows appended and flushed as trials finish."""

    def __init__(self, path: Path, columns: list[str]):
        self.path, self.columns = path, columns

    def read(self) -> list[dict[str, str]]:
        """The rows so far.

        Raises:
            InputError: the file's columns are another sweep's (other grid keys).
        """
        if not self.path.exists() or self.path.stat().st_size == 0:
            return []
        with open(self.path, newline="") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames != self.columns:
                raise InputError(
                    f"{self.path}: holds another sweep (columns {reader.fieldnames}); "
                    "use another --out"
                )
            return list(reader)

    def append(self, row: dict[str, Any]) -> None:
        new = not self.path.exists() or self.path.stat().st_size == 0
        with open(self.path, "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=self.columns, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in self.columns})
            fh.flush()


def grid_value_key(text: str) -> str:
    """A grid value's identity: ``0``, ``0.0`` and ``0.00`` are one value, ``sim`` another."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:  # a hand-edited trials.csv: compare the text itself
        return repr(text)
    if isinstance(value, int | float) and not isinstance(value, bool):
        return repr(float(value))
    return repr(value)


def _todo(plan: SweepPlan, rows: list[dict[str, str]]) -> tuple[list[TrialSpec], int]:
    """Trials still to run (and how many are done), from the rows already recorded.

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


# -- progress ------------------------------------------------------------------------------
class SweepProgress:
    """Rich display: trials done / running / failed, elapsed time."""

    def __init__(self, total: int, done: int, quiet: bool):
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        # Bound to the real stderr now: trials redirect sys.stderr while they run.
        self.progress = Progress(
            TextColumn("[bold]trials"),
            MofNCompleteColumn(),
            BarColumn(),
            TextColumn("{task.fields[stats]}"),
            TimeElapsedColumn(),
            console=Console(file=sys.stderr, stderr=True),
            disable=quiet,
            redirect_stdout=False,
            redirect_stderr=False,
        )
        self.done, self.failed, self.running = done, 0, 0
        self.task = self.progress.add_task("sweep", total=total, completed=done, stats="")
        self._show()

    def _show(self) -> None:
        self.progress.update(
            self.task,
            completed=self.done + self.failed,
            stats=f"done {self.done}  running {self.running}  failed {self.failed}",
        )

    def finished(self, ok: bool) -> None:
        if ok:
            self.done += 1
        else:
            self.failed += 1
        self._show()

    def set_running(self, n: int) -> None:
        if n != self.running:
            self.running = n
            self._show()

    def __enter__(self) -> SweepProgress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(*exc)


# -- the sweep -------------------------------------------------------------------------------
def _record(trials: TrialsFile, plan: SweepPlan, row: dict[str, Any]) -> bool:
    with contextlib.suppress(ValueError):
        row["run_dir"] = str(Path(row["run_dir"]).relative_to(plan.out))
    trials.append(row)
    return row.get("status") == "completed"


Task = tuple[Callable[..., Any], Any, list[TrialSpec]]


def _tasks(
    todo: list[TrialSpec], lockstep: int, trial_fn: Callable[[TrialSpec], dict[str, Any]]
) -> list[Task]:
    """One task per trial, or per group of up to ``lockstep`` seeds of one grid point."""
    if lockstep <= 1:
        return [(trial_fn, spec, [spec]) for spec in todo]
    by_point: dict[str, list[TrialSpec]] = {}
    for spec in todo:
        by_point.setdefault(spec.point_id, []).append(spec)
    tasks: list[Task] = []
    for group in by_point.values():
        for i in range(0, len(group), lockstep):
            chunk = group[i : i + lockstep]
            tasks.append((run_trials_lockstep, chunk, chunk))
    return tasks


def _rows_of(result: Any) -> list[dict[str, Any]]:
    return list(result) if isinstance(result, list) else [result]


def _run_sequential(
    tasks: list[Task], trials: TrialsFile, plan: SweepPlan, progress: SweepProgress
) -> bool:
    """One task at a time in this process. Returns True if interrupted."""
    for fn, arg, specs in tasks:
        progress.set_running(len(specs))
        rows = _rows_of(fn(arg))
        progress.set_running(0)
        if any(r.get("status") == "interrupted" for r in rows):
            return True  # not recorded: the trial resumes on the next run
        for row in rows:
            progress.finished(_record(trials, plan, row))
    return False


#: Worker settings for trials: a trial is a Python loop that releases the GIL
#: in every compiled call, and each of these periodic callbacks of the worker's
#: event loop takes it back. At their defaults (10 ms profiler, 20 ms tick, 100 ms
#: memory and 500 ms system monitors, which read /proc) a trial's thread waited for
#: the GIL in about a fifth of its samples (py-spy) and a MountainCar dde trial ran
#: at 336 us per step against 192 us outside Dask.
WORKER_QUIET = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "10s",
    "distributed.admin.system-monitor.disk": False,
    "distributed.worker.memory.monitor-interval": "1s",
}


def worker_threads_env(workers: int) -> dict[str, str]:
    """Environment of a local worker: its share of the cores for numba's threads.

    Lockstep trials spread their updates over numba's threads; without a share,
    every worker would start one thread per core and they would contend.
    """
    return {"NUMBA_NUM_THREADS": str(max(1, (os.cpu_count() or 1) // max(1, workers)))}


def _run_dask(
    tasks: list[Task],
    trials: TrialsFile,
    plan: SweepPlan,
    progress: SweepProgress,
    scheduler: str | None,
    workers: int,
    retries: int,
) -> None:
    """Tasks on a Dask cluster, collected as they finish."""
    import dask
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    with dask.config.set({"distributed.scheduler.allowed-failures": retries, **WORKER_QUIET}):
        if scheduler is None:
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address="127.0.0.1:0",  # loopback only, any free port
                env=worker_threads_env(workers),
            )
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
    futures = []
    try:
        by_key: dict[str, list[TrialSpec]] = {}
        for fn, arg, specs in tasks:
            key = f"labrl-trial-{specs[0].name}-{len(specs)}-{time.time_ns()}"
            fut = client.submit(fn, arg, key=key, retries=retries)
            by_key[fut.key] = specs
            futures.append(fut)
        mine = set(by_key)
        ac = as_completed(futures, with_results=False)
        last_poll = 0.0
        while not ac.is_empty():
            batch = ac.next_batch(block=False)
            for fut in batch:
                specs = by_key[fut.key]
                try:
                    rows = _rows_of(fut.result())
                except Exception as exc:  # KilledWorker after the retries, or unpicklable
                    message = f"{type(exc).__name__}: {exc}"
                    rows = [{**_base_row(s), "status": "failed", "message": message} for s in specs]
                for row in rows:
                    progress.finished(_record(trials, plan, row))
                fut.release()
            now = time.monotonic()
            if now - last_poll > 2.0:  # an RPC to the scheduler: not in a tight loop
                with contextlib.suppress(Exception):  # the display must not stop a sweep
                    # processing() lists the tasks handed to a worker, queued ones included;
                    # a worker runs as many at a time as it has threads.
                    busy, threads = client.processing(), client.nthreads()
                    progress.set_running(
                        sum(
                            min(sum(len(by_key[k]) for k in ks if k in mine), threads.get(w, 1))
                            for w, ks in busy.items()
                        )
                    )
                last_poll = now
            if not batch:
                time.sleep(0.5)
        progress.set_running(0)
    finally:
        with contextlib.suppress(Exception):
            client.cancel(futures)
        client.close()
        if cluster is not None:
            cluster.close()


def _lock(out: Path) -> Any:
    """Hold DIR/.sweep.lock (released when the process ends): one sweep per folder.

    Raises:
        InputError: another ``labrl sweep`` holds it.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        return None
    fh = open(out / ".sweep.lock", "w")  # noqa: SIM115 - held for the whole sweep
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise InputError(f"--out {out}: another labrl sweep is running there") from None
    return fh


def run_sweep(
    plan: SweepPlan,
    scheduler: str | None = None,
    workers: int | None = None,
    retries: int = 2,
    quiet: bool = False,
    figure: bool = True,
    trial_fn: Callable[[TrialSpec], dict[str, Any]] = run_trial,
    lockstep: int = 1,
) -> int:
    """Run the trials of ``plan`` still to do, record them, draw DIR/sweep.png.

    ``lockstep`` > 1 runs up to that many seeds of a grid point as one task
    (:func:`run_trials_lockstep`); ``trial_fn`` runs one trial otherwise.

    Returns:
        0 all trials completed, 1 some failed, 130 interrupted.
    """
    from labrl.lifecycle import sigterm_as_interrupt
    from labrl.runs import atomic_write_text

    if lockstep > 1:
        if plan.sequential:
            raise InputError("--lockstep: instrument backends run one trial at a time")
        if plan.recipe.agent.update != "sequential":
            raise InputError("--lockstep: needs agent.update=sequential")
    if not (plan.sequential or workers == 0):
        import importlib.util

        if importlib.util.find_spec("distributed") is None:
            raise InputError(
                "labrl sweep runs trials on Dask: pip install 'labrl[sweep]' "
                "(or --workers 0 for one trial at a time in this process)"
            )
    out = plan.out
    try:
        (out / "trials").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot create the sweep folder: {exc}") from None
    lock = _lock(out)
    trials = TrialsFile(out / TRIALS_FILE, plan.columns)
    try:
        todo, done = _todo(plan, trials.read())
    except InputError:
        if lock is not None:
            lock.close()
        raise
    atomic_write_text(out / SWEEP_FILE, json.dumps(plan.meta, indent=2, default=str) + "\n")
    sequential = plan.sequential or workers == 0
    if workers is None:
        workers = os.cpu_count() or 1
    tasks = _tasks(todo, lockstep, trial_fn)
    interrupted = False
    with sigterm_as_interrupt(), SweepProgress(len(plan.trials), done, quiet) as progress:
        try:
            if not todo:
                pass
            elif sequential:
                interrupted = _run_sequential(tasks, trials, plan, progress)
            else:
                _run_dask(tasks, trials, plan, progress, scheduler, workers, retries)
        except KeyboardInterrupt:
            interrupted = True
    if lock is not None:
        lock.close()
    rows = trials.read()
    latest = {plan.row_key(r): r["status"] for r in rows}
    wanted = [latest.get(plan.row_key(s.row_values)) for s in plan.trials]
    n_ok = sum(st == "completed" for st in wanted)
    n_failed = sum(st is not None and st != "completed" for st in wanted)
    if figure and n_ok:
        from labrl.sweep_plots import plot_sweep_dir

        with contextlib.suppress(Error):  # a sweep without plottable values still succeeds
            plot_sweep_dir(out, out / FIGURE_FILE)
    msg = f"{out}: {n_ok} of {len(plan.trials)} trials completed, {n_failed} failed"
    if interrupted:
        sys.stderr.write(f"labrl: interrupted; {msg}; run the same command to resume\n")
        return 130
    sys.stdout.write(
        msg + (f"; {out / FIGURE_FILE}" if (out / FIGURE_FILE).exists() else "") + "\n"
    )
    return 0 if n_ok == len(plan.trials) else 1


# -- command line -------------------------------------------------------------------------------
def register_sweep(app: typer.Typer) -> None:
    """Add ``sweep`` and ``sweep-plot`` to the labrl app (idempotent)."""
    from labrl.cli import reports_errors

    names = {c.name for c in app.registered_commands}
    if "sweep" in names:
        return

    @app.command("sweep")
    @reports_errors
    def sweep(
        recipe: Annotated[
            Path | None, typer.Argument(help="recipe YAML (default: packaged CartPole-v0 on sim)")
        ] = None,
        grid: Annotated[
            list[str] | None,
            typer.Option(
                "--grid",
                help="KEY=V1,V2,... or KEY=start:stop:step (stop included); repeat for a product",
            ),
        ] = None,
        trials: Annotated[
            int | None, typer.Option(help="seeds per grid point: run.seed = 0..N-1 (default 10)")
        ] = None,
        seeds: Annotated[
            str | None, typer.Option(help="explicit seeds instead, e.g. 0,1,2 or 10:19:1")
        ] = None,
        episodes: Annotated[int | None, typer.Option(help="training episodes per trial")] = None,
        out: Annotated[
            Path, typer.Option(help="sweep folder: trials.csv, trials/, sweep.png")
        ] = Path("sweep"),
        scheduler: Annotated[
            str | None,
            typer.Option(help="address of a running Dask scheduler, e.g. tcp://127.0.0.1:8786"),
        ] = None,
        workers: Annotated[
            int | None,
            typer.Option(
                min=0,
                help="LocalCluster worker processes (default: cores); 0: one at a time, here",
            ),
        ] = None,
        retries: Annotated[
            int, typer.Option(min=0, help="runs again a trial whose worker died, this often")
        ] = 2,
        lockstep: Annotated[
            int,
            typer.Option(
                min=1, help="train up to K seeds of a grid point together in one task (lockstep)"
            ),
        ] = 1,
        set_: Annotated[
            list[str] | None,
            typer.Option("--set", help="override one recipe key for every trial"),
        ] = None,
        quiet: Annotated[bool, typer.Option("--quiet", help="no progress display")] = False,
    ) -> None:
        """Run a grid of recipe values x seeds on Dask; collect DIR/trials.csv (Fig. 5)."""
        if scheduler is not None and workers is not None:
            raise InputError("--workers sizes a local cluster; give it or --scheduler, not both")
        plan = plan_sweep(recipe, grid or [], out, trials, seeds, set_ or [], episodes)
        code = run_sweep(plan, scheduler, workers, retries, quiet, lockstep=lockstep)
        raise typer.Exit(code)

    @app.command("sweep-plot")
    @reports_errors
    def sweep_plot(
        sweep_dir: Annotated[Path, typer.Argument(help="a folder made by labrl sweep")],
        x: Annotated[
            str | None, typer.Option(help="grid key on the x axis (default: first)")
        ] = None,
        curve: Annotated[
            str | None, typer.Option(help="grid key, one curve per value (default: second)")
        ] = None,
        out: Annotated[
            Path | None, typer.Option(help="figure file .png/.svg/.pdf (default: DIR/sweep.png)")
        ] = None,
        title: Annotated[str | None, typer.Option(help="figure title")] = None,
    ) -> None:
        """Best 100-episode average against a grid key, min/max over trials (Fig. 5a/5b)."""
        from labrl.sweep_plots import plot_sweep_dir

        path = plot_sweep_dir(
            sweep_dir, out or sweep_dir / FIGURE_FILE, x=x, curve=curve, title=title
        )
        sys.stdout.write(f"{path}\n")


__all__ = [
    "Axis",
    "SweepPlan",
    "TrialSpec",
    "expand",
    "expand_range",
    "parse_grid",
    "plan_sweep",
    "point_id",
    "register_sweep",
    "run_sweep",
    "run_trial",
    "run_trials_lockstep",
]


if __name__ == "__main__":  # until labrl.cli registers it: python -m labrl.sweep sweep ...
    from labrl.cli import app as _app
    from labrl.sweep import register_sweep as _register

    _register(_app)
    _app()
