"""Bit-for-bit regression: training gives the episodes and weights recorded from cd27353.

tests/data/regression/ holds, per case, episodes.csv without ``wall_s`` and the
final checkpoint's weights, recorded by this file's ``record`` mode from the
code at cd27353 (tests/data/regression/README.md). A single run goes through
``labrl.loop.train``, a group of seeds through the lockstep loop, an ``eval_``
case through ``labrl.loop.evaluate`` (frozen weights).

Record (from a checkout of the reference commit)::

    PYTHONPATH=/path/to/checkout python tests/test_regression.py record tests/data/regression
"""

from __future__ import annotations

import csv
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "regression"
CARTPOLE_DDE = str(ROOT / "lab_configs" / "cartpole_dde.yaml")
MOUNTAINCAR_SIM = str(ROOT / "lab_configs" / "mountaincar_sim.yaml")
MOUNTAINCAR_DDE = str(ROOT / "lab_configs" / "mountaincar_dde.yaml")
NOISY_DDE = ["backend.dde.noise_strength=1e-6", "backend.dde.reset_mode=rest"]

#: case -> (recipe file or None for the default, --set overrides, seeds of a group or None)
CASES: dict[str, tuple[str | None, list[str], list[int] | None]] = {
    "cartpole_sim": (None, ["run.seed=3", "run.episodes=30"], None),
    "cartpole_dde": (CARTPOLE_DDE, ["run.episodes=15"], None),
    "cartpole_dde_noisy_rest": (CARTPOLE_DDE, ["run.episodes=8", *NOISY_DDE], None),
    "mountaincar_sim": (MOUNTAINCAR_SIM, ["run.episodes=10"], None),
    "group_cartpole_sim": (None, ["run.episodes=20"], [0, 1, 2]),
    "group_mountaincar_dde_noisy_rest": (
        MOUNTAINCAR_DDE,
        ["run.episodes=2", "agent.batch=32", *NOISY_DDE],
        [4, 7],
    ),
    # frozen weights (cartpole_sim's final ones), epsilon 0.2: exploration draws too
    "eval_cartpole_sim": (None, ["run.seed=3", "agent.eval_epsilon=0.2"], None),
}
COLUMNS = ["episode", "return", "steps", "epsilon", "train_return", "total_steps"]


@pytest.fixture(autouse=True)
def one_numba_thread():
    """Lockstep updates on one thread (the same bits): numba's threads stall on a busy machine."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)


def _rows(run_dir) -> list[dict[str, str]]:
    return [{k: row[k] for k in COLUMNS} for row in run_dir.read_episodes()]


def run_case(name: str, parent: Path) -> dict[str, tuple[list[dict[str, str]], np.ndarray]]:
    """Train case ``name`` in ``parent``; {trial name: (episodes rows, final weights)}."""
    from labrl import loop
    from labrl.recipe import load_recipe
    from labrl.runs import RunDirectory

    path, overrides, seeds = CASES[name]
    recipe = load_recipe(path, overrides)
    if name.startswith("eval_"):
        rd = RunDirectory.create(parent, name)
        weights = np.load(DATA / name.removeprefix("eval_") / "run" / "weights.npy")
        with loop.make_backend(recipe) as backend:
            loop.evaluate(recipe, backend, weights, rd, episodes=6)
        return {"run": (_rows(rd), weights)}
    if seeds is None:
        rd = RunDirectory.create(parent, name)
        with loop.make_backend(recipe) as backend:
            loop.train(recipe, backend, rd)
        dirs = {"run": rd}
    else:
        dirs = {f"s{s}": RunDirectory.create(parent, f"s{s}") for s in seeds}
        if hasattr(loop, "train_trials"):
            recipes = [loop.trial_recipe(recipe, s) for s in seeds]
            with loop.make_backend(recipe, trial_seeds=seeds) as backend:
                loop.train_trials(recipes, backend, list(dirs.values()))
        else:  # the reference commit's lockstep loop
            from labrl.lockstep import train_many

            train_many(recipe, seeds, list(dirs.values()))
    return {k: (_rows(d), d.load_checkpoint()[1]) for k, d in dirs.items()}


def record(out: Path) -> None:
    """Write every case's episodes.csv (no wall_s) and weights.npy under ``out``."""
    with tempfile.TemporaryDirectory() as tmp:
        for name in CASES:
            for trial, (rows, weights) in run_case(name, Path(tmp) / name).items():
                d = out / name / trial
                d.mkdir(parents=True, exist_ok=True)
                with open(d / "episodes.csv", "w", newline="") as fh:
                    writer = csv.DictWriter(fh, fieldnames=COLUMNS)
                    writer.writeheader()
                    writer.writerows(rows)
                np.save(d / "weights.npy", weights)
                print(name, trial, len(rows), "episodes")


@pytest.mark.parametrize("name", list(CASES))
def test_training_equals_the_recorded_reference(tmp_path, name):
    for trial, (rows, weights) in run_case(name, tmp_path).items():
        ref = DATA / name / trial
        with open(ref / "episodes.csv", newline="") as fh:
            assert rows == list(csv.DictReader(fh)), trial
        expected = np.load(ref / "weights.npy")
        assert weights.dtype == expected.dtype and np.array_equal(weights, expected), trial


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] != "record":
        sys.exit("usage: python tests/test_regression.py record OUT_DIR")
    record(Path(sys.argv[2]))
