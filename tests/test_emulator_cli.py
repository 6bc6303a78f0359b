"""``labrl emulate``: prints the resources and a recipe snippet, serves, stops on Ctrl-C."""

from __future__ import annotations

import os
import re
import selectors
import signal
import subprocess
import sys
import time

import pytest
import typer
from typer.testing import CliRunner

from sim_backend.emulator.cli import recipe_snippet, register
from sim_backend.emulator.raw_client import RawClient

# a stand-alone app with the command registered, as labrl/cli.py does through the entry point
APP = (
    "import typer\n"
    "from sim_backend.emulator.cli import register\n"
    "app = typer.Typer()\n"
    "@app.callback()\n"
    "def main():\n"
    "    pass\n"
    "register(app)\n"
    "app()\n"
)


def _read_until(proc, pattern, timeout_s):
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    text = ""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not sel.select(timeout=0.1):
            continue
        chunk = os.read(proc.stdout.fileno(), 4096).decode()
        if not chunk:
            break
        text += chunk
        if re.search(pattern, text, re.S):
            return text
    raise AssertionError(f"no {pattern!r} in output within {timeout_s} s: {text!r}")


@pytest.mark.e2e
def test_emulate_prints_resources_serves_and_stops_on_sigint():
    proc = subprocess.Popen(
        [sys.executable, "-c", APP, "emulate", "--host", "127.0.0.1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        out = _read_until(proc, r"scope\.resource=\S+", timeout_s=20)
        awg = re.search(r"AWG70002A:\s+(TCPIP0::127\.0\.0\.1::\d+::SOCKET)", out).group(1)
        scope = re.search(r"DPO72304SX:\s+(TCPIP0::127\.0\.0\.1::\d+::SOCKET)", out).group(1)
        assert f'awg: {{resource: "{awg}"}}' in out and f'scope: {{resource: "{scope}"}}' in out
        for res, model in ((awg, "AWG70002A"), (scope, "DPO72304SX")):
            c = RawClient(res)
            assert c.query("*IDN?").split(",")[1] == model
            c.close()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=10)
        assert rc == 0
        assert "stopped" in proc.stderr.read().decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_emulate_rejects_bad_port():
    app = typer.Typer()

    @app.callback()
    def main() -> None:
        pass

    register(app)
    result = CliRunner().invoke(app, ["emulate", "--awg-port", "70000"])
    assert result.exit_code == 2


def test_recipe_snippet_names_both_resources():
    text = recipe_snippet("TCPIP0::127.0.0.1::1::SOCKET", "TCPIP0::127.0.0.1::2::SOCKET")
    assert "kind: awg-osc" in text
    assert "backend.awg_osc.awg.resource=TCPIP0::127.0.0.1::1::SOCKET" in text
    assert "backend.awg_osc.scope.resource=TCPIP0::127.0.0.1::2::SOCKET" in text


def test_emulate_is_declared_as_a_labrl_command():
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="labrl.commands") if e.name == "emulate"]
    assert ep.load() is register


# -- addresses that cannot be served: one line, exit 2, no traceback -------------------------
def _emulate_fails(*args: str) -> subprocess.CompletedProcess:
    from tests.conftest import run_labrl

    return run_labrl("emulate", *args, timeout=60)


def test_emulate_on_an_address_not_on_this_machine_exits_2_with_one_line():
    # 8.8.8.8 is no address of this machine: bind() fails locally, nothing is sent anywhere
    r = _emulate_fails("--host", "8.8.8.8")
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [
        "labrl: error: --host 8.8.8.8: not an address of this machine"
    ]
    r = _emulate_fails("--host", "lab-pc.example")  # a name would need a lookup: refused
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "--host 'lab-pc.example': expected an IP address" in r.stderr


def test_emulate_on_a_port_in_use_exits_2_with_one_line():
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        for option in ("--awg-port", "--scope-port"):
            r = _emulate_fails(option, str(port))
            assert r.returncode == 2, r.stderr
            assert r.stderr.strip().splitlines() == [
                f"labrl: error: {option} {port}: the port is in use on 127.0.0.1"
            ]


# -- --cpu: the emulator on one CPU, as instruments have processors of their own ------------
@pytest.mark.e2e
@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux: sched_setaffinity")
def test_emulate_on_one_cpu_runs_every_thread_there_and_serves():
    cpu = max(os.sched_getaffinity(0))
    proc = subprocess.Popen(
        [sys.executable, "-c", APP, "emulate", "--cpu", str(cpu)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        out = _read_until(proc, r"scope\.resource=\S+", timeout_s=20)
        assert f"cpu: {cpu}\n" in out
        scope = re.search(r"DPO72304SX:\s+(TCPIP0::127\.0\.0\.1::\d+::SOCKET)", out).group(1)
        c = RawClient(scope)
        assert c.query("*IDN?").split(",")[1] == "DPO72304SX"  # served from that CPU
        c.close()
        threads = os.listdir(f"/proc/{proc.pid}/task")
        assert len(threads) >= 3  # main and both servers at least
        for tid in threads:
            assert os.sched_getaffinity(int(tid)) == {cpu}, tid
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_emulate_on_a_cpu_it_may_not_use_exits_2_with_one_line():
    if not hasattr(os, "sched_setaffinity"):
        r = _emulate_fails("--cpu", "0")
        assert r.returncode == 2 and "cannot pin a process" in r.stderr
        return
    cpu = max(os.sched_getaffinity(0)) + 1
    r = _emulate_fails("--cpu", str(cpu))
    assert r.returncode == 2, r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"labrl: error: --cpu {cpu}: not a CPU this process may run on (")
    assert "Serving" not in r.stderr and "AWG70002A" not in r.stdout  # refused before serving
