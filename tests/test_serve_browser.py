"""`labrl serve` in a real headless browser: Debian's chromium driven by Selenium.

The page loads, a running `sim` run's curve gains points while it trains, a
sweep's page counts trials as they finish, an awg-osc run (against the
emulator) shows its newest captured trace and its calibration. Screenshots
go to docs/figures/serve-*.png.

Needs ``apt-get install chromium chromium-driver`` and ``pip install selenium``
(the ``test`` extra). Without them the module is skipped locally and fails
under CI (``CI=true``).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import LAB_CONFIGS, QUICK, ROOT, emulator_addresses, labrl_cmd, run_labrl

# the index test counts the runs and the sweep the tests before it made in the module's
# one served root: all of them in one xdist worker (README's `-n 2 --dist loadgroup`)
pytestmark = pytest.mark.xdist_group("serve_browser")

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
FIGURES = ROOT / "docs" / "figures"
CHROMIUM_FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--hide-scrollbars",
    "--window-size=1400,1000",
]


def _missing() -> list[str]:
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (pip install 'labrl[test]')")
    return missing


if _missing():
    if os.environ.get("CI") == "true":
        pytest.fail(
            f"CI must run the browser test; missing: {', '.join(_missing())} "
            "(apt-get install chromium chromium-driver)",
            pytrace=False,
        )
    pytest.skip(
        f"no headless browser here: missing {', '.join(_missing())}", allow_module_level=True
    )

from selenium import webdriver  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402

from labrl.serve.server import make_server  # noqa: E402


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("served")


@pytest.fixture(scope="module")
def server(root: Path):
    srv = make_server(root, "127.0.0.1", 0)
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.1})
    thread.start()
    yield srv
    srv.shutdown()
    srv.server_close()
    thread.join(5)


@pytest.fixture(scope="module")
def browser():
    os.environ.setdefault("SE_OFFLINE", "true")  # Selenium must never fetch a driver
    profile = tempfile.mkdtemp(prefix="labrl-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for flag in [*CHROMIUM_FLAGS, f"--user-data-dir={profile}"]:
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


def wait_for(what: str, cond: Callable[[], object], timeout: float, every: float = 0.25):
    """Poll ``cond`` until it returns something true; fail naming ``what`` at the deadline."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(every)
    pytest.fail(f"timed out after {timeout:g} s waiting for {what}")


# Reads go through one script call each: the page rebuilds its tables on every poll, so an
# element found by one WebDriver call may be gone by the next.
def points(driver, chart_id: str) -> int:
    js = "const e = document.getElementById(arguments[0]); return e ? e.dataset.points : null;"
    return int(driver.execute_script(js, chart_id) or 0)


def text_of(driver, element_id: str) -> str:
    js = "const e = document.getElementById(arguments[0]); return e ? e.textContent : '';"
    return driver.execute_script(js, element_id) or ""


def attributes(driver, selector: str, *names: str) -> list[list[str]]:
    """``names`` (attributes, or ``badge`` for the row's status badge) of each match."""
    js = """
    return [...document.querySelectorAll(arguments[0])].map((e) => arguments[1].map((n) =>
      n === "badge" ? (e.querySelector(".badge") || {}).textContent : e.getAttribute(n)));
    """
    return driver.execute_script(js, selector, list(names))


def page_errors(driver) -> list[str]:
    return [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def screenshot(driver, name: str) -> Path:
    """A full-page PNG in docs/figures/ (the window grown to the page's height)."""
    height = driver.execute_script("return document.documentElement.scrollHeight")
    driver.set_window_size(1400, min(int(height) + 16, 6000))
    time.sleep(0.6)  # the charts refit to the new size
    FIGURES.mkdir(parents=True, exist_ok=True)
    path = FIGURES / name
    driver.save_screenshot(str(path))
    driver.set_window_size(1400, 1000)
    return path


def open_page(driver, server, fragment: str) -> None:
    driver.get(server.url + "#" + fragment)


def only_child(folder: Path, timeout: float = 120) -> Path:
    def found():
        dirs = [p for p in folder.glob("*") if (p / "recipe.yaml").is_file()]
        return dirs[0] if dirs else None

    return wait_for(f"a run directory in {folder}", found, timeout)


def test_awg_osc_run_shows_its_trace_and_calibration(emu, root: Path, server, browser, tmp_path):
    recipe = str(LAB_CONFIGS / "cartpole_awg_osc.yaml")
    cal = root / "awg_osc_calibration.json"
    addresses = emulator_addresses(emu)
    r = run_labrl("calibrate", recipe, *addresses, "--out", str(cal), "--repeats", "2")
    assert r.returncode == 0, r.stderr
    r = run_labrl(
        "run", recipe, *addresses, "--episodes", "6", "--quiet",
        "--set", "backend.awg_osc.trace_every=25",
        "--set", f"backend.awg_osc.calibration_file={cal}",
        "--out", str(root / "lab"),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    run = only_child(root / "lab")
    open_page(browser, server, "/run/" + urllib.parse.quote(f"lab/{run.name}", safe=""))
    wait_for("the trace charts", lambda: points(browser, "chart-record") == 15000, 30)
    assert points(browser, "chart-nodes") == 600
    assert points(browser, "chart-reward") == 6 and points(browser, "chart-timing") == 6
    assert points(browser, "chart-calibration") > 25  # the fit's grid and the staircase
    note = text_of(browser, "trace-note")
    assert note.startswith("step ") and "15000 samples at 50 GS/s" in note
    assert page_errors(browser) == []
    screenshot(browser, "serve-awg-osc.png")


@pytest.mark.timeout(1200)  # six 100-episode trials, on a machine shared with other work
def test_sweep_page_counts_trials_as_they_finish(root: Path, server, browser):
    out = root / "sweep-input-bias"
    proc = subprocess.Popen(
        labrl_cmd(
            "sweep", "--grid", "reservoir.input_bias=0.4,0.8,1.2", "--trials", "2",
            "--episodes", "60", "--workers", "0", "--lockstep", "2", "--quiet",
            "--out", str(out), *QUICK,
        ),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        wait_for("sweep.json", lambda: (out / "sweep.json").is_file(), 120)
        open_page(browser, server, "/sweep/sweep-input-bias")
        wait_for("the sweep page", lambda: text_of(browser, "sweep-done") != "", 30)
        first = int(text_of(browser, "sweep-done"))
        assert first < 6
        # The page, left open, counts the trials that finish meanwhile (no reload).
        wait_for("a trial to finish", lambda: int(text_of(browser, "sweep-done") or 0) > first, 600)
        wait_for("every trial", lambda: text_of(browser, "sweep-done") == "6", 900, every=1)
        assert proc.wait(timeout=120) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
    wait_for("the figure's 3 points", lambda: points(browser, "chart-sweep") == 3, 30)
    statuses = attributes(browser, "#trials tr", "data-status")
    assert statuses == [["completed"]] * 6 and page_errors(browser) == []
    screenshot(browser, "serve-sweep.png")


@pytest.mark.timeout(900)
def test_a_running_runs_curve_grows_without_reload(root: Path, server, browser):
    out = root / "runs"
    proc = subprocess.Popen(
        labrl_cmd("run", "--episodes", "300", "--quiet", "--out", str(out)),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        run = only_child(out)
        open_page(browser, server, "/run/" + urllib.parse.quote(f"runs/{run.name}", safe=""))
        first = wait_for("the first episodes", lambda: points(browser, "chart-reward"), 120)
        assert attributes(browser, "h1", "badge") == [["running"]]
        url = browser.current_url
        wait_for("more episodes", lambda: points(browser, "chart-reward") > first, 120)
        assert browser.current_url == url and points(browser, "chart-explore") > first
        # Past 100 episodes the 100-episode average shows too (best effort on a slow machine).
        deadline = time.monotonic() + 240
        while points(browser, "chart-reward") < 130 and time.monotonic() < deadline:
            time.sleep(1)
        assert proc.poll() is None, "the run finished before the page was seen growing"
        assert page_errors(browser) == []
        screenshot(browser, "serve-run.png")
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    assert proc.returncode == 130


def test_index_lists_every_run_and_sweep(root: Path, server, browser):
    open_page(browser, server, "/")

    def three_rows():
        rows = attributes(browser, "#index-rows tr", "data-kind", "data-id", "badge")
        return rows if len(rows) == 3 else None

    rows = wait_for("the index rows", three_rows, 30)
    assert sorted(kind for kind, _, _ in rows) == ["run", "run", "sweep"]
    statuses = {ident: status for _, ident, status in rows}
    assert statuses["sweep-input-bias"] == "completed"
    assert sorted(statuses.values()) == ["completed", "completed", "interrupted"]
    assert page_errors(browser) == []
    screenshot(browser, "serve-index.png")
