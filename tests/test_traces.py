"""traces/: the trace file format, and `backend.awg_osc.trace_every` against the emulator."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from conftest import LAB_CONFIGS, emulator_addresses, only_run_dir, run_labrl

from labrl.traces import read_trace, trace_path, trace_steps, write_trace

RECIPE = str(LAB_CONFIGS / "cartpole_awg_osc.yaml")
BARKER13 = np.array([1, 1, 1, 1, 1, -1, -1, 1, 1, -1, 1, -1, 1])


def test_write_read_roundtrip_in_step_order(tmp_path: Path):
    for step in (120, 7, 35):
        write_trace(tmp_path, step, {"episode": 2, "record": np.arange(5, dtype=np.float32)})
    assert trace_steps(tmp_path) == [7, 35, 120]
    t = read_trace(trace_path(tmp_path, 35))
    assert int(t["step"]) == 35 and int(t["episode"]) == 2
    assert t["record"].dtype == np.float32 and t["record"].tolist() == [0, 1, 2, 3, 4]
    assert not list((tmp_path / "traces").glob("*.tmp"))


def test_no_traces_folder_is_no_traces(tmp_path: Path):
    assert trace_steps(tmp_path) == []


def test_damaged_trace_is_refused_not_unpickled(tmp_path: Path):
    path = write_trace(tmp_path, 1, {"record": np.zeros(1000)})
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match="not a readable trace"):
        read_trace(path)
    obj = tmp_path / "traces" / "step000000002.npz"
    np.savez(obj, record=np.array([{"a": 1}], dtype=object))  # would need pickle to load
    with pytest.raises(ValueError, match="not a readable trace"):
        read_trace(obj)


def _episodes(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "episodes.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _run(emu, out: Path, *args: str):
    r = run_labrl("run", RECIPE, *emulator_addresses(emu), "--quiet", "--out", str(out), *args)
    assert r.returncode == 0, r.stderr
    return r


def test_trace_every_keeps_every_nth_step_with_its_windows(emu, tmp_path: Path):
    out = tmp_path / "runs"
    _run(emu, out, "--episodes", "2", "--set", "backend.awg_osc.trace_every=5")
    run_dir = only_run_dir(out)
    eps = _episodes(run_dir)
    # respond() runs once per env step and once for each episode's first observation.
    calls = [int(e["steps"]) + 1 for e in eps]
    assert trace_steps(run_dir) == list(range(5, sum(calls) + 1, 5))
    for step in trace_steps(run_dir):
        t = read_trace(trace_path(run_dir, step))
        episode = 1 if step <= calls[0] else 2
        in_episode = step - 1 - (0 if episode == 1 else calls[0])
        assert (int(t["episode"]), int(t["step_in_episode"])) == (episode, in_episode)
        rec, win = t["record"], t["node_windows"]
        assert win.shape == (600, 2) and t["nodes"].shape == (600,) and t["u"].shape == (600,)
        # The windows are the samples the node states were averaged from.
        volts = np.array([rec[a:b].mean() for a, b in win])
        nodes = (volts - float(t["dark_volts"])) / float(t["peak_volts"])
        # on the node grid: within half its step and 2^-9 (drivers.node_grid), and the
        # float32 record's rounding
        step = float(t["node_step"])
        assert 0 < step < 1e-3
        np.testing.assert_allclose(nodes, t["nodes"], atol=step / 2 + 1e-5, rtol=2.0**-9)
        # The preamble window holds the Barker-13 chips: +1 and -1 chips at two levels.
        p0, p1 = (int(x) for x in t["preamble"])
        chips = rec[p0:p1].reshape(13, -1)[:, 4:-4].mean(axis=1)
        plus, minus = chips[BARKER13 > 0], chips[BARKER13 < 0]
        assert plus.min() > minus.max() or plus.max() < minus.min()
        assert win[0, 0] > p1 - 1 and float(t["sample_rate_hz"]) == 50e9


def test_trace_every_default_keeps_none_and_resume_continues_numbering(emu, tmp_path: Path):
    out = tmp_path / "runs"
    _run(emu, out, "--episodes", "1")
    assert not (only_run_dir(out) / "traces").exists()

    out2 = tmp_path / "traced"
    _run(emu, out2, "--episodes", "1", "--set", "backend.awg_osc.trace_every=4")
    run_dir = only_run_dir(out2)
    first = trace_steps(run_dir)
    r = run_labrl(
        "run", "--resume", str(run_dir), "--episodes", "2", *emulator_addresses(emu), "--quiet"
    )
    assert r.returncode == 0, r.stderr
    steps = trace_steps(run_dir)
    calls = [int(e["steps"]) + 1 for e in _episodes(run_dir)]
    assert steps[: len(first)] == first and steps == list(range(4, sum(calls) + 1, 4))
    assert int(read_trace(trace_path(run_dir, steps[-1]))["episode"]) == 2
