"""`labrl serve`: reading run and sweep folders while they are written, the JSON endpoints over
real HTTP on 127.0.0.1, and the command's bad input."""

from __future__ import annotations

import csv
import fcntl
import http.client
import json
import os
import signal
import socket
import subprocess
import threading
import time
import urllib.parse
from pathlib import Path

import numpy as np
import pytest
from conftest import QUICK, labrl_cmd, only_run_dir, run_labrl

from labrl.runs import moving_average, solved_at
from labrl.serve.files import CsvTail, lock_held
from labrl.serve.scan import NotFound, Scanner
from labrl.serve.server import is_loopback, make_server
from labrl.traces import write_trace


# -- fixtures -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def made(tmp_path_factory) -> Path:
    """A folder with a real 5-episode `sim` run and a real 2 x 2 sweep of 3-episode trials."""
    root = tmp_path_factory.mktemp("runs")
    r = run_labrl("run", "--episodes", "5", *QUICK, "--quiet", "--out", str(root / "runs"))
    assert r.returncode == 0, r.stderr
    r = run_labrl(
        "sweep", "--grid", "reservoir.input_bias=0.4,0.8", "--trials", "2", "--episodes", "3",
        "--workers", "0", "--quiet", "--out", str(root / "sweep-b"), *QUICK,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return root


@pytest.fixture(scope="module")
def run_dir(made: Path) -> Path:
    return only_run_dir(made / "runs")


@pytest.fixture
def server(made: Path):
    srv = make_server(made, "127.0.0.1", 0)
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05})
    thread.start()
    yield srv
    srv.shutdown()
    srv.server_close()
    thread.join(5)


def get(srv, path: str, host: str | None = None) -> tuple[int, dict, dict]:
    """GET over a real socket; (status, JSON body or {}, headers)."""
    port = srv.server_address[1]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.putrequest("GET", path, skip_host=host is not None)
    if host is not None:
        conn.putheader("Host", host)
    conn.endheaders()
    resp = conn.getresponse()
    data = resp.read()
    conn.close()
    ctype = resp.getheader("Content-Type", "")
    body = json.loads(data) if ctype.startswith("application/json") else {"_bytes": data}
    return resp.status, body, dict(resp.getheaders())


def q(ident: str) -> str:
    return urllib.parse.quote(ident, safe="")


# -- reading files mid-write ------------------------------------------------------------
def test_csv_tail_reads_complete_lines_incrementally_and_restarts_on_rewrite(tmp_path: Path):
    path = tmp_path / "episodes.csv"
    path.write_text("episode,return\n1,10.0\n2,2")  # the second row is half written
    tail = CsvTail(path).refresh()
    assert tail.header == ["episode", "return"] and tail.rows == [["1", "10.0"]]
    with open(path, "a") as fh:
        fh.write("0.5\n3,30.0\n")
    assert tail.refresh().column("return") == [10.0, 20.5, 30.0]
    # --resume rewrites the file with fewer rows (atomically: a new inode)
    new = tmp_path / "new.csv"
    new.write_text("episode,return\n1,10.0\n")
    os.replace(new, path)
    assert tail.refresh().column("return") == [10.0]
    path.unlink()
    assert tail.refresh().rows == [] and tail.header == []


def test_lock_held_by_file_lock_or_live_pid(tmp_path: Path):
    flocked = tmp_path / "a.lock"
    with open(flocked, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        assert lock_held(flocked) is True
        fcntl.flock(fh, fcntl.LOCK_UN)
        assert lock_held(flocked) is False
    pidfile = tmp_path / "b.lock"
    here = socket.gethostname()
    pidfile.write_text(json.dumps({"pid": os.getpid(), "host": here, "since": "now"}))
    assert lock_held(pidfile) is True
    dead = subprocess.Popen(["true"])
    dead.wait()
    pidfile.write_text(json.dumps({"pid": dead.pid, "host": here}))
    assert lock_held(pidfile) is False
    pidfile.write_text(f"pid {os.getpid()} host another-machine.example since 0\n")
    assert lock_held(pidfile) is None  # another machine's process: cannot tell


def _run_like(tmp_path: Path, run_dir: Path, name: str) -> Path:
    d = tmp_path / name
    d.mkdir()
    for f in ("recipe.yaml", "meta.json", "episodes.csv"):
        (d / f).write_bytes((run_dir / f).read_bytes())
    return d


def test_run_status_from_lock_activity_and_summary(tmp_path: Path, run_dir: Path):
    scanner = Scanner(tmp_path)
    d = _run_like(tmp_path, run_dir, "r1")
    assert scanner.run_status(d, {}) == "running"  # just written, no summary yet
    old = time.time() - 3600
    for f in d.iterdir():
        os.utime(f, (old, old))
    os.utime(d, (old, old))
    assert scanner.run_status(d, {}) == "stopped"  # no summary, idle for an hour: killed
    (d / "summary.json").write_text(json.dumps({"status": "interrupted"}))
    os.utime(d / "summary.json", (old + 10, old + 10))
    assert scanner.run_status(d, {"status": "interrupted"}) == "interrupted"
    os.utime(d / "episodes.csv")  # a --resume appends after the old summary
    assert scanner.run_status(d, {"status": "interrupted"}) == "running"
    os.utime(d / "episodes.csv", (old, old))
    (d / "state").mkdir()
    with open(d / "state" / "run.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        assert scanner.run_status(d, {"status": "interrupted"}) == "running"


def test_walk_finds_runs_and_sweeps_newest_first(made: Path, run_dir: Path):
    entries = Scanner(made).index()
    kinds = [(e["kind"], e["id"]) for e in entries]
    assert ("run", f"runs/{run_dir.name}") in kinds and ("sweep", "sweep-b") in kinds
    assert len(entries) == 2  # the sweep's trials are on its page, not in the index
    started = [e["started"] for e in entries]
    assert started == sorted(started, reverse=True)


def test_ids_outside_dir_or_not_runs_are_not_found(made: Path, run_dir: Path):
    scanner = Scanner(made / "runs")
    for bad in ("", "..", "../sweep-b", str(run_dir), "nope", "../../../etc"):
        with pytest.raises(NotFound):
            scanner.resolve(bad, "run")
    with pytest.raises(NotFound):
        Scanner(made).resolve("sweep-b", "run")


# -- the endpoints ----------------------------------------------------------------------
def test_index_endpoint(server, run_dir: Path):
    status, body, headers = get(server, "/api/index")
    assert status == 200 and headers["Cache-Control"] == "no-store"
    run = next(e for e in body["entries"] if e["kind"] == "run")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert run["name"] == "cartpole-sim" and run["backend"] == "sim"
    assert run["env_id"] == "CartPole-v0" and run["status"] == "completed"
    assert run["episodes"] == 5 == summary["episodes"] and run["best_ma100"] is None
    sweep = next(e for e in body["entries"] if e["kind"] == "sweep")
    assert sweep["status"] == "completed" and sweep["trials_done"] == sweep["trials_total"] == 4


def test_run_endpoint_whole_and_since(server, run_dir: Path):
    ident = q(f"runs/{run_dir.name}")
    status, whole, _ = get(server, f"/api/run?id={ident}&since=0")
    assert status == 200
    with open(run_dir / "episodes.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert whole["rows"]["return"] == [float(r["return"]) for r in rows]
    assert whole["columns"] == list(rows[0]) and whole["ma100"] == [None] * 5
    sps = [int(r["steps"]) / float(r["wall_s"]) for r in rows]
    np.testing.assert_allclose(whole["steps_per_s"], sps, rtol=1e-2)
    assert whole["recipe"] == (run_dir / "recipe.yaml").read_text()
    assert whole["meta"]["seed"] == 0 and whole["summary"]["status"] == "completed"
    _, part, _ = get(server, f"/api/run?id={ident}&since=3")
    assert part["since"] == 3 and part["rows"]["episode"] == [4.0, 5.0] and "recipe" not in part
    _, ahead, _ = get(server, f"/api/run?id={ident}&since=99")  # e.g. after a --resume truncated
    assert ahead["reset"] is True and len(ahead["rows"]["episode"]) == 5


def test_run_endpoint_follows_a_growing_run(tmp_path: Path, run_dir: Path):
    d = _run_like(tmp_path, run_dir, "growing")
    (d / "episodes.csv").write_text("episode,return,steps,epsilon,wall_s\n")
    rng = np.random.default_rng(0)
    returns = np.concatenate([rng.integers(8, 201, size=60), np.full(100, 200)]).astype(float)
    srv = make_server(tmp_path, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    try:
        seen: list[float] = []
        ma: list[float | None] = []
        with open(d / "episodes.csv", "a") as fh:
            for chunk in np.array_split(returns, 7):
                for r in chunk:
                    fh.write(f"{len(seen) + 1},{r},{int(r)},0.5,0.01\n")
                    seen.append(float(r))
                fh.write(f"{len(seen) + 1},17")  # a row being written as the page polls
                fh.flush()
                _, body, _ = get(srv, f"/api/run?id=growing&since={len(ma)}")
                assert body["since"] == len(ma) and body["status"] == "running"
                ma += body["ma100"]
                assert len(ma) == len(seen)
                fh.seek(fh.tell() - len(f"{len(seen) + 1},17"))
                fh.truncate()
        expected = moving_average(returns)
        np.testing.assert_allclose([m for m in ma if m is not None], expected, atol=1e-4)
        assert ma[:99] == [None] * 99
        _, body, _ = get(srv, "/api/index")
        entry = body["entries"][0]
        assert entry["best_ma100"] == pytest.approx(expected.max())
        assert entry["solved_at"] == solved_at(returns, 195.0) is not None
    finally:
        srv.shutdown()
        srv.server_close()


def test_trace_endpoint(tmp_path: Path, run_dir: Path):
    d = _run_like(tmp_path, run_dir, "traced")
    srv = make_server(tmp_path, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    try:
        assert get(srv, "/api/trace?id=traced")[0] == 404
        record = np.linspace(0, 0.3, 1000, dtype=np.float32)
        windows = np.array([[300 + 20 * i + 3, 300 + 20 * i + 17] for i in range(10)])
        for step in (40, 80):
            write_trace(d, step, {
                "episode": step // 40, "step_in_episode": 3, "record": record,
                "sample_rate_hz": 50e9, "preamble": [40, 300], "node_windows": windows,
                "nodes": np.full(10, 0.5), "u": np.zeros(10), "dark_volts": 0.0,
                "peak_volts": 0.28, "clipped_samples": 0,
            })  # fmt: skip
        (d / "traces" / "step000000120.npz").write_bytes(b"PK\x03\x04 half a zip")
        status, t, _ = get(srv, "/api/trace?id=traced")
        assert status == 200 and t["step"] == 80 and t["episode"] == 2  # the newest readable
        assert (
            t["count"] == 3 and t["preamble"] == [40, 300] and t["node_windows"] == windows.tolist()
        )
        assert len(t["record"]) == 1000 and t["record"][-1] == pytest.approx(0.3)
        assert get(srv, "/api/trace?id=traced&step=40")[1]["episode"] == 1
        assert get(srv, "/api/run?id=traced")[1]["trace"] == {"step": 120, "count": 3}
    finally:
        srv.shutdown()
        srv.server_close()


def test_sweep_endpoint(server, made: Path):
    status, body, _ = get(server, "/api/sweep?id=sweep-b")
    assert status == 200
    assert body["counts"] == {
        "completed": 4, "running": 0, "failed": 0, "interrupted": 0, "pending": 0
    }  # fmt: skip
    assert body["x_key"] == "reservoir.input_bias" and len(body["trials"]) == 4
    with open(made / "sweep-b" / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    fig = body["figure"]
    assert fig["metric"] == "mean_return"  # 3-episode trials have no 100-episode average
    (curve,) = fig["curves"]
    assert curve["x"] == [0.4, 0.8]
    for x, med, lo, hi in zip(curve["x"], curve["median"], curve["min"], curve["max"], strict=True):
        vals = [float(r["mean_return"]) for r in rows if float(r["reservoir.input_bias"]) == x]
        assert med == pytest.approx(np.median(vals), abs=1e-4)
        assert (lo, hi) == (pytest.approx(min(vals), abs=1e-4), pytest.approx(max(vals), abs=1e-4))
    trial = body["trials"][0]
    assert get(server, f"/api/run?id={q(trial['run'])}")[1]["status"] == "completed"


def test_static_files_and_nothing_else(server):
    status, body, headers = get(server, "/")
    assert status == 200 and b"uPlot.iife.min.js" in body["_bytes"]
    assert "script-src 'self'" in headers["Content-Security-Policy"]
    status, body, _ = get(server, "/static/vendor/uplot-1.6.32/uPlot.iife.min.js")
    assert status == 200 and b"uPlot" in body["_bytes"][:2000]
    for path in ("/static/../server.py", "/static/%2e%2e/server.py", "/etc/passwd", "/api/x"):
        assert get(server, path)[0] == 404, path
    assert get(server, "/api/run?id=" + q("../../.."))[0] == 404
    assert get(server, "/api/run?id=sweep-b&since=abc")[0] == 400


def test_loopback_server_refuses_other_host_names(server):
    assert get(server, "/api/index", host="evil.example:8765")[0] == 403
    assert get(server, "/api/index", host="localhost:8765")[0] == 200
    assert get(server, "/api/index", host="[::1]:8765")[0] == 200


def test_json_has_no_nan(tmp_path: Path, run_dir: Path):
    d = _run_like(tmp_path, run_dir, "nan")
    (d / "summary.json").write_text(
        '{"status": "diverged", "best_ma100": NaN, "mean_return": Infinity}'
    )
    with open(d / "episodes.csv", "a") as fh:
        fh.write("6,nan,5,0.5,,0.1,30\n")
    srv = make_server(tmp_path, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    try:
        status, body, _ = get(srv, "/api/run?id=nan")  # json.loads above would accept NaN
        assert status == 200 and body["summary"]["best_ma100"] is None
        assert body["rows"]["return"][-1] is None and body["summary"]["mean_return"] is None
    finally:
        srv.shutdown()
        srv.server_close()


# -- the command ----------------------------------------------------------------------------------
def test_is_loopback():
    assert all(map(is_loopback, ["127.0.0.1", "127.1.2.3", "::1", "[::1]", "localhost"]))
    assert not any(map(is_loopback, ["0.0.0.0", "192.0.2.1", "::", "example.org"]))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["missing-dir"], "missing-dir: does not exist"),
        (["--port", "70000"], "--port 70000: out of range (0 to 65535)"),
        (["--port", "-1"], "--port -1: out of range (0 to 65535)"),
        (["--port", "http"], "--port 'http': not a port number (0 to 65535)"),
    ],
)
def test_bad_input_exits_2_with_one_line(made: Path, args: list[str], message: str):
    where = [] if args[0] == "missing-dir" else [str(made)]
    r = run_labrl("serve", *where, *args, cwd=made)
    assert r.returncode == 2 and r.stdout == ""
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"labrl: error: {message}")


def test_port_in_use_exits_2_with_one_line(made: Path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = run_labrl("serve", str(made), "--port", str(port))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert (
        f"--host 127.0.0.1 --port {port}: cannot listen there: Address already in use" in r.stderr
    )


def _start(*args: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        labrl_cmd("serve", *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    line = proc.stdout.readline()
    assert line.startswith("labrl serve: http://"), (line, proc.stderr.read())
    return proc, line.split()[2]


def test_serves_on_loopback_by_default_until_sigterm(made: Path):
    proc, url = _start(str(made), "--port", "0")
    try:
        host = urllib.parse.urlsplit(url).hostname
        assert host == "127.0.0.1"
        with socket.create_connection((host, urllib.parse.urlsplit(url).port), timeout=5) as s:
            s.sendall(b"GET /api/index HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
            assert s.recv(64).startswith(b"HTTP/1.0 200")
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
    assert proc.returncode == 130 and "Traceback" not in proc.stderr.read()


def test_non_loopback_host_warns(made: Path):
    proc, url = _start(str(made), "--host", "0.0.0.0", "--port", "0")
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=20)
    err = proc.stderr.read()
    assert "labrl: warning: --host 0.0.0.0 is not loopback" in err
