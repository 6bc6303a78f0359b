"""The run directory (DESIGN.md, "Run directory"): records, checkpoints, resume.

::

    runs/<UTC timestamp>-<name>/
      recipe.yaml     fully resolved recipe, as run
      meta.json       versions, git revision, seed, backend.describe()
      episodes.csv    one row per episode, appended and flushed as it ends
      checkpoints/    readout weights per episode (ep000180.npy)
      state/          latest full state for --resume (latest.pkl, atomic)
      summary.json    solved_at, best_ma100, episodes, env_id, backend, status
      rewards.png     reward per episode with the 100-episode moving average

Every file that is rewritten is written to a temporary name and renamed,
so a kill at any moment leaves either the old or the new version.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import pickle
import platform
import subprocess
import sys
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from labrl.errors import InputError

#: The fixed leading columns of episodes.csv; backends may append their own.
EPISODE_COLUMNS = ["episode", "return", "steps", "epsilon", "train_return", "wall_s", "total_steps"]
STATE_FILE = "latest.pkl"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename.

    The rename is atomic, so a killed process leaves the old or the new file,
    never a mix. (No fsync: it guards against power loss, not against a kill,
    and would cost milliseconds per episode on the replay state.)
    """
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    """Text variant of :func:`atomic_write_bytes`."""
    atomic_write_bytes(path, text.encode())


def utc_stamp() -> str:
    """UTC timestamp for run directory names, e.g. ``20261212T141500Z``."""
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def _git_revision() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def versions() -> dict[str, str]:
    """Versions of Python and the packages that shape a run's numbers."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("labrl", "numpy", "scipy", "numba", "gymnasium", "pyvisa", "pyvisa-py"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[pkg] = metadata.version(pkg)
    return out


def moving_average(returns: np.ndarray, window: int = 100) -> np.ndarray:
    """Trailing mean over full windows: element k is the mean of returns[k-window+1 .. k]."""
    r = np.asarray(returns, dtype=np.float64)
    if r.size < window:
        return np.empty(0)
    c = np.cumsum(np.concatenate([[0.0], r]))
    return (c[window:] - c[:-window]) / window


def solved_at(returns: np.ndarray, threshold: float | None, window: int = 100) -> int | None:
    """Episode (1-based) at which the moving average first reaches ``threshold``, else None."""
    if threshold is None:
        return None
    ma = moving_average(returns, window)
    hit = np.flatnonzero(ma >= threshold)
    return int(hit[0]) + window if hit.size else None


class RunDirectory:
    """One run's folder: create it, append episodes, checkpoint, save and load state."""

    def __init__(self, path: Path):
        self.path = Path(path)

    # -- creation and opening --------------------------------------------
    @classmethod
    def create(cls, parent: str | Path, name: str) -> RunDirectory:
        """Make ``parent/<UTC stamp>-<name>/`` (with a suffix if it exists)."""
        parent = Path(parent)
        try:
            parent.mkdir(parents=True, exist_ok=True)
            if not os.access(parent, os.W_OK):
                raise PermissionError(f"{parent} is not writable")
            base = f"{utc_stamp()}-{name}"
            path = parent / base
            n = 1
            while True:
                try:
                    path.mkdir()
                    break
                except FileExistsError:
                    n += 1
                    path = parent / f"{base}-{n}"
            (path / "checkpoints").mkdir()
            (path / "state").mkdir()
        except (PermissionError, NotADirectoryError, FileExistsError, OSError) as exc:
            raise InputError(
                f"--out {parent}: cannot create a run directory there: {exc}"
            ) from None
        return cls(path)

    @classmethod
    def open(cls, path: str | Path) -> RunDirectory:
        """An existing run directory; InputError if ``path`` is not one."""
        path = Path(path)
        if not path.is_dir() or not (path / "recipe.yaml").is_file():
            raise InputError(f"{path}: not a labrl run directory (no recipe.yaml)")
        return cls(path)

    # -- files -----------------------------------------------------------
    @property
    def recipe_path(self) -> Path:
        return self.path / "recipe.yaml"

    @property
    def episodes_path(self) -> Path:
        return self.path / "episodes.csv"

    @property
    def summary_path(self) -> Path:
        return self.path / "summary.json"

    @property
    def plot_path(self) -> Path:
        return self.path / "rewards.png"

    @property
    def state_path(self) -> Path:
        return self.path / "state" / STATE_FILE

    def checkpoint_path(self, episode: int) -> Path:
        return self.path / "checkpoints" / f"ep{episode:06d}.npy"

    def write_recipe(self, recipe_yaml: str) -> None:
        atomic_write_text(self.recipe_path, recipe_yaml)

    def write_meta(self, meta: dict[str, Any]) -> None:
        full = {"versions": versions(), "git_revision": _git_revision(), "argv": sys.argv, **meta}
        atomic_write_text(self.path / "meta.json", json.dumps(full, indent=2, default=str) + "\n")

    def read_meta(self) -> dict[str, Any]:
        p = self.path / "meta.json"
        return json.loads(p.read_text()) if p.exists() else {}

    # -- episodes.csv ----------------------------------------------------
    def append_episode(self, row: dict[str, Any]) -> None:
        """Append one episode row and flush it to the OS before returning."""
        new = not self.episodes_path.exists() or self.episodes_path.stat().st_size == 0
        with open(self.episodes_path, "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)
            fh.flush()

    def read_episodes(self) -> list[dict[str, str]]:
        if not self.episodes_path.exists():
            return []
        with open(self.episodes_path, newline="") as fh:
            return list(csv.DictReader(fh))

    def returns(self) -> np.ndarray:
        return np.array([float(r["return"]) for r in self.read_episodes()], dtype=np.float64)

    def truncate_episodes(self, n: int) -> None:
        """Keep the header and the first ``n`` rows (rows past the saved state are re-run)."""
        if not self.episodes_path.exists():
            return
        lines = self.episodes_path.read_text().splitlines(keepends=True)
        if len(lines) > n + 1:
            atomic_write_text(self.episodes_path, "".join(lines[: n + 1]))

    # -- checkpoints and state -------------------------------------------
    def save_checkpoint(self, episode: int, weights: np.ndarray) -> None:
        buf = io.BytesIO()
        np.save(buf, weights)
        atomic_write_bytes(self.checkpoint_path(episode), buf.getvalue())

    def load_checkpoint(self, episode: int | None = None) -> tuple[int, np.ndarray]:
        """Weights of ``episode`` (default: the latest checkpoint)."""
        if episode is None:
            found = sorted((self.path / "checkpoints").glob("ep*.npy"))
            if not found:
                raise InputError(f"{self.path}: the run has no checkpoints")
            path = found[-1]
            episode = int(path.stem[2:])
        else:
            path = self.checkpoint_path(episode)
            if not path.exists():
                have = sorted(int(p.stem[2:]) for p in (self.path / "checkpoints").glob("ep*.npy"))
                span = f"{have[0]}-{have[-1]}" if have else "none"
                raise InputError(
                    f"{self.path}: no checkpoint for episode {episode} (checkpoints: {span})"
                )
        return episode, np.load(path)

    def save_state(self, state: dict[str, Any]) -> None:
        atomic_write_bytes(self.state_path, pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL))

    def load_state(self) -> dict[str, Any] | None:
        if not self.state_path.exists():
            return None
        with open(self.state_path, "rb") as fh:
            return pickle.load(fh)

    # -- summary ---------------------------------------------------------
    def write_summary(self, summary: dict[str, Any]) -> None:
        atomic_write_text(self.summary_path, json.dumps(summary, indent=2) + "\n")

    def read_summary(self) -> dict[str, Any]:
        return json.loads(self.summary_path.read_text()) if self.summary_path.exists() else {}


def summarise(returns: np.ndarray, threshold: float | None, **fields: Any) -> dict[str, Any]:
    """summary.json content: solved_at and best 100-episode average of ``returns``."""
    ma = moving_average(returns)
    return {
        "solved_at": solved_at(returns, threshold),
        "best_ma100": float(ma.max()) if ma.size else None,
        "episodes": int(len(returns)),
        "reward_threshold": threshold,
        "mean_return": float(np.mean(returns)) if len(returns) else None,
        **fields,
    }
