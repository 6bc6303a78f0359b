"""The run directory (docs/design.md, "Run directory"): records, checkpoints, resume.

::

    runs/<UTC timestamp>-<name>/
      recipe.yaml     fully resolved recipe, as run
      meta.json       versions, git revision, seed, backend.describe()
      episodes.csv    one row per episode, appended and flushed as it ends
      checkpoints/    readout weights per episode (ep000180.npy)
      state/          latest.npz: the full state for --resume (labrl.state_file,
                      numpy + JSON, no pickle); lock: the owning process
      summary.json    solved_at, best_ma100, episodes, env_id, backend, status
      rewards.png     reward per episode with the 100-episode moving average

Every file that is rewritten is written to a temporary name (``NAME.tmp``)
and renamed, so a kill at any moment leaves either the old or the new
version; a failed write removes its temporary file. episodes.csv grows by
one ``write`` per row, cut back if it fails, and a row left unterminated by
a kill is ignored and cut on resume. A write that fails raises
:class:`~labrl.errors.StorageError` naming the file (a full disk: "no space
left on device writing PATH").
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import os
import platform
import subprocess
import sys
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import IO, Any

import numpy as np

from labrl import state_file
from labrl.errors import InputError, StorageError
from labrl.locks import Lock, run_lock

#: The fixed leading columns of episodes.csv; backends may append their own.
EPISODE_COLUMNS = ["episode", "return", "steps", "epsilon", "train_return", "wall_s", "total_steps"]
STATE_FILE = "latest.npz"
#: The pickle state of labrl before the npz format: refused, never opened.
LEGACY_STATE_FILE = "latest.pkl"


def storage_error(exc: OSError, path: Path) -> StorageError:
    """The one-line error of a failed write of ``path``."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return StorageError(f"no space left on device writing {path}")
    return StorageError(f"cannot write {path}: {exc.strerror or exc}")


def atomic_write(path: Path, write: Callable[[IO[bytes]], None]) -> None:
    """Write ``path`` by ``write(fh)`` into ``PATH.tmp``, then rename it over ``path``.

    The rename is atomic, so a killed process leaves the old or the new file,
    never a mix. On any failure (a full disk, Ctrl-C) the temporary file is
    removed and ``path`` keeps its old content. (No fsync: it guards against
    power loss, not against a kill, and would cost milliseconds per episode
    on the replay state.)

    Raises:
        StorageError: the write failed (OSError), naming ``path``.
    """
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError):
            raise storage_error(exc, path) from exc
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """:func:`atomic_write` of ``data``."""
    atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: Path, text: str) -> None:
    """Text variant of :func:`atomic_write_bytes`."""
    atomic_write_bytes(path, text.encode())


def _complete_lines(data: bytes) -> bytes:
    """``data`` without a last line that has no newline (a row cut by a kill)."""
    end = data.rfind(b"\n") + 1
    return data[:end]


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
    """Mean over each full window: element k is the mean of returns[k .. k+window-1].

    So element k belongs to episode k + window (1-based), the last of its
    window; ``len(returns) - window + 1`` elements, none if fewer returns.
    """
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
    """One run's folder: create it, own it, append episodes, checkpoint, save and load state."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock: Lock | None = None
        self._lock_depth = 0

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
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise storage_error(exc, parent) from None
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

    # -- ownership -------------------------------------------------------
    @contextlib.contextmanager
    def owned(self) -> Iterator[RunDirectory]:
        """Hold the run's lock (``state/lock``) inside; nested use of one object is free.

        Taking it removes the temporary files a killed owner left behind.

        Raises:
            LockedError: another process owns the run (the message names it).
        """
        if self._lock_depth == 0:
            (self.path / "state").mkdir(exist_ok=True)
            lock = run_lock(self.path)
            lock.acquire()
            self._lock = lock
            self._remove_leftovers()
        self._lock_depth += 1
        try:
            yield self
        finally:
            self._lock_depth -= 1
            if self._lock_depth == 0 and self._lock is not None:
                self._lock.release()
                self._lock = None

    def _remove_leftovers(self) -> None:
        """Delete temporary files a killed owner left (``*.tmp``, the figure's ``*.tmp.png``)."""
        for folder in (self.path, self.path / "state", self.path / "checkpoints"):
            for tmp in [*folder.glob("*.tmp"), *folder.glob("*.tmp.png")]:
                with contextlib.suppress(OSError):
                    tmp.unlink()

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

    def write_recipe(self, recipe_yaml: str) -> bool:
        """Write recipe.yaml unless it already holds ``recipe_yaml``; True if written."""
        with contextlib.suppress(OSError):
            if self.recipe_path.read_text() == recipe_yaml:
                return False
        atomic_write_text(self.recipe_path, recipe_yaml)
        return True

    def write_meta(self, meta: dict[str, Any]) -> None:
        full = {"versions": versions(), "git_revision": _git_revision(), "argv": sys.argv, **meta}
        atomic_write_text(self.path / "meta.json", json.dumps(full, indent=2, default=str) + "\n")

    def read_meta(self) -> dict[str, Any]:
        p = self.path / "meta.json"
        return json.loads(p.read_text()) if p.exists() else {}

    # -- episodes.csv ----------------------------------------------------
    def append_episode(self, row: dict[str, Any]) -> None:
        """Append one episode row (with the header if the file is new) in one ``write``.

        The row is in the OS when this returns. If the write fails (a full
        disk) the file is cut back to its old length, so no partial row stays.

        Raises:
            StorageError: the row could not be written.
        """
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=list(row))
        path = self.episodes_path
        try:
            fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except OSError as exc:
            raise storage_error(exc, path) from exc
        try:
            size = os.fstat(fd).st_size
            if size == 0:
                writer.writeheader()
            writer.writerow(row)
            data = memoryview(buf.getvalue().encode())
            try:
                while data:
                    data = data[os.write(fd, data) :]
            except BaseException:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, size)
                raise
        except OSError as exc:
            raise storage_error(exc, path) from exc
        finally:
            os.close(fd)

    def _episode_bytes(self) -> bytes:
        """episodes.csv up to its last complete line (b"" if missing)."""
        try:
            return _complete_lines(self.episodes_path.read_bytes())
        except FileNotFoundError:
            return b""

    def read_episodes(self) -> list[dict[str, str]]:
        """The complete rows of episodes.csv (a row cut by a kill is left out)."""
        text = self._episode_bytes().decode()
        return list(csv.DictReader(io.StringIO(text, newline="")))

    def returns(self) -> np.ndarray:
        return np.array([float(r["return"]) for r in self.read_episodes()], dtype=np.float64)

    def truncate_episodes(self, n: int) -> None:
        """Keep the header and the first ``n`` rows (rows past the saved state are re-run),
        and cut a last row left unterminated by a kill."""
        if not self.episodes_path.exists():
            return
        raw = self.episodes_path.read_bytes()
        lines = _complete_lines(raw).splitlines(keepends=True)
        keep = b"".join(lines[: n + 1])
        if keep != raw:
            atomic_write_bytes(self.episodes_path, keep)

    # -- checkpoints and state -------------------------------------------
    def save_checkpoint(self, episode: int, weights: np.ndarray) -> None:
        atomic_write(
            self.checkpoint_path(episode), lambda fh: np.save(fh, weights, allow_pickle=False)
        )

    def load_checkpoint(self, episode: int | None = None) -> tuple[int, np.ndarray]:
        """Weights of ``episode`` (default: the latest checkpoint), read without pickle."""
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
        try:
            weights = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise InputError(f"{path}: not a readable checkpoint ({exc})") from None
        if not isinstance(weights, np.ndarray):
            raise InputError(f"{path}: not a readable checkpoint (an archive, not one array)")
        return episode, weights

    @property
    def legacy_state_path(self) -> Path:
        return self.path / "state" / LEGACY_STATE_FILE

    def save_state(self, state: dict[str, Any]) -> None:
        """Write the resumable state (:mod:`labrl.state_file`) atomically to state/latest.npz.

        Raises:
            StorageError: the write failed; the previous state is intact.
            labrl.state_file.StateFormatError: ``state`` holds a type the format
                does not store (an object array, a class instance), before anything
                is written.
        """
        encoded = state_file.encode(state)  # refuse a bad type before touching the disk
        atomic_write(self.state_path, lambda fh: state_file.write_encoded(fh, *encoded))

    def load_state(self) -> dict[str, Any] | None:
        """The saved state, or None if there is none. Never unpickles anything.

        Raises:
            InputError: the run holds a pickle state of an older labrl (never
                opened), or state/latest.npz is not a readable state.
        """
        if self.legacy_state_path.exists():
            raise InputError(
                f"{self.legacy_state_path}: a pickle state of an older labrl, which this version "
                "never opens; finish the run with the labrl version that wrote it, or start a "
                "new run"
            )
        if not self.state_path.exists():
            return None
        try:
            state = state_file.read(self.state_path)
        except state_file.StateFormatError as exc:
            raise InputError(f"{self.state_path}: {exc}") from None
        if not isinstance(state, dict):
            raise InputError(f"{self.state_path}: not a run state (no mapping at its root)")
        return state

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
