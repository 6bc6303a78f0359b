"""The sweep folder's records: DIR/trials.csv (one row per finished trial) and DIR/sweep.json.

::

    DIR/
      sweep.json                     the command: recipe, grid, seeds, overrides, task threshold
      trials.csv                     one row per finished trial, appended and flushed
      trials/<point-id>-seed<S>/     the trial's run directory (docs/design.md, "Run directory")
      sweep.png                      best 100-episode average against the first grid key

A row is built in one place, :func:`trial_row`, from the trial's summary.json.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labrl.errors import InputError

if TYPE_CHECKING:
    from labrl.sweep.plan import TrialSpec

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
LOCK_FILE = ".sweep.lock"


# -- rows ---------------------------------------------------------------------------------
def base_row(spec: TrialSpec) -> dict[str, Any]:
    """The columns of a trial's row known before it runs: point, grid values, seed, paths."""
    return {
        "point": spec.point_id,
        **spec.point,
        "seed": spec.seed,
        "run_dir": spec.run_dir,
        "recipe_sha": spec.recipe_sha,
    }


def trial_row(
    spec: TrialSpec,
    summary: dict[str, Any],
    steps: int,
    wall_s: float,
    message: str | None = None,
    failed: bool = False,
) -> dict[str, Any]:
    """A trial's trials.csv row from its summary.json content.

    Args:
        summary: the trial's summary (status, best_ma100, solved_at, mean_return, episodes).
        steps: total environment steps (episodes.csv's last ``total_steps``).
        wall_s: this attempt's time on its worker, s.
        message: why the trial did not complete.
        failed: the run ended with a non-zero code: a ``completed`` status becomes ``failed``.
    """
    status = summary.get("status", "failed" if failed else "completed")
    if failed and status == "completed":
        status = "failed"
    return {
        **base_row(spec),
        "status": status,
        "best_ma100": summary.get("best_ma100"),
        "solved_at": summary.get("solved_at"),
        "mean_return": summary.get("mean_return"),
        "episodes": summary.get("episodes", 0),
        "steps": steps,
        "wall_s": round(wall_s, 3),
        "message": message,
    }


def failed_row(spec: TrialSpec, message: str, wall_s: float = 0.0) -> dict[str, Any]:
    """The row of a trial that raised, or whose worker was lost."""
    return {**base_row(spec), "status": "failed", "message": message, "wall_s": round(wall_s, 3)}


# -- trials.csv ------------------------------------------------------------------------------
class TrialsFile:
    """DIR/trials.csv: rows appended and flushed as trials finish."""

    def __init__(self, path: Path, columns: list[str]):
        self.path, self.columns = path, columns

    def read(self) -> list[dict[str, str]]:
        """The rows so far.

        Raises:
            InputError: the file's columns are another sweep's (other grid keys), or
                it cannot be read.
        """
        if not self.path.is_file() or self.path.stat().st_size == 0:
            return []
        try:
            with open(self.path, newline="") as fh:
                reader = csv.DictReader(fh)
                if reader.fieldnames != self.columns:
                    raise InputError(
                        f"{self.path}: holds another sweep (columns {reader.fieldnames}); "
                        "use another --out"
                    )
                return list(reader)
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise InputError(f"{self.path}: cannot read it: {exc}") from None

    def append(self, row: dict[str, Any]) -> None:
        """Append one row (its ``run_dir`` as given) and flush it to the OS."""
        new = not self.path.exists() or self.path.stat().st_size == 0
        with open(self.path, "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=self.columns, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in self.columns})
            fh.flush()


# -- sweep.json and reading a sweep back ----------------------------------------------------
def write_sweep_meta(out: Path, meta: dict[str, Any]) -> None:
    """DIR/sweep.json: the command that made the sweep (atomically replaced)."""
    from labrl.runs import atomic_write_text

    atomic_write_text(out / SWEEP_FILE, json.dumps(meta, indent=2, default=str) + "\n")


def load_sweep(sweep_dir: str | Path) -> tuple[list[dict[str, str]], dict[str, Any]]:
    """The latest row of every trial in DIR/trials.csv, and DIR/sweep.json.

    Without sweep.json, the grid keys are the columns between ``point`` and ``seed``.

    Raises:
        InputError: ``sweep_dir`` has no trials.csv, or it cannot be read.
    """
    d = Path(sweep_dir)
    path = d / TRIALS_FILE
    if not path.is_file():
        raise InputError(f"{d}: not a labrl sweep folder (no trials.csv)")
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            rows, header = list(reader), list(reader.fieldnames or [])
        meta_path = d / SWEEP_FILE
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    except (OSError, UnicodeDecodeError, csv.Error, ValueError) as exc:
        raise InputError(f"{d}: cannot read the sweep: {exc}") from None
    if not isinstance(meta, dict):
        raise InputError(f"{d / SWEEP_FILE}: not a labrl sweep.json")
    if "point" not in header or "seed" not in header:
        raise InputError(f"{path}: not a labrl trials.csv (no point and seed columns)")
    latest: dict[tuple[str, str], dict[str, str]] = {}
    for r in rows:
        latest[(r["point"], r["seed"])] = r  # a re-run trial's newest row wins
    if "grid" not in meta:
        keys = header[header.index("point") + 1 : header.index("seed")]
        meta["grid"] = {k: [] for k in keys}
    return list(latest.values()), meta


__all__ = [
    "FIGURE_FILE",
    "LEAD_COLUMNS",
    "LOCK_FILE",
    "SWEEP_FILE",
    "TAIL_COLUMNS",
    "TRIALS_FILE",
    "TrialsFile",
    "base_row",
    "failed_row",
    "load_sweep",
    "trial_row",
]
