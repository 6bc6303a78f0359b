"""awg-osc's node states as the scope gave them: code sums on a grid exact in float32.

The replay memory of an awg-osc run stores each node state as a uint16 code
(the sum of the node's scope codes) and decodes it with one multiply-add;
the grid makes that exact, so a run stores codes and learns exactly as it
does with float32 rows. Against the emulator over loopback TCP.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from drivers.node_grid import MIN_STEP_BITS, node_grid
from labrl.cli import app
from labrl.replay import affine_levels
from labrl.runs import RunDirectory
from sim_backend.emulator import EmulatorConfig, running_emulator
from tests.conftest import LAB_CONFIGS, emulator_addresses, only_run_dir

RECIPE = LAB_CONFIGS / "cartpole_awg_osc.yaml"


@pytest.mark.parametrize("count", [1, 7, 16, 40, 100])
@pytest.mark.parametrize(
    ("yoff", "yzero", "dark_volts", "peak_volts"),
    [(0.0, 0.25, 0.0, 0.5), (-20.0, 0.0, 0.013, 0.41), (7.5, 1.0, -0.02, 1.7)],
)
def test_grid_levels_decode_exactly_and_stay_near_the_calibrated_map(
    count, yoff, yzero, dark_volts, peak_volts
):
    ymult = 1.3 * peak_volts / 250  # 8-bit codes over about 1.3 x the cos^2 range
    grid = node_grid(count, 1, True, ymult, yoff, yzero, dark_volts, peak_volts)
    assert grid is not None and grid.levels == count * 255 + 1
    levels = grid.node_levels()
    assert affine_levels(levels) is not None  # one multiply-add, fused or not, gives them
    rng = np.random.default_rng(count)
    samples = rng.integers(-128, 128, (600, count))
    mean_volts = ((samples - yoff) * ymult + yzero).mean(axis=1)
    values = grid.values(mean_volts)
    q = samples.sum(axis=1) + 128 * count
    assert np.array_equal(values.view(np.int32), levels[q].view(np.int32))
    calibrated = (mean_volts - dark_volts) / peak_volts
    gain = ymult / (count * peak_volts)
    bound = grid.step / 2 + q * gain * 2.0 ** -(MIN_STEP_BITS + 1) + 1e-7
    assert np.all(np.abs(values - calibrated) <= bound)


def test_no_grid_for_two_byte_codes_or_a_broken_scaling():
    assert node_grid(16, 2, True, 1e-5, 0.0, 0.0, 0.0, 0.5) is None  # 16 x 65535 codes
    assert node_grid(16, 1, True, 0.0, 0.0, 0.0, 0.0, 0.5) is None
    assert node_grid(16, 1, True, 1e-3, 0.0, 0.0, 0.0, -0.5) is None


def _run(tmp_path: Path, storage: str) -> Path:
    """Six episodes of Fig. 3b on awg-osc against a fresh seed-0 emulator."""
    out = tmp_path / storage
    with running_emulator(EmulatorConfig(seed=0)) as emu:
        result = CliRunner().invoke(app, [
            "run", str(RECIPE), "--episodes", "6", "--quiet", "--out", str(out),
            *emulator_addresses(emu),
            "--set", f"agent.replay_storage={storage}", "--set", "agent.learn_start=30",
            "--set", "agent.batch=16", "--set", "run.state_interval_s=0",
        ])  # fmt: skip
    assert result.exit_code == 0, result.output
    return only_run_dir(out)


def _episodes(run_dir: Path) -> list[tuple[str, str]]:
    with open(run_dir / "episodes.csv", newline="") as f:
        return [(r["steps"], r["total_steps"]) for r in csv.DictReader(f)]


def test_a_run_stores_uint16_codes_and_learns_as_with_float32(tmp_path):
    codes, floats = _run(tmp_path, "auto"), _run(tmp_path, "float32")
    memory = RunDirectory(codes).load_state()["memory"]
    assert memory["levels"] is not None and memory["chain_nodes"].dtype == np.uint16
    levels = np.asarray(memory["levels"], np.float32)
    assert affine_levels(levels) is not None
    float_memory = RunDirectory(floats).load_state()["memory"]
    assert float_memory["levels"] is None and float_memory["chain_nodes"].dtype == np.float32
    decoded = levels[memory["chain_nodes"]]
    assert np.array_equal(decoded, float_memory["chain_nodes"])  # the same node states
    assert _episodes(codes) == _episodes(floats)
    weights = [np.asarray(RunDirectory(d).load_state()["weights"]) for d in (codes, floats)]
    assert np.array_equal(weights[0], weights[1])
