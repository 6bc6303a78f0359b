"""Reading files that another process is writing: run and sweep records for ``labrl serve``.

- episodes.csv and trials.csv grow by appends: :class:`CsvTail` reads from the
  byte offset it reached last time up to the last complete line, and from the
  start again when the file was replaced or shortened (``--resume`` truncates
  episodes.csv by an atomic rewrite);
- JSON and YAML files are written atomically, but may be missing or (edited
  by hand) malformed: they read as empty;
- a lock file is held if a file lock is on it (Linux ``/proc/locks``) or the
  live process of this machine it names (``pid``, ``host``) still runs.

Values leave as JSON a browser parses: NaN and infinity become null.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import socket
import threading
from pathlib import Path
from typing import Any

import numpy as np
import yaml


# -- small readers -------------------------------------------------------------------------------
def read_json(path: Path) -> dict[str, Any]:
    """A JSON object from ``path``; {} if missing, unreadable or not an object."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def read_yaml(path: Path) -> dict[str, Any]:
    """A YAML mapping from ``path`` (safe loader); {} if missing or malformed."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def mtime(path: Path) -> float | None:
    try:
        return path.stat().st_mtime
    except OSError:
        return None


def number(text: Any) -> float | None:
    """A CSV cell as a finite float, else None (blank, text, NaN, inf)."""
    try:
        x = float(text)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def finite(values: Any, digits: int | None = None) -> list[float | None]:
    """A JSON-safe list of floats: non-finite values become None, optionally rounded."""
    arr = np.asarray(values, dtype=np.float64).ravel()
    out: list[float | None] = []
    for x in arr.tolist():
        out.append((round(x, digits) if digits is not None else x) if math.isfinite(x) else None)
    return out


def clean(obj: Any) -> Any:
    """``obj`` with NaN/inf floats as None, so it is valid JSON for a browser."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    return obj


class CsvTail:
    """The complete rows of a CSV file that grows by appends, read incrementally."""

    def __init__(self, path: Path):
        self.path = path
        self.header: list[str] = []
        self.rows: list[list[str]] = []
        self._offset = 0
        self._ident: tuple[int, int] | None = None
        self._lock = threading.Lock()

    def _reset(self) -> None:
        self.header, self.rows, self._offset, self._ident = [], [], 0, None

    def refresh(self) -> CsvTail:
        """Take in the lines appended since the last call (all of them if the file was replaced)."""
        with self._lock:
            try:
                st = os.stat(self.path)
            except OSError:
                self._reset()
                return self
            ident = (st.st_dev, st.st_ino)
            if ident != self._ident or st.st_size < self._offset:
                self._reset()
                self._ident = ident
            if st.st_size == self._offset:
                return self
            try:
                with open(self.path, "rb") as fh:
                    fh.seek(self._offset)
                    data = fh.read(st.st_size - self._offset)
            except OSError:
                return self
            end = data.rfind(b"\n")
            if end < 0:  # not one complete line yet
                return self
            self._offset += end + 1
            lines = data[: end + 1].decode("utf-8", errors="replace").splitlines()
            if not self.header and lines:
                self.header = next(csv.reader([lines[0]]), [])
                lines = lines[1:]
            width = len(self.header)
            self.rows.extend(r for r in csv.reader(lines) if len(r) == width)
            return self

    def dicts(self) -> list[dict[str, str]]:
        return [dict(zip(self.header, r, strict=True)) for r in self.rows]

    def column(self, name: str, start: int = 0) -> list[float | None]:
        """Column ``name`` from row ``start`` on, as numbers (None where blank or not one)."""
        if name not in self.header:
            return []
        i = self.header.index(name)
        return [number(r[i]) for r in self.rows[start:]]


# -- locks -------------------------------------------------------------------------------------
def _flocked_inodes() -> set[tuple[str, int]] | None:
    """(device, inode) of every file locked on this machine (Linux /proc/locks), else None."""
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        return None
    held = set()
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 6 and parts[-3].count(":") == 2:
            major, minor, inode = parts[-3].split(":")
            held.add((f"{int(major, 16)}:{int(minor, 16)}", int(inode)))
    return held


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def lock_held(path: Path) -> bool | None:
    """Whether the lock file ``path`` is held: by a live pid it names, or a file lock on it.

    None when it cannot be told (no pid on this host, no /proc/locks).
    """
    try:
        st = path.stat()
        text = path.read_text(errors="replace")[:4096]
    except OSError:
        return None
    flocked = _flocked_inodes()
    if (
        flocked is not None
        and (f"{os.major(st.st_dev)}:{os.minor(st.st_dev)}", st.st_ino) in flocked
    ):
        return True
    data: Any
    try:
        data = json.loads(text)
    except ValueError:
        data = None
    pid = host = None
    if isinstance(data, dict):
        pid, host = data.get("pid"), data.get("host") or data.get("hostname")
    else:
        m = re.search(r"\bpid\W+(\d+)", text) or re.match(r"\s*(\d+)\b", text)
        pid = m.group(1) if m else None
        h = re.search(r"\bhost(?:name)?\W+([\w.-]+)", text)
        host = h.group(1) if h else None
    try:
        pid = int(pid) if pid is not None else None
    except (TypeError, ValueError):
        pid = None
    if pid is None:  # a plain file lock: /proc/locks has told whether it is held
        return False if flocked is not None else None
    if host is None or host in (socket.gethostname(), socket.getfqdn()):
        return _pid_alive(pid)
    return None  # held by another machine's process, or stale: cannot tell from here


def lock_files(folder: Path) -> list[Path]:
    """Lock files of a run or sweep folder: ``*.lock`` or ``lock`` in it or its state/."""
    found = []
    for d in (folder, folder / "state"):
        try:
            with os.scandir(d) as it:
                found += [Path(e.path) for e in it if e.name == "lock" or e.name.endswith(".lock")]
        except OSError:
            continue
    return found
