"""Print the numbers REPRODUCTION.md reports, from sweep folders or run directories.

Usage: python reproduce/summarize.py PATH [PATH ...]

For a sweep folder (made by ``labrl sweep``): per grid point, the trials that
completed and solved, ``solved_at`` and ``best_ma100`` as median [min, max]
over trials, and (CartPole) the first episode with a full 200-step return.
For a run directory: the same for that one run. Nothing is recomputed that
the run did not record: every number comes from summary.json / episodes.csv.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np


def first_full(run_dir: Path) -> int | None:
    """First episode whose return is the task's maximum (CartPole: 200 steps balanced)."""
    summary = json.loads((run_dir / "summary.json").read_text())
    if not str(summary.get("env_id", "")).startswith("CartPole"):
        return None
    import gymnasium as gym

    full = gym.spec(summary["env_id"]).max_episode_steps
    with open(run_dir / "episodes.csv", newline="") as fh:
        for row in csv.DictReader(fh):
            if float(row["return"]) >= full:
                return int(row["episode"])
    return None


def spread(values: list[float | None]) -> str:
    """median [min, max] of the values that exist, and how many are missing."""
    have = [v for v in values if v is not None]
    if not have:
        return "none"
    text = f"{np.median(have):g} [{min(have):g}, {max(have):g}]"
    missing = len(values) - len(have)
    return text + (f" ({missing} none)" if missing else "")


def number(text: str) -> float | None:
    return float(text) if text not in ("", None) else None


def summarize_sweep(d: Path) -> None:
    meta = json.loads((d / "sweep.json").read_text()) if (d / "sweep.json").exists() else {}
    with open(d / "trials.csv", newline="") as fh:
        latest = {(r["point"], r["seed"]): r for r in csv.DictReader(fh)}
    print(f"# {d}: {meta.get('env_id')} on {meta.get('backend')}, {meta.get('episodes')} episodes")
    points: dict[str, list[dict[str, str]]] = {}
    for r in latest.values():
        points.setdefault(r["point"], []).append(r)
    for point, rows in points.items():
        ok = [r for r in rows if r["status"] == "completed"]
        solved = [number(r["solved_at"]) for r in ok]
        full = [first_full(d / r["run_dir"]) for r in ok]
        wall = sum(number(r["wall_s"]) or 0.0 for r in rows)
        print(
            f"{point}: {len(ok)}/{len(rows)} completed, "
            f"{sum(s is not None for s in solved)} solved; solved_at {spread(solved)}; "
            f"best_ma100 {spread([number(r['best_ma100']) for r in ok])}; "
            + (f"first 200 at {spread(full)}; " if any(f is not None for f in full) else "")
            + f"trial time {wall:.0f} s in all"
        )


def summarize_run(d: Path) -> None:
    s = json.loads((d / "summary.json").read_text())
    full = first_full(d)
    print(
        f"{d}: status {s.get('status')}, episodes {s.get('episodes')}, solved_at "
        f"{s.get('solved_at')}, best_ma100 {s.get('best_ma100')}"
        + (f", first 200 at {full}" if full is not None else "")
    )


def main(paths: list[str]) -> int:
    for p in map(Path, paths):
        if (p / "trials.csv").is_file():
            summarize_sweep(p)
        elif (p / "summary.json").is_file():
            summarize_run(p)
        else:
            print(f"{p}: neither a sweep folder nor a finished run directory", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
