"""Checks that refuse a sweep before anything is written: its options and memory.

Each raises :class:`~labrl.errors.InputError` with one line naming the option
or key and, for memory, how much is needed against how much the machine has.
"""

from __future__ import annotations

import importlib.util
import math
import os
from typing import TYPE_CHECKING

from labrl.errors import InputError
from labrl.memory_budget import available_memory_bytes, memory_estimate_bytes
from labrl.recipe import Recipe

if TYPE_CHECKING:
    from labrl.sweep.plan import SweepPlan

GIB = 2**30


def trial_bytes(recipe: Recipe) -> int:
    """Memory estimate of one trial, bytes.

    The replay memory (:func:`labrl.memory_budget.memory_estimate_bytes`),
    plus the reservoir: its delay history and noise of ``nodes x
    samples_per_node`` float64 values (4 such arrays; ``samples_per_node`` is
    1 for a backend without it) and its input and output vectors.
    """
    nodes = recipe.reservoir.nodes
    samples = getattr(recipe.backend_settings(), "samples_per_node", 1)
    reservoir = nodes * 8 * (4 * samples + 2)
    return memory_estimate_bytes(recipe) + reservoir


def _gib(n: float) -> str:
    return f"{n / GIB:,.1f} GiB"


def check_memory(
    plan: SweepPlan, lockstep: int, workers: int | None, scheduler: str | None
) -> None:
    """Refuse trials that would not fit in this machine's memory at once.

    At once: one task in this process (instruments, ``--workers 0``), else one
    per local worker (at most as many as there are tasks). Each task holds up
    to ``lockstep`` trials of :func:`trial_bytes`. Workers of a ``--scheduler``
    run elsewhere and are not checked.

    Raises:
        InputError: the estimate exceeds :func:`labrl.memory_budget.available_memory_bytes`.
    """
    if scheduler is not None:
        return
    group = min(max(1, lockstep), len(plan.seeds))
    n_points = math.prod(len(a.texts) for a in plan.axes)
    n_tasks = n_points * math.ceil(len(plan.seeds) / group)
    sequential = plan.sequential or workers == 0
    at_once = 1 if sequential else min(workers or os.cpu_count() or 1, n_tasks)
    need = at_once * group * plan.trial_bytes
    have = available_memory_bytes()
    if have is None or need <= have:
        return
    per_trial = "agent.memory x 2 node vectors x reservoir.nodes x 4 bytes, plus the reservoir"
    if group > 1:
        what = f"--lockstep {lockstep}: {at_once} group(s) of {group} trials at once need"
        advice = "lower --lockstep, --workers or agent.memory"
    else:
        what = f"agent.memory: {at_once} trial(s) at once need"
        advice = "lower agent.memory or reservoir.nodes" + ("" if sequential else ", or --workers")
    raise InputError(
        f"{what} about {_gib(need)} ({per_trial} = {_gib(plan.trial_bytes)} per trial); "
        f"this machine has {_gib(have)} available; {advice}"
    )


def check_run_options(
    plan: SweepPlan, lockstep: int, workers: int | None, scheduler: str | None
) -> None:
    """The options of :func:`labrl.sweep.run_sweep`, checked against the plan.

    Raises:
        InputError: ``--workers`` with ``--scheduler``, a lockstep group the backend or
            the update rule cannot run, Dask missing, or too little memory.
    """
    if scheduler is not None and workers is not None:
        raise InputError("--workers sizes a local cluster; give it or --scheduler, not both")
    if workers is not None and workers < 0:
        raise InputError(f"--workers {workers}: 0 (in this process) or more")
    if lockstep < 1:
        raise InputError(f"--lockstep {lockstep}: at least 1 trial per group")
    if lockstep > 1:
        from labrl.backend import get_backend, too_many_trials

        kind = plan.recipe.backend.kind
        most = get_backend(kind).max_trials
        if most is not None and lockstep > most:
            raise InputError(too_many_trials(kind, most, lockstep))
        # a backend section may cap the trials per instance (awg-osc: per round trip)
        cap = getattr(plan.recipe.backend_settings(kind), "max_trials", None)
        if isinstance(cap, int) and lockstep > cap:
            raise InputError(
                f"--lockstep {lockstep}: above backend.{kind.replace('-', '_')}.max_trials {cap}"
            )
        if "mean" in plan.updates:  # lockstep is tested for the per-sample rules only
            raise InputError(
                "--lockstep: agent.update=mean runs one trial at a time (sequential, target "
                "and double run in lockstep)"
            )
    if not (plan.sequential or workers == 0) and importlib.util.find_spec("distributed") is None:
        raise InputError(
            "labrl sweep runs trials on Dask: pip install 'labrl[sweep]' "
            "(or --workers 0 for one trial at a time in this process)"
        )
    check_memory(plan, lockstep, workers, scheduler)


__all__ = ["check_memory", "check_run_options", "trial_bytes"]
