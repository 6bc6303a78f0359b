"""One owner per run directory and per instrument: refusals name the holder, a dead holder's
lock is taken over, two concurrent resumes leave one set of episodes."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from labrl import lifecycle, loop
from labrl.errors import LockedError
from labrl.locks import Holder, Lock, resource_lock, run_lock
from labrl.recipe import load_recipe
from labrl.runs import RunDirectory
from tests.conftest import QUICK, labrl_cmd, only_run_dir, read_summary, run_labrl

HOLD = """
import sys, time
from labrl.locks import Lock, resource_lock, run_lock
lock = run_lock(sys.argv[2]) if sys.argv[1] == "run" else resource_lock(sys.argv[2])
lock.acquire()
print("held", flush=True)
time.sleep(120)
"""


@pytest.fixture(autouse=True)
def private_lock_dir(tmp_path, monkeypatch):
    """Instrument locks of this test only (children inherit the variable)."""
    monkeypatch.setenv("LABRL_LOCK_DIR", str(tmp_path / "locks"))


def hold(kind: str, target: str) -> subprocess.Popen:
    """A child process that takes the lock and keeps it until killed."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, kind, target], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_lock_is_refused_naming_the_holder_and_release_frees_it(tmp_path):
    path = tmp_path / "lock"
    first = Lock(path, "the thing")
    first.acquire()
    record = json.loads(path.read_text())
    assert record["pid"] == os.getpid() and record["host"] == socket.gethostname()
    with pytest.raises(LockedError) as refused:
        Lock(path, "the thing").acquire()  # another descriptor, even in this process
    msg = str(refused.value)
    assert msg.startswith("the thing is in use by pid ")
    assert f"pid {os.getpid()} on {socket.gethostname()} since {record['since']}" in msg
    first.release()
    assert path.read_text() == ""  # emptied, not deleted
    with Lock(path, "the thing") as again:
        assert again.held


def test_a_dead_holders_lock_is_taken_over(tmp_path):
    d = tmp_path / "run"
    (d / "state").mkdir(parents=True)
    proc = hold("run", str(d))
    with pytest.raises(LockedError, match=f"pid {proc.pid} on "):
        run_lock(d).acquire()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = Holder(**json.loads((d / "state" / "lock").read_text()))
    assert left.pid == proc.pid and not left.is_alive()  # its record stays: stale
    with run_lock(d) as lock:
        assert lock.holder().pid == os.getpid()


def test_a_record_of_a_live_process_without_the_flock_is_not_a_holder(tmp_path):
    # the record alone (pid reused, or the file copied) does not lock: flock decides
    path = tmp_path / "lock"
    path.write_text(json.dumps({"pid": 1, "host": socket.gethostname(), "since": "x"}))
    with Lock(path, "x") as lock:
        assert lock.holder().pid == os.getpid()


def test_instrument_locks_by_resource_string(tmp_path):
    a = resource_lock("TCPIP0::10.0.0.5::4000::SOCKET")
    with a:
        with pytest.raises(LockedError, match=r"^instrument tcpip0::10.0.0.5::4000::socket is in"):
            resource_lock(" tcpip0::10.0.0.5::4000::socket ").acquire()
        with resource_lock("TCPIP0::10.0.0.6::4000::SOCKET"):
            pass  # another instrument
    assert a.path.parent == tmp_path / "locks"
    assert oct(a.path.parent.stat().st_mode & 0o7777) == "0o1777"


class RecordingBackend:
    """A sim reservoir that logs what the lifecycle does with it, and names two instruments."""

    def __init__(self, inner, resources, log):
        self.inner, self._resources, self.log = inner, resources, log

    def resources(self):
        return list(self._resources)

    def open(self):
        self.log.append("open")
        self.inner.open()

    def close(self):
        self.log.append("close")
        self.inner.close()

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.fixture
def recording(monkeypatch):
    """``labrl.loop.make_backend`` (what run_group calls) replaced by one that wraps the real
    backend in a recorder."""
    made: list[dict] = []
    real = loop.make_backend
    resources = ["TCPIP0::127.0.0.1::4000::SOCKET", "TCPIP0::127.0.0.1::4001::SOCKET"]

    def make(recipe, **kw):
        log: list[str] = []
        made.append({"recipe": recipe, "kw": kw, "log": log})
        return RecordingBackend(real(recipe), resources, log)

    monkeypatch.setattr(loop, "make_backend", make)
    return made


def test_a_run_on_a_held_instrument_is_refused_before_anything_is_opened(tmp_path, recording):
    rec = load_recipe(None, ["run.episodes=1"])
    proc = hold("resource", "TCPIP0::127.0.0.1::4001::SOCKET")
    calls = []
    try:
        with pytest.raises(LockedError) as refused:
            lifecycle.run_with_cleanup(
                rec, tmp_path / "runs", lambda be, rd, cb: calls.append(be) or {}
            )
    finally:
        proc.kill()
        proc.wait()
    assert f"instrument TCPIP0::127.0.0.1::4001::SOCKET is in use by pid {proc.pid}" in str(
        refused.value
    )
    assert recording[0]["log"] == [] and calls == []  # never opened: nothing sent
    assert not (tmp_path / "runs").exists()
    # the first instrument's lock was let go with the refusal: a run now goes through
    out = lifecycle.run_with_cleanup(rec, tmp_path / "runs", lambda be, rd, cb: {})
    assert out.code == 0 and recording[1]["log"] == ["open", "close"]


def test_a_run_directory_held_elsewhere_is_refused_before_the_backend_opens(tmp_path, recording):
    rec = load_recipe(None, ["run.episodes=1"])
    d = RunDirectory.create(tmp_path, "x")
    d.write_recipe(rec.to_yaml())
    proc = hold("run", str(d.path))
    try:
        with pytest.raises(
            LockedError, match=f"run directory {d.path} is in use by pid {proc.pid}"
        ):
            lifecycle.run_with_cleanup(rec, tmp_path, lambda be, rd, cb: {}, run_dir=d)
    finally:
        proc.kill()
        proc.wait()
    assert recording[0]["log"] == []
    assert not d.summary_path.exists()


def rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "episodes.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_two_concurrent_resumes_one_runs_one_is_refused(out):
    assert run_labrl("run", "--episodes", "5", "--out", str(out), "--quiet", *QUICK).returncode == 0
    d = only_run_dir(out)
    ref_rows = rows(d)
    cmd = labrl_cmd("run", "--resume", str(d), "--episodes", "60", "--quiet")
    procs = [
        subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    results = [(p.pid, *p.communicate(timeout=400), p.returncode) for p in procs]
    codes = sorted(r[3] for r in results)
    assert codes == [0, 1], [(r[3], r[2]) for r in results]
    (winner,) = [r for r in results if r[3] == 0]
    (loser,) = [r for r in results if r[3] == 1]
    lines = [ln for ln in loser[2].splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in loser[2], loser[2]
    assert lines[0].startswith(f"labrl: error: run directory {d} is in use by pid {winner[0]} on ")
    assert " since " in lines[0]
    table = rows(d)
    assert [int(r["episode"]) for r in table] == list(range(1, 61))  # no episode twice
    assert table[:5] == ref_rows
    s = read_summary(d)
    assert s["status"] == "completed" and s["episodes"] == 60
    assert s["mean_return"] == pytest.approx(np.mean([float(r["return"]) for r in table]))
    assert (d / "state" / "lock").read_text() == ""  # released at the end


def test_a_second_run_on_the_same_instruments_is_refused_and_sends_nothing(emu, tmp_path):
    from labrl.loop import make_backend
    from tests.conftest import LAB_CONFIGS, emulator_addresses

    recipe = LAB_CONFIGS / "cartpole_awg_osc.yaml"
    sets = emulator_addresses(emu)
    rec = load_recipe(recipe, sets[1::2])
    assert make_backend(rec).resources() == [emu.awg_resource, emu.scope_resource]
    out = tmp_path / "runs"
    before = len(emu.awg.command_log), len(emu.scope.command_log)
    with resource_lock(emu.awg_resource):  # this process owns the AWG
        res = run_labrl("run", str(recipe), *sets, "--episodes", "1", "--out", str(out))
    assert res.returncode == 1, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].startswith(f"labrl: error: instrument {emu.awg_resource} is in use by pid ")
    assert f"pid {os.getpid()} on " in lines[0]
    assert (len(emu.awg.command_log), len(emu.scope.command_log)) == before  # nothing sent
    assert not out.exists()
