"""Lockstep trials (``train_trials``) give each trial exactly what it gets alone, and resume."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time

import numba
import numpy as np
import pytest

from labrl.backend import ReservoirBackend
from labrl.errors import DivergenceError, InputError
from labrl.loop import make_backend, train, train_trials, trial_recipe
from labrl.recipe import load_recipe
from labrl.replay import ReplayBank
from labrl.runs import RunDirectory
from labrl.update_kernel import (
    options,
    sequential_update_2,
    sequential_update_many,
    sequential_update_many_parallel,
)
from sim_backend.elm import adc_output_levels
from tests.conftest import LAB_CONFIGS, ROOT

#: episodes.csv columns that do not depend on timing
COLUMNS = ["episode", "return", "steps", "epsilon", "train_return", "total_steps"]


@pytest.fixture(autouse=True)
def one_numba_thread():
    """The trials' updates on one thread: numba's threads stall when the machine is busy
    (test_batch_kernel_is_bitwise_the_single_kernel checks the threaded kernel itself)."""
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)


def without_timing(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: r[k] for k in COLUMNS} for r in rows]


def train_alone(recipe, seed: int, run_dir: RunDirectory) -> ReservoirBackend:
    """Seed ``seed`` of ``recipe`` trained as a single run, what its lockstep trial must
    equal; returns the (closed) backend, whose state the lockstep trial's should match."""
    r = trial_recipe(recipe, seed)
    with make_backend(r) as backend, contextlib.suppress(DivergenceError):
        train(r, backend, run_dir)
    return backend


def train_group(recipe, seeds, dirs, on_episode=None, resume=False) -> list[dict]:
    """``seeds`` of ``recipe`` in lockstep, trial i in ``dirs[i]``."""
    with make_backend(recipe, trial_seeds=seeds) as backend:
        return train_trials(
            [trial_recipe(recipe, s) for s in seeds], backend, dirs, on_episode, resume
        )


def make_dirs(parent, seeds) -> list[RunDirectory]:
    return [RunDirectory.create(parent, f"s{s}") for s in seeds]


def assert_same_trials(dirs, refs, episodes: int) -> None:
    """Same episodes.csv (but wall_s) and the same final weights."""
    for d, ref in zip(dirs, refs, strict=True):
        assert without_timing(d.read_episodes()) == without_timing(ref.read_episodes()), d.path
        assert len(d.read_episodes()) == episodes
        assert np.array_equal(d.load_checkpoint(episodes)[1], ref.load_checkpoint(episodes)[1])


@pytest.mark.parametrize(
    "update_many",
    [sequential_update_many, sequential_update_many_parallel],
    ids=["serial", "threads"],
)
def test_batch_kernel_is_bitwise_the_single_kernel(update_many):
    rng = np.random.default_rng(0)
    t, m, n = 3, 300, 600
    v = rng.random((t, m, n), dtype=np.float32)
    vn = rng.random((t, m, n), dtype=np.float32)
    act = rng.integers(0, 2, (t, m))
    rew = -(rng.random((t, m)) < 0.1).astype(np.float32)
    term = rew < 0
    idx = rng.integers(0, m, (t, 256))
    w = rng.uniform(-0.1, 0.1, (t, 2, n)).astype(np.float32)
    bank = ReplayBank(t, m, n)
    mems = bank.memories()
    for i, k in np.ndindex(t, m):
        mems[i].add(v[i, k], act[i, k], rew[i, k], vn[i, k], term[i, k])
    many = w.copy()
    update_many(many, bank.arrays(), idx, np.array([0, 2]), 4e-4, 0.995, options(many))
    for i in range(t):
        one = w[i].copy()
        if i != 1:
            sequential_update_2(one, mems[i].trial_arrays(), idx[i], 4e-4, 0.995,
                                np.zeros((2, n), np.float32))  # fmt: skip
        assert np.array_equal(many[i], one), i


#: node levels of the three storages: float32, sim's uint8 ADC codes, awg-osc's uint16 code sums
STORAGES = {
    "float32": None,
    "uint8": adc_output_levels(8),
    "uint16": (np.arange(3571) * 2.0**-12).astype(np.float32),
}


@pytest.mark.parametrize("storage", list(STORAGES))
@pytest.mark.parametrize("n_actions", [2, 3])
def test_touching_the_minibatch_rows_first_moves_no_weight(storage, n_actions):
    """touch=True loads every 64-byte line of the sampled v and v' rows before Eq. (4) (its
    sum proves which rows it read) and leaves every weight bit for bit as without it."""
    rng = np.random.default_rng(1)
    t, m, n = 3, 200, 600
    levels = STORAGES[storage]
    bank = ReplayBank(t, m, n, levels)
    assert bank.nodes.dtype == {"float32": np.float32, "uint8": np.uint8,
                                "uint16": np.uint16}[storage]  # fmt: skip
    mems = bank.memories()

    def vector() -> np.ndarray:
        if levels is None:
            return rng.random(n, dtype=np.float32)
        return levels[rng.integers(0, levels.size, n)]

    for i, _ in np.ndindex(t, m):
        mems[i].add(vector(), int(rng.integers(0, n_actions)), -float(rng.random() < 0.1),
                    vector(), bool(rng.random() < 0.05))  # fmt: skip
    idx = rng.integers(0, m, (t, 256))
    learners = np.array([0, 2])
    w = rng.uniform(-0.1, 0.1, (t, n_actions, n)).astype(np.float32)
    nodes, _, v_index, next_index, *_ = bank.arrays()
    line = 64 // nodes.itemsize
    expected = np.float32(0.0)
    for i in learners:  # the kernel's order of float32 sums: each trial's, then their sum
        trial = np.float32(0.0)
        for k in idx[i]:
            for slot in (v_index[i, k], next_index[i, k]):
                for x in [*nodes[i, slot, ::line], nodes[i, slot, -1]]:
                    trial += np.float32(x)
        expected += trial
    for update_many in (sequential_update_many, sequential_update_many_parallel):
        plain, touched = w.copy(), w.copy()
        assert update_many(plain, bank.arrays(), idx, learners, 4e-4, 0.995,
                           options(plain)) == 0  # fmt: skip
        got = update_many(touched, bank.arrays(), idx, learners, 4e-4, 0.995, options(touched),
                          True)  # fmt: skip
        assert np.array_equal(plain, touched)
        assert not np.array_equal(plain, w)  # Eq. (4) did move them
        if update_many is sequential_update_many:  # the threads add the trials' sums in any order
            assert got == expected
        else:
            assert got == pytest.approx(float(expected), rel=1e-5)


MOUNTAINCAR = ["env.id=MountainCar-v0", "env.kwargs={}", "agent.alpha=1e-5", "run.episodes=12"]


@pytest.mark.parametrize(
    "overrides",
    [
        ["run.episodes=25"],
        ["run.episodes=25", "reservoir.mask_seed=null"],
        ["run.episodes=12", "agent.update=mean", "agent.alpha=1e-2"],
        MOUNTAINCAR,
        [*MOUNTAINCAR, "agent.bootstrap_truncated=false"],
        [
            "run.episodes=12",
            "agent.readout=centered",
            "agent.update=double",
            "agent.nlms=true",
            "agent.alpha=0.05",
            "agent.target_every=7",
        ],
    ],
    ids=[
        "cartpole-2-actions",
        "cartpole-mask-per-seed",
        "cartpole-mean-update",
        "mountaincar-3",
        "mountaincar-time-limit-terminal",
        "cartpole-centred-double-nlms",
    ],
)
def test_train_trials_equals_each_seed_alone(tmp_path, overrides):
    recipe = load_recipe(None, [*overrides, "run.state_interval_s=1e9"])
    seeds = [0, 5, 9]
    last = recipe.run.episodes
    dirs = make_dirs(tmp_path / "lockstep", seeds)
    summaries = train_group(recipe, seeds, dirs)
    assert [s["status"] for s in summaries] == ["completed"] * 3
    assert all(s["lockstep_trials"] == 3 and s["episodes"] == last for s in summaries)
    assert [s["seed"] for s in summaries] == seeds
    alone = make_dirs(tmp_path / "alone", seeds)
    for s, d in zip(seeds, alone, strict=True):
        train_alone(recipe, s, d)
    assert_same_trials(dirs, alone, last)
    # the trials differ from each other (different seeds)
    assert not np.array_equal(dirs[0].load_checkpoint(last)[1], dirs[1].load_checkpoint(last)[1])


def test_a_diverging_trial_stops_alone(tmp_path):
    # at this step size seeds 2 and 5 diverge within 8 episodes, seed 0 does not
    recipe = load_recipe(None, ["run.episodes=8", "agent.alpha=0.007", "agent.batch=32"])
    seeds = [0, 2, 5]
    dirs = make_dirs(tmp_path / "lockstep", seeds)
    summaries = train_group(recipe, seeds, dirs)
    assert [s["status"] for s in summaries] == ["completed", "diverged", "diverged"]
    assert summaries[0]["episodes"] == 8 > summaries[1]["episodes"]
    for s, d in zip(seeds, dirs, strict=True):  # the same episodes as alone, up to divergence
        alone = RunDirectory.create(tmp_path / "alone", f"s{s}")
        train_alone(recipe, s, alone)
        assert without_timing(d.read_episodes()) == without_timing(alone.read_episodes())


@pytest.mark.parametrize("state_interval_s", [0, 1e9], ids=["state-every-episode", "state-rare"])
def test_an_interrupted_group_resumes_each_trial(tmp_path, state_interval_s):
    """Stopped after 14 rows in all (trials at different episodes), then resumed: the same
    episodes as an uninterrupted group and as each seed alone. With a rare state the
    trials re-play from their first episode (the state is saved after it)."""
    recipe = load_recipe(None, ["run.episodes=10", f"run.state_interval_s={state_interval_s}"])
    seeds = [1, 2, 3, 4]
    rows = []

    def stop_after_14(i: int, row: dict) -> None:
        rows.append((i, row["episode"]))
        if len(rows) == 14:
            raise KeyboardInterrupt

    dirs = make_dirs(tmp_path / "resumed", seeds)
    with pytest.raises(KeyboardInterrupt):
        train_group(recipe, seeds, dirs, stop_after_14)
    saved = [d.load_state()["episode"] for d in dirs]
    assert len(set(saved)) > 1 or state_interval_s > 0  # the trials stopped at different points
    assert all(1 <= n < 10 for n in saved)
    summaries = train_group(recipe, seeds, dirs, resume=True)
    assert [s["status"] for s in summaries] == ["completed"] * 4

    whole = make_dirs(tmp_path / "whole", seeds)
    train_group(recipe, seeds, whole)
    assert_same_trials(dirs, whole, 10)
    alone = make_dirs(tmp_path / "alone", seeds)
    for s, d in zip(seeds, alone, strict=True):
        train_alone(recipe, s, d)
    assert_same_trials(dirs, alone, 10)
    # resumed again, every trial has finished: each only reports its summary
    again = train_group(recipe, seeds, dirs, resume=True)
    assert [s["episodes"] for s in again] == [10] * 4
    assert_same_trials(dirs, whole, 10)


def test_an_interrupted_dde_group_resumes_each_trial(tmp_path):
    recipe = load_recipe(
        str(LAB_CONFIGS / "cartpole_dde.yaml"),
        ["run.episodes=6", "run.state_interval_s=0", "agent.batch=32",
         "backend.dde.noise_strength=1e-6", "backend.dde.reset_mode=rest"],
    )  # fmt: skip
    seeds = [0, 1, 2]
    count = []

    def stop_after_8(i: int, row: dict) -> None:
        count.append(i)
        if len(count) == 8:
            raise KeyboardInterrupt

    dirs = make_dirs(tmp_path / "resumed", seeds)
    with pytest.raises(KeyboardInterrupt):
        train_group(recipe, seeds, dirs, stop_after_8)
    train_group(recipe, seeds, dirs, resume=True)
    alone = make_dirs(tmp_path / "alone", seeds)
    for s, d in zip(seeds, alone, strict=True):
        be = train_alone(recipe, s, d)
        # the group's saved state of the trial is that of the run alone
        state, ref = dirs[seeds.index(s)].load_state()["backend"], be.get_state()
        assert state["rng"] == ref["rng"] and state["y"] == ref["y"]
        assert np.array_equal(state["x_history"], ref["x_history"])
    assert_same_trials(dirs, alone, 6)


GROUP_SCRIPT = """
import sys
from pathlib import Path
from labrl.loop import make_backend, train_trials, trial_recipe
from labrl.recipe import load_recipe
from labrl.runs import RunDirectory

recipe = load_recipe(None, ["run.episodes=12", "run.state_interval_s=0"])
seeds = [1, 2, 3, 4]
dirs = [RunDirectory(Path(p)) for p in sys.argv[1:]]
with make_backend(recipe, trial_seeds=seeds) as backend:
    train_trials([trial_recipe(recipe, s) for s in seeds], backend, dirs, resume=True)
"""


def test_a_sigkilled_group_resumes_each_trial(tmp_path):
    seeds = [1, 2, 3, 4]
    dirs = make_dirs(tmp_path / "killed", seeds)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-c", GROUP_SCRIPT, *(str(d.path) for d in dirs)], env=env
    )
    try:
        deadline = time.monotonic() + 120
        while sum(len(d.read_episodes()) for d in dirs) < 16 and proc.poll() is None:
            assert time.monotonic() < deadline, "the group did not progress"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the group ended before it was killed"
    assert all(len(d.read_episodes()) < 12 for d in dirs)
    recipe = load_recipe(None, ["run.episodes=12", "run.state_interval_s=0"])
    train_group(recipe, seeds, dirs, resume=True)
    whole = make_dirs(tmp_path / "whole", seeds)
    train_group(recipe, seeds, whole)
    assert_same_trials(dirs, whole, 12)


def test_a_backend_of_one_trial_refuses_a_group(tmp_path):
    # awg-osc multiplexes up to backend.awg_osc.max_trials trials per round trip
    recipe = load_recipe(
        str(LAB_CONFIGS / "cartpole_awg_osc.yaml"), ["backend.awg_osc.max_trials=1"]
    )
    with pytest.raises(
        InputError, match="2 trials in lockstep exceed backend.awg_osc.max_trials 1"
    ):
        make_backend(recipe, trial_seeds=[0, 1])
    one = make_backend(recipe)  # built, not opened: nothing is sent
    recipes = [trial_recipe(recipe, s) for s in (0, 1)]
    with pytest.raises(InputError, match="built for 1 trials, got 2 recipes"):
        train_trials(recipes, one, make_dirs(tmp_path, [0, 1]))


def test_trials_must_differ_only_in_seed(tmp_path):
    recipe = load_recipe(None, ["run.episodes=2"])
    other = load_recipe(None, ["run.episodes=2", "agent.alpha=1e-3", "run.seed=1"])
    with make_backend(recipe, trial_seeds=[0, 1]) as backend:
        with pytest.raises(InputError, match="only in run.seed"):
            train_trials([recipe, other], backend, make_dirs(tmp_path, [0, 1]))
        with pytest.raises(InputError, match="run directories"):
            train_trials([recipe, trial_recipe(recipe, 1)], backend, make_dirs(tmp_path, [0]))
