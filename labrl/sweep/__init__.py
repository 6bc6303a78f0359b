"""Parameter sweeps on Dask: ``labrl sweep`` (the paper's Fig. 5a/5b).

A sweep is the product of ``--grid KEY=V1,V2,...`` axes (dotted recipe keys,
as ``--set``), each point run for N seeds (``run.seed`` = 0..N-1 or
``--seeds``). Every trial is an ordinary labrl run in its own directory
(DIR/trials/<point-id>-seed<S>/), recorded as a row of DIR/trials.csv.

Trials run on a Dask ``LocalCluster`` (one single-threaded worker process per
core) or on an existing cluster (``--scheduler tcp://host:8786``). A row of
trials.csv with status ``completed`` (and the same resolved recipe) is never
run again, so re-running a killed sweep resumes it; a trial directory without
a row resumes from its saved state. A worker that dies loses only its trial,
which the scheduler runs again (up to ``--retries`` times); a trial that fails
is recorded with its message and the sweep goes on. Backends that drive
instruments (``deterministic = False``, e.g. ``awg-osc``) own one set of
instruments, so their trials run one at a time in this process.

The modules, one job each:

- ``grid``: ``--grid`` axes, ``start:stop:step`` ranges, ``--seeds``, the size limit
- ``plan``: :func:`plan_sweep` (every trial named and validated), what is still to do
- ``checks``: the tasks, run options and memory, checked before anything is written
- ``trial``: one trial or one lockstep group, run on a worker, returning rows
- ``ledger``: DIR/trials.csv and DIR/sweep.json
- ``progress``: the progress display
- ``executors``: trials in this process or on Dask
- ``orchestrate``: :func:`run_sweep` (lock, run, figure) and the sweep figure of a folder

Dask is imported only when a sweep starts: ``labrl run`` never loads it.
Exit codes: 0 every trial completed, 1 some failed, 2 bad input (nothing
ran), 130 interrupted (the sweep can be resumed).
"""

from labrl.sweep.checks import trial_bytes
from labrl.sweep.executors import WORKER_QUIET, worker_threads_env
from labrl.sweep.grid import MAX_TRIALS, Axis, expand, expand_range, parse_grid, parse_seeds
from labrl.sweep.ledger import FIGURE_FILE, SWEEP_FILE, TRIALS_FILE, load_sweep
from labrl.sweep.orchestrate import plot_sweep_dir, run_sweep
from labrl.sweep.plan import SweepPlan, TrialSpec, plan_sweep, point_id
from labrl.sweep.trial import run_trial, run_trials_lockstep

__all__ = [
    "FIGURE_FILE",
    "MAX_TRIALS",
    "SWEEP_FILE",
    "TRIALS_FILE",
    "WORKER_QUIET",
    "Axis",
    "SweepPlan",
    "TrialSpec",
    "expand",
    "expand_range",
    "load_sweep",
    "parse_grid",
    "parse_seeds",
    "plan_sweep",
    "plot_sweep_dir",
    "point_id",
    "run_sweep",
    "run_trial",
    "run_trials_lockstep",
    "trial_bytes",
    "worker_threads_env",
]
