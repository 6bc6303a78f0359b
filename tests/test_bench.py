"""``labrl bench``: figure names and shapes (timings are reported, never asserted)."""

from __future__ import annotations

import json
from importlib.metadata import entry_points

import pytest

from labrl.bench import BENCH_GROUP, collect, core_figures, figure, time_per_call
from tests.conftest import run_labrl


def test_figure_summary():
    f = figure([3.0, 1.0, 2.0], "us")
    assert f == {"median": 2.0, "min": 1.0, "max": 3.0, "unit": "us"}
    calls = []
    f = time_per_call(lambda: calls.append(1), calls=5, repeats=2, warmup=1)
    assert len(calls) == 15 and f["unit"] == "us" and f["min"] <= f["median"] <= f["max"]


def test_core_figures_only_without_backend_filter():
    assert core_figures("sim", True) == {}
    f = core_figures(None, True)["agent.update_us"]
    assert f["unit"] == "us" and f["median"] > 0


def test_each_backend_declares_its_benchmark_module():
    declared = {ep.name: ep.value for ep in entry_points(group=BENCH_GROUP)}
    assert declared == {
        "sim": "benchmarks.sim:figures",
        "dde": "benchmarks.dde:figures",
        "awg-osc": "benchmarks.awg_osc:figures",
        "emulator": "benchmarks.emulator:figures",
    }
    for ep in entry_points(group=BENCH_GROUP):  # another backend's figures: none measured
        assert ep.load()("no-such-backend", True) == {}, ep.name
    assert collect("no-such-backend", quick=True) == {}


def test_emulator_step_figure():
    from benchmarks.emulator import figures

    fig = figures("emulator", quick=True)["emulator.step_ms"]
    assert fig["unit"] == "ms" and 0 < fig["min"] <= fig["median"] <= fig["max"]


@pytest.mark.e2e
@pytest.mark.slow
def test_cli_bench_json_sim():
    res = run_labrl("bench", "--backend", "sim", "--quick", "--json")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    for name in (
        "sim.respond_us",
        "sim.decision_us",
        "train.sim.CartPole-v0.steps_per_s",
        "train.sim.MountainCar-v0.steps_per_s",
    ):
        assert set(data[name]) == {"median", "min", "max", "unit"}, name
        assert data[name]["median"] > 0
    assert not any(k.startswith("dde.") for k in data)
