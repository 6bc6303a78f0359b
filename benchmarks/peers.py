"""Peer comparison: labrl against Stable-Baselines3 PPO and DQN.

One invocation per task trains every method on every seed, one run at a
time (the machine has 2 cores; runs never overlap), and writes

- ``OUT/peers_<task>.json``           every training episode of every run, the machine and the load
- ``OUT/peers_<task>.md``             the result tables (pasted into docs/benchmarks.md)
- ``OUT/return_vs_wall_<task>.png``   100-episode moving average of training return
                                      against wall-clock seconds (and environment steps)

Usage::

    python -m benchmarks.peers --task CartPole-v0 --seeds 0 1 2 3 4 --out docs/benchmarks/
    python -m benchmarks.peers --task MountainCar-v0 --seeds 0 1 2 3 4 --out docs/benchmarks/
    python -m benchmarks.peers --task CartPole-v0 --quick --out /tmp/peers   # smoke test

The criterion is the same for every method (gymnasium's, as labrl's
``summary.json`` ``solved_at``): the 100-episode moving average of the
*training* episodes' standard score first reaches the task's
``reward_threshold`` (CartPole-v0 195, MountainCar-v0 -110). For each run
the episode, the environment steps consumed by then (all parallel
environments counted) and the wall-clock seconds since training started are
recorded at that moment.

labrl runs through its own CLI (``labrl run RECIPE --seed S --episodes N
--out DIR --quiet``) and is read back from ``episodes.csv``: its wall clock is
the cumulative sum of ``wall_s``, the time inside episodes (per-episode
checkpoint writes between episodes are not counted). A peer runs in a child
process (``python -m benchmarks.peers --worker``); its wall clock starts when
``model.learn()`` starts training (model and environment construction not
counted) and every finished training episode's return and length come from
SB3's ``Monitor`` wrapper, which sits inside any ``VecNormalize`` and so sees
the raw score. A peer stops as soon as it solves (``--full-budget`` runs it to
its budget instead) or at its step budget: 100,000 steps on CartPole-v0, the
zoo's ``n_timesteps`` on MountainCar-v0 (PPO 1,000,000, DQN 120,000), or
``--peer-steps``. The zoo's schedules (PPO's linear learning rate and clip
range, DQN's exploration) keep their absolute length, the zoo's n_timesteps,
whatever the budget: a shorter budget observes the first steps of the zoo's
run, a longer one continues it at the schedules' final values. All children
run with ``--threads`` (default 1) math-library threads:
``torch.set_num_threads`` for the peers and
``OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS`` for both.

torch and stable-baselines3 (``pip install -e ".[bench]"``) are imported only
inside the peer worker, so the rest of this module (criterion, tables,
figure) imports without them.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from labrl.runs import moving_average

WINDOW = 100  # episodes in the moving average of the criterion
REPO = Path(__file__).resolve().parent.parent  # the checkout: lab_configs/ and git revision

# -- tasks ---------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    """One task: its threshold, the labrl recipes and the zoo entry the peers use."""

    env_id: str
    threshold: float
    labrl: dict[str, tuple[str, int]]  # method -> (recipe path relative to the repo, episodes)
    zoo_key: str  # the zoo's hyperparameter entry (CartPole-v1's tuning is used for v0)
    peer_steps: int | None  # a peer's step budget; None: the zoo's n_timesteps


TASKS: dict[str, Task] = {
    "CartPole-v0": Task(
        "CartPole-v0",
        195.0,
        {
            "labrl-sim": ("lab_configs/cartpole_sim.yaml", 300),
            "labrl-dde": ("lab_configs/cartpole_dde.yaml", 300),
            "labrl-sim-best": ("lab_configs/cartpole_sim_best.yaml", 300),
            "labrl-dde-best": ("lab_configs/cartpole_dde_best.yaml", 300),
        },
        "CartPole-v1",
        100_000,
    ),
    "MountainCar-v0": Task(
        "MountainCar-v0",
        -110.0,
        {
            "labrl-sim": ("lab_configs/mountaincar_sim.yaml", 1000),
            "labrl-dde": ("lab_configs/mountaincar_dde.yaml", 1000),
            "labrl-dde-best": ("lab_configs/mountaincar_dde_best.yaml", 1000),
        },
        "MountainCar-v0",
        None,
    ),
}
PEERS = ("ppo", "dqn")

# -- rl-baselines3-zoo's tuned hyperparameters ---------------------------------
# Read from DLR-RM/rl-baselines3-zoo, hyperparams/ppo.yml (commit 208b6fdf3a9a)
# and hyperparams/dqn.yml (commit ce95481b041f). "lin_X" there is a schedule
# falling linearly from X to 0 over training (rl_zoo3's linear_schedule);
# "normalize: true" is VecNormalize(obs and reward) with the algorithm's gamma
# (rl_zoo3 exp_manager); n_envs defaults to 1. "policy: MlpPolicy" for all four.
ZOO: dict[tuple[str, str], dict[str, Any]] = {
    ("ppo", "CartPole-v1"): {
        "n_envs": 8,
        "n_timesteps": 100_000,
        "n_steps": 32,
        "batch_size": 256,
        "gae_lambda": 0.8,
        "gamma": 0.98,
        "n_epochs": 20,
        "ent_coef": 0.0,
        "learning_rate": "lin_0.001",
        "clip_range": "lin_0.2",
    },
    ("ppo", "MountainCar-v0"): {
        "normalize": True,
        "n_envs": 16,
        "n_timesteps": 1_000_000,
        "n_steps": 16,
        "gae_lambda": 0.98,
        "gamma": 0.99,
        "n_epochs": 4,
        "ent_coef": 0.0,
    },
    ("dqn", "CartPole-v1"): {
        "n_timesteps": 50_000,
        "learning_rate": 2.3e-3,
        "batch_size": 64,
        "buffer_size": 100_000,
        "learning_starts": 1000,
        "gamma": 0.99,
        "target_update_interval": 10,
        "train_freq": 256,
        "gradient_steps": 128,
        "exploration_fraction": 0.16,
        "exploration_final_eps": 0.04,
        "policy_kwargs": {"net_arch": [256, 256]},
    },
    ("dqn", "MountainCar-v0"): {
        "n_timesteps": 120_000,
        "learning_rate": 4e-3,
        "batch_size": 128,
        "buffer_size": 10_000,
        "learning_starts": 1000,
        "gamma": 0.98,
        "target_update_interval": 600,
        "train_freq": 16,
        "gradient_steps": 8,
        "exploration_fraction": 0.2,
        "exploration_final_eps": 0.07,
        "policy_kwargs": {"net_arch": [256, 256]},
    },
}

# -- the criterion (shared by every method) ------------------------------------


def solved_index(returns: np.ndarray, threshold: float, window: int = WINDOW) -> int | None:
    """0-based index of the episode at which the moving average first reaches ``threshold``."""
    hit = np.flatnonzero(moving_average(returns, window) >= threshold)
    return int(hit[0]) + window - 1 if hit.size else None


@dataclass
class Curve:
    """The training episodes of one run, in the order they finished.

    Attributes:
        returns: standard score per episode (CartPole: steps balanced; MountainCar: -steps).
        steps_cum: environment steps consumed when the episode finished (all envs).
        wall_cum_s: wall-clock seconds since training started when the episode finished.
    """

    returns: np.ndarray
    steps_cum: np.ndarray
    wall_cum_s: np.ndarray

    def to_solve(self, threshold: float, window: int = WINDOW) -> dict[str, float] | None:
        """Episodes, environment steps and seconds to solve, or None if never solved."""
        k = solved_index(self.returns, threshold, window)
        if k is None:
            return None
        return {
            "episodes": k + 1,
            "steps": int(self.steps_cum[k]),
            "wall_s": float(self.wall_cum_s[k]),
        }

    def totals(self) -> dict[str, float]:
        """Episodes, steps and seconds the run used in all (the bounds of an unsolved run)."""
        n = len(self.returns)
        return {
            "episodes": n,
            "steps": int(self.steps_cum[-1]) if n else 0,
            "wall_s": float(self.wall_cum_s[-1]) if n else 0.0,
        }


@dataclass
class RunResult:
    """One (method, seed) run: its curve, trained parameters and bookkeeping."""

    method: str
    seed: int
    curve: Curve
    params: int
    budget: str
    extra: dict[str, Any] = field(default_factory=dict)
    error: str | None = None

    def to_json(self, threshold: float) -> dict[str, Any]:
        return {
            "method": self.method,
            "seed": self.seed,
            "params": self.params,
            "budget": self.budget,
            "solved": self.curve.to_solve(threshold),
            "totals": self.curve.totals(),
            "returns": self.curve.returns.tolist(),
            "steps_cum": self.curve.steps_cum.tolist(),
            "wall_cum_s": [round(w, 4) for w in self.curve.wall_cum_s.tolist()],
            "extra": self.extra,
            "error": self.error,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RunResult:
        curve = Curve(
            np.array(d["returns"], dtype=np.float64),
            np.array(d["steps_cum"], dtype=np.int64),
            np.array(d["wall_cum_s"], dtype=np.float64),
        )
        return cls(d["method"], d["seed"], curve, d["params"], d["budget"], d["extra"], d["error"])


# -- medians with unsolved runs ------------------------------------------------


@dataclass(frozen=True)
class Stat:
    """A median over seeds; ``lower_bound`` when unsolved runs decide it (true value is larger)."""

    value: float
    lower_bound: bool
    lo: float
    hi: float

    def text(self, digits: int = 0) -> str:
        if math.isnan(self.value):
            return "n/a"
        v = f"{self.value:,.{digits}f}"
        return f"> {v}" if self.lower_bound else v


def median_to_solve(runs: list[RunResult], threshold: float, key: str) -> Stat:
    """Median over seeds of ``key`` to solve; an unsolved run ranks above every solved one.

    If the median falls on unsolved runs, the result is a lower bound: the
    median of the values with each unsolved run's totals (what it used
    without solving) in place of its unknown value to solve.
    """
    good = [r for r in runs if r.error is None]
    if not good:
        return Stat(math.nan, False, math.nan, math.nan)
    solved = [r.curve.to_solve(threshold) for r in good]
    exact = np.array([s[key] if s else np.inf for s in solved], dtype=np.float64)
    bound = np.array(
        [s[key] if s else r.curve.totals()[key] for s, r in zip(solved, good, strict=True)],
        dtype=np.float64,
    )
    finite = exact[np.isfinite(exact)]
    lo = float(finite.min()) if finite.size else math.nan
    hi = float(finite.max()) if finite.size else math.nan
    m = float(np.median(exact))
    if math.isfinite(m):
        return Stat(m, False, lo, hi)
    return Stat(float(np.median(bound)), True, lo, hi)


def ratio_text(num: Stat, den: Stat) -> str:
    """num / den as text: '<' when den is a lower bound, '>' when num is, n/a when both."""
    if math.isnan(num.value) or math.isnan(den.value) or den.value == 0:
        return "n/a"
    if num.lower_bound and den.lower_bound:
        return "n/a"
    r = num.value / den.value
    if den.lower_bound:
        return f"< {r:.2f}"
    if num.lower_bound:
        return f"> {r:.2f}"
    return f"{r:.2f}"


def summarise(
    results: list[RunResult], threshold: float, methods: list[str]
) -> dict[str, dict[str, Any]]:
    """Per method: seeds solved, medians of episodes/steps/seconds to solve, parameters."""
    out: dict[str, dict[str, Any]] = {}
    for m in methods:
        runs = [r for r in results if r.method == m]
        good = [r for r in runs if r.error is None]
        if not runs:
            continue
        thr = [
            r.curve.totals()["steps"] / r.curve.totals()["wall_s"]
            for r in good
            if r.curve.totals()["wall_s"] > 0
        ]
        out[m] = {
            "seeds": len(runs),
            "failed": len(runs) - len(good),
            "solved": sum(1 for r in good if r.curve.to_solve(threshold)),
            "episodes": median_to_solve(runs, threshold, "episodes"),
            "steps": median_to_solve(runs, threshold, "steps"),
            "wall_s": median_to_solve(runs, threshold, "wall_s"),
            "params": good[0].params if good else 0,
            "budget": runs[0].budget,
            "steps_per_s": float(np.median(thr)) if thr else math.nan,
            "best_ma100": [
                float(moving_average(r.curve.returns, WINDOW).max())
                for r in good
                if len(r.curve.returns) >= WINDOW
            ],
        }
    return out


def _range(s: Stat, digits: int) -> str:
    if math.isnan(s.lo):
        return ""
    return f" [{s.lo:,.{digits}f} to {s.hi:,.{digits}f}]"


def markdown_tables(summary: dict[str, dict[str, Any]]) -> str:
    """The result table (median [min to max of solved seeds]) and the labrl / peer ratio table."""
    lines = [
        "| method | solved | episodes to solve | env steps to solve | wall s to solve "
        "| best MA100 | trained params | env steps/s | budget |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m, s in summary.items():
        failed = f" ({s['failed']} failed)" if s["failed"] else ""
        best = s["best_ma100"]
        best_text = f"{np.median(best):.1f} [{min(best):.1f} to {max(best):.1f}]" if best else "n/a"
        lines.append(
            f"| {m} | {s['solved']}/{s['seeds']}{failed} "
            f"| {s['episodes'].text()}{_range(s['episodes'], 0)} "
            f"| {s['steps'].text()}{_range(s['steps'], 0)} "
            f"| {s['wall_s'].text(1)}{_range(s['wall_s'], 1)} "
            f"| {best_text} | {s['params']:,} | {s['steps_per_s']:,.0f} | {s['budget']} |"
        )
    mine = [m for m in summary if m.startswith("labrl")]
    peers = [m for m in summary if not m.startswith("labrl")]
    if mine and peers:
        lines += [
            "",
            "| labrl / peer | episodes | env steps | wall s | trained params |",
            "|---|---|---|---|---|",
        ]
        for a in mine:
            for b in peers:
                sa, sb = summary[a], summary[b]
                p = f"{sa['params'] / sb['params']:.3f}" if sb["params"] else "n/a"
                lines.append(
                    f"| {a} / {b} | {ratio_text(sa['episodes'], sb['episodes'])} "
                    f"| {ratio_text(sa['steps'], sb['steps'])} "
                    f"| {ratio_text(sa['wall_s'], sb['wall_s'])} | {p} |"
                )
    return "\n".join(lines) + "\n"


# -- figure --------------------------------------------------------------------


def plot(results: list[RunResult], task: Task, path: Path, title_note: str = "") -> None:
    """Moving average of training return against wall-clock seconds and env steps."""
    import matplotlib
    import matplotlib.ticker
    from matplotlib.figure import Figure

    methods = list(dict.fromkeys(r.method for r in results))
    cycle = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    colours = dict(zip(methods, cycle, strict=False))
    fig = Figure(figsize=(12, 4.5))
    axes = fig.subplots(1, 2, sharey=True)
    labelled: set[str] = set()
    for r in results:
        if r.error is not None or len(r.curve.returns) < WINDOW:
            continue
        ma = moving_average(r.curve.returns, WINDOW)
        x_wall = r.curve.wall_cum_s[WINDOW - 1 :]
        x_steps = r.curve.steps_cum[WINDOW - 1 :]
        label = None if r.method in labelled else r.method
        labelled.add(r.method)
        for ax, x in ((axes[0], x_wall), (axes[1], x_steps)):
            ax.plot(x, ma, color=colours[r.method], lw=0.9, alpha=0.8, label=label)
        k = solved_index(r.curve.returns, task.threshold)
        if k is not None:
            axes[0].plot(r.curve.wall_cum_s[k], ma[k - WINDOW + 1], "o", color=colours[r.method])
            axes[1].plot(r.curve.steps_cum[k], ma[k - WINDOW + 1], "o", color=colours[r.method])
    for ax, xl in ((axes[0], "wall-clock seconds since training started"), (axes[1], "env steps")):
        ax.axhline(task.threshold, color="k", ls="--", lw=0.8)
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(xl)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"training return, {WINDOW}-episode moving average")
    if labelled:
        axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(
        f"{task.env_id}: one thin line per seed, dot = solved (threshold {task.threshold:g})"
        + (f"\n{title_note}" if title_note else ""),
        fontsize=10,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


# -- running labrl -------------------------------------------------------------


def child_env(threads: int) -> dict[str, str]:
    """Environment of a child process: ``threads`` math-library threads."""
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env[k] = str(threads)
    env["PYTHONWARNINGS"] = "ignore"
    return env


def read_labrl_run(run_dir: Path) -> tuple[Curve, int, dict[str, Any]]:
    """Curve, trained parameters (n_actions x nodes) and summary.json of a labrl run directory."""
    import yaml

    with open(run_dir / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    curve = Curve(
        np.array([float(r["return"]) for r in rows]),
        np.array([int(r["total_steps"]) for r in rows]),
        np.cumsum([float(r["wall_s"]) for r in rows]),
    )
    recipe = yaml.safe_load((run_dir / "recipe.yaml").read_text())
    summary = json.loads((run_dir / "summary.json").read_text())
    return curve, n_actions(recipe["env"]["id"]) * int(recipe["reservoir"]["nodes"]), summary


def n_actions(env_id: str) -> int:
    import gymnasium as gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(env_id)
    n = int(env.action_space.n)
    env.close()
    return n


def labrl_command() -> list[str]:
    """labrl's CLI on this interpreter (not whichever ``labrl`` is first on PATH: that may be
    another checkout's)."""
    return [sys.executable, "-c", "from labrl.cli import main; main()"]


def labrl_available(recipe: Path) -> str | None:
    """None if ``labrl validate RECIPE`` accepts the recipe, else its error."""
    p = subprocess.run(
        [*labrl_command(), "validate", str(recipe)], capture_output=True, text=True, timeout=120
    )
    return None if p.returncode == 0 else (p.stderr or p.stdout).strip()[-500:]


def run_labrl(
    method: str, recipe: Path, seed: int, episodes: int, work: Path, threads: int, task: Task
) -> RunResult:
    out = work / f"{method}-s{seed}"
    run_args = ["run", str(recipe), "--seed", str(seed)]
    run_args += ["--episodes", str(episodes), "--out", str(out), "--quiet"]
    cmd = [*labrl_command(), *run_args]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=child_env(threads))
    process_s = time.perf_counter() - t0
    budget = f"{episodes} episodes"
    dirs = sorted(out.glob("*/episodes.csv"))
    if p.returncode != 0 or not dirs:
        err = f"exit {p.returncode}: {(p.stderr or p.stdout).strip()[-800:]}"
        return RunResult(method, seed, empty_curve(), 0, budget, {"cmd": run_args}, err)
    curve, params, summary = read_labrl_run(dirs[-1].parent)
    k = solved_index(curve.returns, task.threshold)
    extra = {
        "cmd": " ".join(["labrl", *run_args]),
        "process_s": round(process_s, 2),
        "summary_solved_at": summary.get("solved_at"),
        # the criterion here and labrl's own solved_at must agree
        "criterion_agrees": summary.get("solved_at") == (None if k is None else k + 1),
    }
    return RunResult(method, seed, curve, params, budget, extra)


def empty_curve() -> Curve:
    return Curve(np.empty(0), np.empty(0, dtype=np.int64), np.empty(0))


# -- running a peer (child process; needs torch and stable-baselines3) ---------


def zoo_hyperparams(algo: str, task: Task) -> dict[str, Any]:
    """The zoo's entry for (algo, task), a copy."""
    return json.loads(json.dumps(ZOO[(algo, task.zoo_key)]))


class LinearSchedule:
    """rl_zoo3's ``lin_X`` over the zoo's ``n_timesteps``, whatever the budget of ``learn()``.

    The zoo's value is X * progress_remaining, falling from X to 0 over
    n_timesteps. SB3 computes progress_remaining over the budget passed to
    ``learn()``; ``scale`` = budget / n_timesteps maps it back, so a capped
    run is the first ``budget`` steps of the zoo's run, not a compressed one.
    """

    def __init__(self, initial: float, scale: float = 1.0):
        self.initial = initial
        self.scale = scale

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * max(0.0, 1.0 - (1.0 - progress_remaining) * self.scale)


def peer_worker(algo: str, task: Task, seed: int, steps: int | None, full_budget: bool) -> dict:
    """Train one SB3 peer with the zoo's settings; return its curve as a JSON-able dict."""
    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from stable_baselines3 import DQN, PPO
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import VecNormalize

    threads = int(os.environ.get("OMP_NUM_THREADS", "1"))
    torch.set_num_threads(threads)
    torch.set_num_interop_threads(1)
    hp = zoo_hyperparams(algo, task)
    n_envs = hp.pop("n_envs", 1)
    total = int(hp.pop("n_timesteps"))
    budget = steps or task.peer_steps or total
    normalize = hp.pop("normalize", False)
    # Schedules follow the zoo's n_timesteps in absolute steps (see LinearSchedule).
    for key in ("learning_rate", "clip_range"):
        if isinstance(hp.get(key), str) and hp[key].startswith("lin_"):
            hp[key] = LinearSchedule(float(hp[key][4:]), budget / total)
    if "exploration_fraction" in hp:
        hp["exploration_fraction"] *= total / budget

    class Recorder(BaseCallback):
        """Each finished training episode (Monitor's info['episode']): score, steps, seconds."""

        def __init__(self) -> None:
            super().__init__()
            self.returns: list[float] = []
            self.steps_cum: list[int] = []
            self.wall: list[float] = []
            self.window_sum = 0.0
            self.solved = False

        def _on_training_start(self) -> None:
            self.t0 = time.perf_counter()

        def _on_step(self) -> bool:
            now = time.perf_counter() - self.t0
            for info in self.locals["infos"]:
                ep = info.get("episode")
                if ep is None:
                    continue
                r = float(ep["r"])
                self.returns.append(r)
                self.steps_cum.append(int(self.num_timesteps))
                self.wall.append(now)
                self.window_sum += r
                if len(self.returns) > WINDOW:
                    self.window_sum -= self.returns[-WINDOW - 1]
                if len(self.returns) >= WINDOW and self.window_sum / WINDOW >= task.threshold:
                    self.solved = True
            return full_budget or not self.solved

    t_setup = time.perf_counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*is out of date.*")
        env = make_vec_env(task.env_id, n_envs=n_envs, seed=seed)
    if normalize:
        env = VecNormalize(env, gamma=hp["gamma"])
    cls = {"ppo": PPO, "dqn": DQN}[algo]
    model = cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **hp)
    setup_s = time.perf_counter() - t_setup
    if algo == "dqn":
        # the online Q-network is trained; the target network is a copy of it
        params = sum(p.numel() for p in model.q_net.parameters())
    else:
        params = sum(p.numel() for p in model.policy.parameters() if p.requires_grad)
    rec = Recorder()
    model.learn(total_timesteps=budget, callback=rec)
    env.close()
    return {
        "returns": rec.returns,
        "steps_cum": rec.steps_cum,
        "wall_cum_s": rec.wall,
        "params": int(params),
        "budget": f"{budget:,} steps",
        "extra": {
            "setup_s": round(setup_s, 3),
            "torch_threads": torch.get_num_threads(),
            "n_envs": n_envs,
            "normalize": bool(normalize),
            "stopped_at_steps": int(model.num_timesteps),
            "zoo_n_timesteps": total,
            "hyperparams": ZOO[(algo, task.zoo_key)],
        },
    }


def run_peer(
    algo: str,
    task: Task,
    seed: int,
    steps: int | None,
    full_budget: bool,
    work: Path,
    threads: int,
) -> RunResult:
    result = work / f"{algo}-s{seed}.json"
    cmd = [sys.executable, "-m", "benchmarks.peers", "--worker", algo]
    cmd += ["--task", task.env_id, "--seeds", str(seed), "--result", str(result)]
    if steps:
        cmd += ["--peer-steps", str(steps)]
    if full_budget:
        cmd.append("--full-budget")
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=child_env(threads))
    process_s = time.perf_counter() - t0
    if p.returncode != 0 or not result.exists():
        err = f"exit {p.returncode}: {(p.stderr or p.stdout).strip()[-800:]}"
        return RunResult(algo, seed, empty_curve(), 0, "", {}, err)
    d = json.loads(result.read_text())
    curve = Curve(
        np.array(d["returns"], dtype=np.float64),
        np.array(d["steps_cum"], dtype=np.int64),
        np.array(d["wall_cum_s"], dtype=np.float64),
    )
    d["extra"]["process_s"] = round(process_s, 2)
    return RunResult(algo, seed, curve, d["params"], d["budget"], d["extra"])


# -- the machine ---------------------------------------------------------------


def loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().strip()
    except OSError:
        return "n/a"


def machine() -> dict[str, Any]:
    from importlib import metadata

    cpu = platform.processor()
    with open("/proc/cpuinfo") if Path("/proc/cpuinfo").exists() else open(os.devnull) as f:
        for line in f:
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    versions = {}
    for pkg in ("labrl", "numpy", "numba", "gymnasium", "torch", "stable-baselines3"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    rev = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "versions": versions,
        "git": rev or None,
    }


# -- outputs -------------------------------------------------------------------


def write_outputs(doc: dict[str, Any], out: Path, suffix: str = "") -> str:
    """Write peers_<task>.json/.md and the figure from a run document; return the tables."""
    task = TASKS[doc["task"]]
    results = [RunResult.from_json(d) for d in doc["runs"]]
    methods = doc.get("methods") or list(dict.fromkeys(r.method for r in results))
    summary = summarise(results, task.threshold, methods)
    doc["summary"] = {
        m: {k: (v.__dict__ if isinstance(v, Stat) else v) for k, v in s.items()}
        for m, s in summary.items()
    }
    tables = markdown_tables(summary)
    started = dt.datetime.fromisoformat(doc["started_utc"])
    finished = dt.datetime.fromisoformat(doc["finished_utc"])
    load_start, load_end = doc["loadavg_start"], doc["loadavg_end"]
    header = (
        f"Task {task.env_id}, seeds {' '.join(map(str, doc['seeds']))}, "
        f"started {started:%Y-%m-%d %H:%M} UTC, finished {finished:%H:%M} UTC; "
        f"/proc/loadavg at start `{load_start}`, at end `{load_end}`; "
        f"{doc['threads']} math thread(s) per run, one run at a time.\n"
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / f"peers_{task.env_id}{suffix}.md").write_text(
        f"Command: `{doc['command']}`\n\n{header}\n{tables}"
        + "".join(f"\nSkipped {m}: {why}\n" for m, why in doc["skipped"].items())
    )
    (out / f"peers_{task.env_id}{suffix}.json").write_text(json.dumps(doc, separators=(",", ":")))
    plot(
        results,
        task,
        out / f"return_vs_wall_{task.env_id}{suffix}.png",
        f"{started:%Y-%m-%d %H:%M} UTC, loadavg {load_start.split()[0]} -> "
        f"{load_end.split()[0]} (2 cores)",
    )
    return header + "\n" + tables


# -- main ----------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.peers", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--task", choices=sorted(TASKS), default=None, help="required unless --render")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="default 0 1 2 3 4")
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks"))
    p.add_argument(
        "--methods",
        nargs="+",
        choices=sorted({m for t in TASKS.values() for m in t.labrl} | set(PEERS)),
        default=None,
        help="a subset of the methods (default: all the task's; labrl-*-best: the "
        "lab_configs/*_best.yaml recipes)",
    )
    p.add_argument("--episodes", type=int, default=None, help="labrl episodes (default: task's)")
    p.add_argument(
        "--peer-steps",
        type=int,
        default=None,
        help="a peer's step budget (default: CartPole 100,000; MountainCar the zoo's n_timesteps)",
    )
    p.add_argument(
        "--full-budget", action="store_true", help="peers run to their budget, not to solve"
    )
    p.add_argument("--threads", type=int, default=1, help="math threads per child process")
    p.add_argument("--keep-runs", type=Path, default=None, help="keep labrl run dirs here")
    p.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: seed 0, 110 (CartPole) / 5 (MountainCar) labrl episodes, "
        "4,096 peer steps; files get a _quick suffix",
    )
    p.add_argument(
        "--render",
        type=Path,
        default=None,
        help="rewrite the tables and figure of a peers_<task>.json (beside it) without running",
    )
    p.add_argument("--worker", choices=PEERS, default=None, help=argparse.SUPPRESS)
    p.add_argument("--result", type=Path, default=None, help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.render:
        doc = json.loads(args.render.read_text())
        name = args.render.stem.removeprefix(f"peers_{doc['task']}")
        print(write_outputs(doc, args.render.parent, name))
        return 0
    if args.task is None:
        raise SystemExit("benchmarks.peers: --task is required (or --render FILE)")
    task = TASKS[args.task]
    if args.worker:
        d = peer_worker(args.worker, task, args.seeds[0], args.peer_steps, args.full_budget)
        args.result.write_text(json.dumps(d))
        return 0

    seeds = args.seeds or ([0] if args.quick else [0, 1, 2, 3, 4])
    if args.quick:
        args.episodes = args.episodes or (110 if task.env_id.startswith("CartPole") else 5)
        args.peer_steps = args.peer_steps or 4096
    methods = args.methods or [*task.labrl, *PEERS]
    unknown = [m for m in methods if m not in task.labrl and m not in PEERS]
    if unknown:
        print(f"--methods: {', '.join(unknown)} not offered for {task.env_id}", file=sys.stderr)
        return 2
    suffix = "_quick" if args.quick else ""
    args.out.mkdir(parents=True, exist_ok=True)
    command = "python -m benchmarks.peers " + " ".join(sys.argv[1:] if argv is None else argv)

    skipped: dict[str, str] = {}
    for m in [m for m in methods if m in task.labrl]:
        why = labrl_available(REPO / task.labrl[m][0])
        if why:
            skipped[m] = why
            print(f"skip {m}: labrl validate failed: {why}", file=sys.stderr)
    if any(m in PEERS for m in methods):
        try:
            import stable_baselines3  # noqa: F401
            import torch  # noqa: F401
        except ImportError as exc:
            for m in PEERS:
                skipped[m] = f"not installed: {exc} (pip install -e '.[bench]')"
            print(f"skip peers: {exc}", file=sys.stderr)
    methods = [m for m in methods if m not in skipped]

    started = dt.datetime.now(dt.timezone.utc)
    load_start = loadavg()
    print(f"{started:%Y-%m-%d %H:%M:%S} UTC  loadavg {load_start}", file=sys.stderr)
    results: list[RunResult] = []
    work_ctx = tempfile.TemporaryDirectory(prefix="labrl-peers-")
    work = args.keep_runs or Path(work_ctx.name)
    work.mkdir(parents=True, exist_ok=True)
    try:
        # seed-major order: a change in the machine's load hits every method alike
        for seed in seeds:
            for m in methods:
                la = loadavg()
                if m in task.labrl:
                    recipe, episodes = task.labrl[m]
                    r = run_labrl(
                        m, REPO / recipe, seed, args.episodes or episodes, work, args.threads, task
                    )
                else:
                    r = run_peer(
                        m, task, seed, args.peer_steps, args.full_budget, work, args.threads
                    )
                r.extra["loadavg_before"] = la
                results.append(r)
                s = r.curve.to_solve(task.threshold)
                t = r.curve.totals()
                print(
                    f"{m:10s} seed {seed}: "
                    + (f"ERROR {r.error}" if r.error else "")
                    + (
                        f"solved at episode {s['episodes']}, {s['steps']} steps, "
                        f"{s['wall_s']:.1f} s"
                        if s
                        else f"not solved in {t['episodes']} episodes, {t['steps']} steps, "
                        f"{t['wall_s']:.1f} s"
                    ),
                    file=sys.stderr,
                    flush=True,
                )
    finally:
        work_ctx.cleanup()
    finished = dt.datetime.now(dt.timezone.utc)
    load_end = loadavg()

    doc = {
        "command": command,
        "task": task.env_id,
        "threshold": task.threshold,
        "window": WINDOW,
        "seeds": seeds,
        "methods": methods,
        "started_utc": started.isoformat(timespec="seconds"),
        "finished_utc": finished.isoformat(timespec="seconds"),
        "loadavg_start": load_start,
        "loadavg_end": load_end,
        "threads": args.threads,
        "machine": machine(),
        "skipped": skipped,
        "runs": [r.to_json(task.threshold) for r in results],
    }
    print(write_outputs(doc, args.out, suffix))
    return 1 if any(r.error for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
