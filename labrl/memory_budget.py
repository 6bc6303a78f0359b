"""The replay memory's size against the memory the machine has.

:func:`check_memory` is called by :func:`labrl.task.check_task` (runs, lockstep
groups) and by the sweep (every trial that runs at once), so a recipe whose
memory cannot be allocated is refused before anything starts.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from labrl.recipe import Recipe

#: Bytes of one stored transition besides the node vectors, as labrl.replay.ReplayBank
#: stores them: two int32 node-vector slots, an int64 action, a float32 reward and a
#: bool ``terminated``.
_TRANSITION_FIELD_BYTES = 4 + 4 + 8 + 4 + 1


def memory_estimate_bytes(recipe: Recipe, trials: int = 1) -> int:
    """Bytes of the replay memory of ``trials`` trials run together (lockstep groups), as
    labrl.replay.ReplayBank allocates it with float32 node vectors (codes take less).

    Per trial: M + 1 + M // 8 + 1 float32 vectors of ``reservoir.nodes`` (each stored
    once, M = ``agent.memory``) and each transition's fields, plus the level table.
    """
    m = recipe.agent.memory
    slots = m + 1 + m // 8 + 1
    return trials * (slots * recipe.reservoir.nodes * 4 + m * _TRANSITION_FIELD_BYTES) + 4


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
