"""``labrl doctor`` and ``labrl calibrate`` stopped by SIGTERM or a hang-up (SIGHUP).

Every command runs inside :func:`labrl.signals.signals_as_interrupt` (``reports_errors``),
so these end through their ``finally`` with the AWG output off; they used to die at
once with it on. Each runs as a subprocess against an emulator in this process.
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest

from sim_backend.emulator import EmulatorConfig, running_emulator
from tests.conftest import LAB_CONFIGS, emulator_addresses, labrl_cmd, shutdown_messages
from tests.test_awg_osc_backend import SHUTDOWN

RECIPE = LAB_CONFIGS / "cartpole_awg_osc.yaml"


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
@pytest.mark.parametrize("command", ["doctor", "calibrate"])
def test_an_instrument_command_stopped_by_a_signal_switches_the_output_off(
    tmp_path: Path, command: str, signame: str
):
    out = tmp_path / "cal.json"
    extra = ["--out", str(out)] if command == "calibrate" else []
    # lan timing: the instruments take milliseconds a step, so the signal lands mid-command
    with running_emulator(EmulatorConfig(seed=0, timing="lan")) as emu:
        cmd = labrl_cmd(command, str(RECIPE), *emulator_addresses(emu), *extra)
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 60
            while not emu.awg.channels[1].output:
                assert time.monotonic() < deadline and proc.poll() is None, proc.communicate()
                time.sleep(0.02)
            proc.send_signal(getattr(signal, signame))
            stdout, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 130, stdout + err
        assert "labrl: interrupted" in err
        assert not emu.awg.channels[1].output and emu.awg.run_state == 0
        assert shutdown_messages(emu.awg) == SHUTDOWN
    assert not out.exists()  # no calibration file from half a calibration
