"""The resumable state without pickle: round trips, refusals, atomic replacement under SIGKILL,
and crafted files (an old pickle state, a pickled npz entry) that must never run code."""

from __future__ import annotations

import io
import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from labrl import state_file
from labrl.errors import InputError
from labrl.runs import RunDirectory
from tests.conftest import run_labrl


def round_trip(state):
    buf = io.BytesIO()
    state_file.write(buf, state)
    buf.seek(0)
    return state_file.read(buf)


def test_every_supported_type_comes_back_equal_with_its_type():
    rng = np.random.default_rng(7)
    rng.random(3)
    state = {
        "episode": 12,
        "agent_rng": rng.bit_generator.state,  # 128-bit ints
        "weights": np.arange(12, dtype=np.float32).reshape(3, 4),
        "memory": {"v": np.zeros((0, 5), np.float32), "terminated": np.array([True, False])},
        "floats": [0.1, -0.0, math.inf, -math.inf, 1e300],
        "nan": math.nan,
        "tuple": (1, ("a", None), [True]),
        "scalars": [np.float32(1.5), np.int64(-3), np.bool_(True)],
        "huge": 7**3000,  # past the 4300-digit str conversion limit
        "$odd": {"$array": "a0"},  # keys that look like the format's tags
        "text": "ünïcode [sweep]",
        "none": None,
    }
    got = round_trip(state)
    assert got.keys() == state.keys()
    assert got["agent_rng"] == state["agent_rng"]
    r2 = np.random.default_rng()
    r2.bit_generator.state = got["agent_rng"]
    assert r2.random() == rng.random()
    assert got["weights"].dtype == np.float32 and np.array_equal(got["weights"], state["weights"])
    assert got["memory"]["v"].shape == (0, 5) and got["memory"]["terminated"].dtype == np.bool_
    assert got["floats"][:2] == [0.1, -0.0] and math.copysign(1, got["floats"][1]) == -1
    assert got["floats"][2:] == [math.inf, -math.inf, 1e300] and math.isnan(got["nan"])
    assert got["tuple"] == (1, ("a", None), [True]) and isinstance(got["tuple"][1], tuple)
    assert [type(x) for x in got["scalars"]] == [np.float32, np.int64, np.bool_]
    assert got["huge"] == 7**3000
    assert got["$odd"] == {"$array": "a0"}
    assert got["text"] == "ünïcode [sweep]" and got["none"] is None
    assert type(got["episode"]) is int


def test_a_real_backend_state_round_trips(tmp_path):
    from labrl.loop import make_backend
    from labrl.recipe import load_recipe

    for kind in ("sim", "dde"):
        rec = load_recipe(None, [f"backend.kind={kind}"])
        u = np.linspace(-1, 1, rec.reservoir.nodes)
        with make_backend(rec) as be:
            be.respond(u)
            d = RunDirectory.create(tmp_path, kind)
            d.save_state({"backend": be.get_state()})
            expected = [be.respond(u * k) for k in (0.5, -1.0)]
        with make_backend(rec) as again:
            again.set_state(d.load_state()["backend"])
            got = [again.respond(u * k) for k in (0.5, -1.0)]
        assert all(np.array_equal(g, e) for g, e in zip(got, expected, strict=True)), kind


@pytest.mark.parametrize(
    "bad, where",
    [
        ({"x": np.array([object()], dtype=object)}, "state['x']"),
        ({"x": [1, {"y": object()}]}, "state['x'][1]['y']"),
        ({1: "int key"}, "state: dict key 1"),
        ({"x": {1, 2}}, "a set cannot be stored"),
    ],
)
def test_unsupported_values_are_refused_at_save_and_the_old_state_stays(tmp_path, bad, where):
    d = RunDirectory.create(tmp_path, "x")
    d.save_state({"episode": 1, "w": np.ones(3)})
    with pytest.raises(state_file.StateFormatError) as refused:
        d.save_state(bad)
    assert where in str(refused.value)
    assert d.load_state()["episode"] == 1
    assert sorted(p.name for p in (d.path / "state").iterdir()) == ["latest.npz"]


def test_damaged_or_foreign_state_files_are_input_errors(tmp_path):
    d = RunDirectory.create(tmp_path, "x")
    d.save_state({"episode": 3, "w": np.ones(4)})
    good = d.state_path.read_bytes()
    cases = {
        "truncated": good[: len(good) // 2],
        "empty": b"",
        "text": b"episode: 3\n",
    }
    buf = io.BytesIO()
    np.save(buf, np.ones(3))
    cases["npy"] = buf.getvalue()
    buf = io.BytesIO()
    np.savez(buf, a0=np.ones(2))
    cases["npz without tree"] = buf.getvalue()
    buf = io.BytesIO()
    np.savez(buf, __tree__=np.frombuffer(b'{"format": "other"}', np.uint8))
    cases["other format"] = buf.getvalue()
    buf = io.BytesIO()
    tree = b'{"format":"labrl-state","version":1,"tree":{"w":{"$array":"a9"}}}'
    np.savez(buf, __tree__=np.frombuffer(tree, np.uint8))
    cases["dangling array"] = buf.getvalue()
    for name, data in cases.items():
        d.state_path.write_bytes(data)
        with pytest.raises(InputError, match=r"latest\.npz: "):
            d.load_state()
        assert name


class MakesAFile:
    """Unpickling this object creates ``path``: the code a crafted file would run."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def raw_pickle_creating(marker: Path) -> bytes:
    """A protocol-0 pickle whose loading calls open(marker, "w") (written by hand)."""
    return b"cbuiltins\nopen\n(V" + str(marker).encode() + b"\nVw\ntR."


def control_load_with_pickle(path: Path) -> None:
    """Open ``path`` as an unsafe reader would (numpy with allow_pickle=True), in a child."""
    code = (
        "import sys, numpy as np\n"
        "z = np.load(sys.argv[1], allow_pickle=True)\n"
        "[z[k] for k in z.files] if hasattr(z, 'files') else None\n"
    )
    subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, timeout=60)


def test_a_pickled_entry_inside_the_npz_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    d = RunDirectory.create(tmp_path, "x")
    tree = b'{"format":"labrl-state","version":1,"tree":{"episode":1,"w":{"$array":"a0"}}}'
    evil = np.empty(1, dtype=object)
    evil[0] = MakesAFile(marker)
    with open(d.state_path, "wb") as fh:
        np.savez(fh, allow_pickle=True, __tree__=np.frombuffer(tree, np.uint8), a0=evil)
    with pytest.raises(InputError, match="latest.npz"):
        d.load_state()
    assert not marker.exists()
    control_load_with_pickle(d.state_path)
    assert marker.exists()  # the file is live: only allow_pickle=False kept it shut


def make_run(out: Path, episodes: int = 2) -> Path:
    res = run_labrl(
        "run", "--episodes", str(episodes), "--quiet", "--out", str(out), "--set",
        "backend.sim.noise_std=0", "--set", "run.state_interval_s=0",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    (d,) = out.iterdir()
    return d


def test_an_old_pickle_state_is_refused_and_never_opened(tmp_path):
    d = make_run(tmp_path / "runs")
    marker = tmp_path / "pwned"
    pkl = d / "state" / "latest.pkl"
    pkl.write_bytes(raw_pickle_creating(marker))
    control = tmp_path / "control.pkl"
    control.write_bytes(raw_pickle_creating(tmp_path / "control-made"))
    control_load_with_pickle(control)
    assert (tmp_path / "control-made").exists()  # the payload is live

    # more episodes to run, and nothing to resume: refused the same way, code never runs
    for extra in (["--episodes", "5"], ["--episodes", "2"], []):
        res = run_labrl("run", "--resume", str(d), "--quiet", *extra)
        assert res.returncode == 2, res.stderr
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
        assert "latest.pkl" in lines[0] and "older labrl" in lines[0]
        assert "finish the run with the labrl version that wrote it" in lines[0]
        assert not marker.exists()
    # the same payload as latest.npz: not an archive, refused without unpickling
    pkl.unlink()
    d.joinpath("state", "latest.npz").write_bytes(raw_pickle_creating(marker))
    res = run_labrl("run", "--resume", str(d), "--quiet", "--episodes", "4")
    assert res.returncode == 2 and "latest.npz" in res.stderr and not marker.exists()


WRITER = """
import sys, numpy as np
from labrl.runs import RunDirectory
d = RunDirectory(sys.argv[1])
n = d.load_state()["n"]
print("go", flush=True)
while True:
    n += 1
    rng = np.random.default_rng(n)
    d.save_state({"n": n, "w": np.full(300_000, n, dtype=np.int64), "rng": rng.bit_generator.state})
"""


def test_sigkill_at_any_moment_leaves_the_old_or_the_new_state(tmp_path):
    d = RunDirectory.create(tmp_path, "x")
    d.save_state({"n": 0, "w": np.zeros(300_000, np.int64), "rng": None})
    random.seed(0)
    seen, mid_write = [], 0
    # at least 12 kills, more on a slow or loaded machine until many landed inside a
    # write and saves happened between them (what the test is for); at most 60
    while len(seen) < 12 or (mid_write < 3 or seen[-1] <= 12) and len(seen) < 60:
        proc = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(d.path)], stdout=subprocess.PIPE, text=True
        )
        assert proc.stdout.readline().strip() == "go"
        time.sleep(random.uniform(0.0, 0.25))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        mid_write += d.state_path.with_name("latest.npz.tmp").exists()
        state = d.load_state()
        n = state["n"]
        assert np.all(state["w"] == n)
        if n:
            assert state["rng"] == np.random.default_rng(n).bit_generator.state
        seen.append(n)
    assert seen == sorted(seen) and seen[-1] > 12  # saves happened between the kills
    assert mid_write >= 3, mid_write  # and many kills landed inside a write
    with d.owned():  # a new owner clears what a kill left mid-write
        assert not list((d.path / "state").glob("*.tmp"))


def test_checkpoints_are_read_without_pickle(tmp_path):
    d = RunDirectory.create(tmp_path, "x")
    marker = tmp_path / "pwned"
    evil = np.empty(1, dtype=object)
    evil[0] = MakesAFile(marker)
    np.save(d.checkpoint_path(3), evil, allow_pickle=True)
    with pytest.raises(InputError, match="not a readable checkpoint"):
        d.load_checkpoint(3)
    assert not marker.exists()
    from labrl.recipe import load_recipe

    d.write_recipe(load_recipe(None).to_yaml())
    res = run_labrl("eval", str(d.path), "--out", str(tmp_path / "ev"))
    assert res.returncode == 2 and "not a readable checkpoint" in res.stderr
    assert not marker.exists() and not (tmp_path / "ev").exists()


def test_no_pickle_anywhere_in_the_package():
    root = Path(__file__).resolve().parents[1]
    offenders = [
        str(p.relative_to(root))
        for folder in ("labrl", "sim_backend", "drivers", "benchmarks", "reproduce")
        if (root / folder).exists()
        for p in (root / folder).rglob("*.py")
        if "import pickle" in p.read_text() or "pickle.load" in p.read_text()
    ]
    assert offenders == []
