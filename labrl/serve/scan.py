"""Runs and sweeps under ``labrl serve``'s DIR: the index, a run's page, a sweep's page.

A run directory (docs/design.md, "Run directory") is recognised by its
``recipe.yaml``, a sweep folder by its ``trials.csv`` or ``sweep.json``
(:mod:`labrl.sweep`); a sweep's trials are shown on its page, not in the
index. Everything here only reads, through :mod:`labrl.serve.files`, which
survives files being written meanwhile.

A run's status: ``running`` while a live process holds its lock, or while
it shows activity (episodes.csv, state/ or meta.json changed within
:data:`ACTIVE_S`) and has no summary.json newer than its episodes; otherwise
the status its summary.json records (completed, failed, interrupted,
diverged), or ``stopped`` for a run without summary.json that has been idle
(a killed run).
"""

from __future__ import annotations

import calendar
import contextlib
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from labrl.runs import moving_average, solved_at
from labrl.serve.awg_osc import run_calibration, trace_payload
from labrl.serve.files import (
    CsvTail,
    clean,
    finite,
    lock_files,
    lock_held,
    mtime,
    number,
    read_json,
    read_yaml,
)
from labrl.traces import read_trace, trace_path, trace_steps

#: Seconds of quiet after which a run without summary.json counts as stopped.
ACTIVE_S = 300.0
#: How deep below DIR runs and sweeps are looked for.
MAX_DEPTH = 4
_SKIP = {"checkpoints", "state", "traces", "__pycache__"}
_STAMP = re.compile(r"^(\d{8}T\d{6}Z)")


class NotFound(LookupError):
    """No run or sweep of that id under DIR (the server answers 404)."""


# -- the folder tree -------------------------------------------------------------------------------
def is_run(path: Path) -> bool:
    return (path / "recipe.yaml").is_file()


def is_sweep(path: Path) -> bool:
    return (path / "trials.csv").is_file() or (path / "sweep.json").is_file()


def walk(root: Path, depth: int = MAX_DEPTH) -> Iterator[tuple[str, Path]]:
    """("run" or "sweep", folder) for every run and sweep under ``root`` (not inside a sweep)."""
    if is_run(root):
        yield "run", root
        return
    if is_sweep(root):
        yield "sweep", root
        return
    if depth == 0:
        return
    try:
        children = sorted(p for p in root.iterdir() if p.is_dir() and not p.is_symlink())
    except OSError:
        return
    for child in children:
        if child.name.startswith(".") or child.name in _SKIP:
            continue
        yield from walk(child, depth - 1)


def started_at(path: Path, marker: str) -> float:
    """When the run or sweep (last) started: its UTC stamp, else ``marker``'s mtime."""
    m = _STAMP.match(path.name)
    if m:
        return float(calendar.timegm(time.strptime(m.group(1), "%Y%m%dT%H%M%SZ")))
    return mtime(path / marker) or mtime(path) or 0.0


class Scanner:
    """Reads runs and sweeps under ``root``; caches the CSV files it follows (thread-safe)."""

    def __init__(self, root: Path):
        self.root = Path(root).resolve()
        self._tails: dict[Path, CsvTail] = {}
        self._recipes: dict[Path, tuple[float | None, dict[str, Any]]] = {}
        self._lock = threading.Lock()

    def tail(self, path: Path) -> CsvTail:
        with self._lock:
            t = self._tails.get(path)
            if t is None:
                t = self._tails[path] = CsvTail(path)
        return t.refresh()

    def recipe(self, path: Path) -> dict[str, Any]:
        """The run's recipe.yaml as a mapping, parsed again only when it changes."""
        f = path / "recipe.yaml"
        t = mtime(f)
        with self._lock:
            hit = self._recipes.get(f)
        if hit is not None and hit[0] == t:
            return hit[1]
        data = read_yaml(f)
        with self._lock:
            self._recipes[f] = (t, data)
        return data

    def ident(self, path: Path) -> str:
        rel = path.resolve().relative_to(self.root).as_posix()
        return rel

    def resolve(self, ident: str | None, kind: str) -> Path:
        """The folder of a run or sweep id (a path relative to DIR); NotFound otherwise."""
        if not ident or "\x00" in ident or Path(ident).is_absolute():
            raise NotFound(f"no {kind} {ident!r}")
        path = (self.root / ident).resolve()
        if not path.is_relative_to(self.root):
            raise NotFound(f"no {kind} {ident!r}")
        if not (is_run(path) if kind == "run" else is_sweep(path)):
            raise NotFound(f"no {kind} {ident!r} under {self.root}")
        return path

    # -- runs ----------------------------------------------------------------------------------
    def run_status(self, path: Path, summary: dict[str, Any], now: float | None = None) -> str:
        now = time.time() if now is None else now
        held = [lock_held(p) for p in lock_files(path)]
        if any(h is True for h in held):
            return "running"
        # A lock file that nobody holds: the process that wrote it has ended.
        ended = bool(held) and all(h is False for h in held)
        episodes_t = mtime(path / "episodes.csv")
        summary_t = mtime(path / "summary.json")
        recent = max(
            (t for t in (episodes_t, mtime(path / "state"), mtime(path / "meta.json")) if t),
            default=0.0,
        )
        active = now - recent < ACTIVE_S and not ended
        if summary and summary_t is not None:
            # A resume appends to episodes.csv after the old summary.json.
            if active and episodes_t is not None and episodes_t > summary_t + 0.5:
                return "running"
            return str(summary.get("status") or "unknown")
        return "running" if active else "stopped"

    def run_overview(self, path: Path) -> dict[str, Any]:
        """One row of the index: name, task, backend, status, episodes, best average, solved."""
        recipe = self.recipe(path)
        summary = read_json(path / "summary.json")
        tail = self.tail(path / "episodes.csv")
        returns = np.array([x for x in tail.column("return") if x is not None])
        env = recipe.get("env") if isinstance(recipe.get("env"), dict) else {}
        backend = recipe.get("backend") if isinstance(recipe.get("backend"), dict) else {}
        run = recipe.get("run") if isinstance(recipe.get("run"), dict) else {}
        threshold = summary.get("reward_threshold")
        if threshold is None and env.get("id"):
            threshold = _threshold(str(env["id"]))
        ma = moving_average(returns)
        return clean(
            {
                "kind": "run",
                "id": self.ident(path),
                "name": recipe.get("name") or path.name,
                "env_id": env.get("id"),
                "backend": backend.get("kind"),
                "status": self.run_status(path, summary),
                "episodes": len(tail.rows),
                "episodes_target": run.get("episodes"),
                "best_ma100": float(ma.max()) if ma.size else None,
                "solved_at": solved_at(returns, threshold),
                "reward_threshold": threshold,
                "started": started_at(path, "meta.json"),
                "updated": max(
                    (t for t in (mtime(path / "episodes.csv"), mtime(path / "summary.json")) if t),
                    default=None,
                ),
                "evaluates": read_json(path / "meta.json").get("evaluates"),
            }
        )

    def run_detail(self, ident: str, since: int = 0) -> dict[str, Any]:
        """The run page's data: episodes from row ``since`` on (all of it when ``since`` is 0)."""
        path = self.resolve(ident, "run")
        out = self.run_overview(path)
        tail = self.tail(path / "episodes.csv")
        n = len(tail.rows)
        reset = since > n
        start = 0 if reset else max(0, since)
        returns = np.array([x if x is not None else np.nan for x in tail.column("return")])
        ma = moving_average(returns)
        ma_rows = [None] * (n - ma.size) + finite(ma, 4)
        steps, wall = tail.column("steps", start), tail.column("wall_s", start)
        out.update(
            since=start,
            reset=reset,
            columns=tail.header,
            rows={c: tail.column(c, start) for c in tail.header},
            ma100=ma_rows[start:],
            steps_per_s=[
                round(s / w, 2) if s is not None and w else None
                for s, w in zip(steps, wall, strict=True)
            ],
            trace=self.newest_trace_info(path),
        )
        if start == 0:
            recipe_text = ""
            with contextlib.suppress(OSError):
                recipe_text = (path / "recipe.yaml").read_text(encoding="utf-8", errors="replace")
            out.update(
                recipe=recipe_text,
                meta=clean(read_json(path / "meta.json")),
                summary=clean(read_json(path / "summary.json")) or None,
                calibration=self.calibration(path),
            )
        return out

    # -- traces and calibration ----------------------------------------------------------------
    def newest_trace_info(self, path: Path) -> dict[str, Any] | None:
        steps = trace_steps(path)
        return {"step": steps[-1], "count": len(steps)} if steps else None

    def trace(self, ident: str, step: int | None = None) -> dict[str, Any]:
        """A trace of the run (default: the newest readable one) for the trace charts."""
        path = self.resolve(ident, "run")
        steps = trace_steps(path)
        wanted = [step] if step is not None else steps[::-1][:3]
        for s in wanted:
            if s not in steps:
                continue
            try:
                t = read_trace(trace_path(path, s))
            except ValueError:
                continue
            return trace_payload(t, len(steps))
        raise NotFound(
            f"run {ident!r} has no readable trace" + (f" at step {step}" if step else "")
        )

    def calibration(self, path: Path) -> dict[str, Any] | None:
        return run_calibration(path, [path, path.parent, self.root, self.root.parent, Path.cwd()])

    # -- sweeps ----------------------------------------------------------------------------------
    def sweep_overview(self, path: Path) -> dict[str, Any]:
        meta = read_json(path / "sweep.json")
        rows = self._latest_trials(path)
        total = meta.get("trials") or len(rows)
        done = [r for r in rows.values() if r.get("status") == "completed"]
        best = [number(r.get("best_ma100")) for r in done]
        best = [b for b in best if b is not None]
        held = [lock_held(p) for p in lock_files(path)]
        # a sweep holds DIR/.sweep.lock while it runs and removes it at its end
        ended = all(h is False for h in held)
        quiet_s = time.time() - (mtime(path / "trials.csv") or mtime(path) or 0.0)
        if any(h is True for h in held) or (not ended and quiet_s < ACTIVE_S):
            status = "running"
        elif total and len(done) >= total:
            status = "completed"
        elif any(r.get("status") not in ("completed", "interrupted") for r in rows.values()):
            status = "failed"
        else:
            status = "interrupted"
        return clean(
            {
                "kind": "sweep",
                "id": self.ident(path),
                "name": path.name,
                "env_id": meta.get("env_id"),
                "backend": meta.get("backend"),
                "status": status,
                "trials_done": len(done),
                "trials_total": total,
                "episodes": meta.get("episodes"),
                "best_ma100": max(best) if best else None,
                "solved": sum(1 for r in done if number(r.get("solved_at")) is not None),
                "grid": meta.get("grid") or {},
                "reward_threshold": meta.get("reward_threshold"),
                "started": started_at(path, "sweep.json"),
                "updated": mtime(path / "trials.csv"),
            }
        )

    def _latest_trials(self, path: Path) -> dict[tuple[str, str], dict[str, str]]:
        latest: dict[tuple[str, str], dict[str, str]] = {}
        for r in self.tail(path / "trials.csv").dicts():
            latest[(r.get("point", ""), r.get("seed", ""))] = r  # a re-run's newest row wins
        return latest

    def sweep_detail(self, ident: str) -> dict[str, Any]:
        """The sweep page's data: trial counts and states, the figure's table, the trials."""
        path = self.resolve(ident, "sweep")
        out = self.sweep_overview(path)
        rows = self._latest_trials(path)
        by_dir = {Path(r.get("run_dir", "")).name: r for r in rows.values()}
        trials = []
        for d in sorted(p for p in (path / "trials").glob("*") if is_run(p)):
            row = by_dir.get(d.name)
            if row is not None and row.get("status") == "completed":
                # Finished and recorded: trials.csv says it all (no need to open the run).
                episodes = number(row.get("episodes"))
                run = {"id": self.ident(d), "status": "completed", "episodes": episodes}
                run.update(best_ma100=number(row.get("best_ma100")))
                run.update(solved_at=number(row.get("solved_at")))
            else:
                run = self.run_overview(d)
            status = run["status"]
            if row is not None and status != "running":
                status = row.get("status") or "unknown"
            elif status == "running" and out["status"] != "running":
                status = "interrupted"  # its sweep has ended, so has the trial
            trials.append(
                {
                    "name": d.name,
                    "run": run["id"],
                    "status": status,
                    "seed": row.get("seed") if row else None,
                    "episodes": run["episodes"],
                    "episodes_target": out["episodes"],
                    "best_ma100": run["best_ma100"],
                    "solved_at": run["solved_at"],
                    "values": {k: row.get(k) for k in out["grid"]} if row else {},
                    "message": (row or {}).get("message") or None,
                }
            )
        counts = {s: sum(t["status"] == s for t in trials) for s in ("completed", "running")}
        counts["failed"] = sum(t["status"] in ("failed", "diverged") for t in trials)
        counts["interrupted"] = len(trials) - sum(counts.values())
        counts["pending"] = max(0, int(out["trials_total"] or 0) - len(trials))
        keys = list(out["grid"])
        out.update(
            counts=counts,
            trials=clean(trials),
            x_key=keys[0] if keys else None,
            curve_key=keys[1] if len(keys) > 1 else None,
            figure=self._sweep_figure(list(rows.values()), keys),
        )
        return out

    def _sweep_figure(self, rows: list[dict[str, str]], keys: list[str]) -> dict[str, Any]:
        """Median, min and max of best_ma100 over the completed trials of each grid point."""
        from labrl.plots import sweep_table

        if not keys:
            return {"curves": []}
        x, curve = keys[0], (keys[1] if len(keys) > 1 else None)
        metric = "best_ma100"
        if not any(number(r.get(metric)) is not None for r in rows):
            metric = "mean_return"  # runs shorter than 100 episodes
        usable = [r for r in rows if number(r.get(metric)) is not None]
        table = sweep_table(usable, x, curve, metric)
        curves = [
            {
                "value": c,
                "x": finite(t["x"]),
                "x_text": [str(v) for v in t["x_text"]],
                "median": finite(t["median"], 4),
                "min": finite(t["min"], 4),
                "max": finite(t["max"], 4),
                "n": [int(v) for v in t["n"]],
            }
            for c, t in table.items()
        ]
        return {"metric": metric, "x": x, "curve": curve, "curves": curves}

    # -- the index ---------------------------------------------------------------------------------
    def index(self) -> list[dict[str, Any]]:
        """Every run and sweep under DIR, newest first."""
        entries = []
        for kind, path in walk(self.root):
            try:
                entries.append(
                    self.run_overview(path) if kind == "run" else self.sweep_overview(path)
                )
            except OSError:  # deleted while being read
                continue
        entries.sort(key=lambda e: e.get("started") or 0.0, reverse=True)
        return entries


_thresholds: dict[str, float | None] = {}


def _threshold(env_id: str) -> float | None:
    """The task's solved level (labrl.task.reward_threshold), cached per task id."""
    if env_id not in _thresholds:
        from labrl.task import reward_threshold

        _thresholds[env_id] = reward_threshold(env_id)
    return _thresholds[env_id]
