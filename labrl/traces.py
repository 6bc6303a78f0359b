"""Captured instrument records in a run directory (docs/design.md, "Run directory": ``traces/``).

A backend that measures something may keep what it saw at a step, so a lab
can look back at it: one compressed numpy archive per kept step,
``traces/step<9 digits>.npz``, numeric arrays only (read with
``allow_pickle=False``). ``awg-osc`` writes one every
``backend.awg_osc.trace_every`` steps with these arrays:

==================  =======================================================
step                respond() calls of the run so far (1-based)
episode             episode of the step (1-based, as in episodes.csv)
step_in_episode     0 for the episode's first observation, then 1, 2, ...
record              (L,) float32 scope record, V
sample_rate_hz      scope sample rate, Sa/s
preamble            (2,) first and one-past-last record sample of the preamble
node_windows        (N, 2) record samples [start, stop) averaged into each node
nodes               (N,) node states returned (fraction of peak transmission)
u                   (N,) the drive u of Eq. (1), model units
dark_volts          detector V at zero transmission (node = (V - dark) / peak)
peak_volts          detector V at full transmission above dark
clipped_samples     AWG samples clipped to +-1 in this step
==================  =======================================================

Files are written to a temporary name and renamed, so a reader never sees
half a trace.
"""

from __future__ import annotations

import io
import os
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from labrl.runs import atomic_write_bytes

TRACE_DIR = "traces"
_NAME = re.compile(r"^step(\d{9,})\.npz$")


def trace_path(run_path: str | Path, step: int) -> Path:
    """``run_path/traces/step000001234.npz`` for step 1234."""
    return Path(run_path) / TRACE_DIR / f"step{step:09d}.npz"


def write_trace(run_path: str | Path, step: int, arrays: dict[str, Any]) -> Path:
    """Save ``arrays`` (numbers or numeric arrays) as the trace of ``step``, atomically."""
    path = trace_path(run_path, step)
    path.parent.mkdir(exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, step=np.int64(step), **{k: np.asarray(v) for k, v in arrays.items()})
    atomic_write_bytes(path, buf.getvalue())
    return path


def trace_steps(run_path: str | Path) -> list[int]:
    """Steps that have a trace in ``run_path``, ascending (empty if there is no traces/)."""
    try:
        with os.scandir(Path(run_path) / TRACE_DIR) as it:
            return sorted(int(m.group(1)) for e in it if (m := _NAME.match(e.name)))
    except (FileNotFoundError, NotADirectoryError):
        return []


def read_trace(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of a trace file (never unpickles).

    Raises:
        ValueError: the file is not a readable trace (e.g. truncated by a full disk).
    """
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable trace: {exc}") from None
