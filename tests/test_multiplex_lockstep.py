"""Lockstep trials on the instruments: ``labrl sweep --lockstep K --workers 1`` on awg-osc.

K seeds train through one instrument session, one round trip per step for
all of them (B = K segments in one waveform), each in its own run
directory; the group resumes after an instrument fault or a kill, and a
second owner of the instruments is refused. Against the emulator over
loopback TCP.
"""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from labrl.cli import app
from sim_backend.emulator import EmulatorConfig, running_emulator
from tests.conftest import LAB_CONFIGS, emulator_addresses, labrl_cmd, run_labrl

RECIPE = LAB_CONFIGS / "cartpole_awg_osc.yaml"


def sweep_args(emu, out: Path, trials: int, episodes: int) -> list[str]:
    return [
        "sweep", str(RECIPE), "--trials", str(trials), "--lockstep", str(trials),
        "--workers", "1", "--episodes", str(episodes), "--out", str(out), "--quiet",
        *emulator_addresses(emu),
        "--set", "run.state_interval_s=0",
        # no retries: a fault ends the run at once; a killed instrument is a connection
        # error, not a timeout, so the timeouts can leave a loaded machine its stalls
        "--set", "backend.awg_osc.retries=0",
        "--set", "backend.awg_osc.scope.timeout_s=5",
        "--set", "backend.awg_osc.awg.timeout_s=5",
    ]  # fmt: skip


def episodes_of(run_dir: Path) -> list[int]:
    path = run_dir / "episodes.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [int(r["episode"]) for r in csv.DictReader(f)]


def wait_until_each_has(
    proc: subprocess.Popen, dirs: list[Path], episodes: int, timeout_s: float = 90
) -> None:
    """Until every run directory of ``dirs`` has recorded ``episodes`` episodes, the
    sweep ``proc`` still running."""
    deadline = time.monotonic() + timeout_s
    while not all(len(episodes_of(d)) >= episodes for d in dirs):
        assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read()
        time.sleep(0.1)


def rows(out: Path) -> list[dict[str, str]]:
    """trials.csv's latest row per seed (a re-run appends rows), by seed."""
    with open(out / "trials.csv", newline="") as f:
        latest = {r["seed"]: r for r in csv.DictReader(f)}
    return [latest[k] for k in sorted(latest, key=int)]


def test_ten_seeds_one_round_trip_per_step(tmp_path):
    out = tmp_path / "sweep"
    with running_emulator(EmulatorConfig(seed=0)) as emu:
        result = CliRunner().invoke(app, sweep_args(emu, out, trials=10, episodes=3))
        assert result.exit_code == 0, result.output
        captures = emu.scope.command_log.count("CURVe?")
        uploads = sum(c.startswith("WLISt:WAVeform:DATA") for c in emu.awg.command_log)
    table = rows(out)
    assert [r["status"] for r in table] == ["completed"] * 10
    assert sorted(int(r["seed"]) for r in table) == list(range(10))
    per_trial = [int(r["steps"]) + int(r["episodes"]) for r in table]  # responds per trial
    for r in table:
        run_dir = out / r["run_dir"]
        assert episodes_of(run_dir) == [1, 2, 3]
        meta = json.loads((run_dir / "meta.json").read_text())
        assert meta["backend"]["trials"] == 10 and meta["backend"]["segments"] == 10
    # at open: 3 captures for the delay, 8 for the step response; then one per global step
    steps = captures - 3 - 8
    assert steps == max(per_trial) < sum(per_trial) / 3
    assert uploads == steps + 11 + 2  # + the two full-waveform uploads (one and ten segments)


def test_a_group_beyond_the_recipes_cap_exits_2_and_sends_nothing(tmp_path):
    with running_emulator(EmulatorConfig(seed=0)) as emu:
        args = sweep_args(emu, tmp_path / "s", trials=3, episodes=2)
        result = CliRunner().invoke(app, [*args, "--set", "backend.awg_osc.max_trials=2"])
        assert result.exit_code == 2
        assert "--lockstep 3: above backend.awg_osc.max_trials 2" in result.output
        assert emu.awg.command_log == [] and emu.scope.command_log == []


def test_the_group_resumes_after_an_instrument_fault(tmp_path):
    out = tmp_path / "sweep"
    with running_emulator(EmulatorConfig(seed=1)) as emu:
        args = sweep_args(emu, out, trials=4, episodes=25)
        dirs = [out / "trials" / f"base-seed{s}" for s in range(4)]

        def kill_when_started() -> None:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                if all(len(episodes_of(d)) >= 3 for d in dirs if d.exists()) and all(
                    d.exists() for d in dirs
                ):
                    emu.scope.kill()  # the scope dies mid-run
                    return
                time.sleep(0.02)

        killer = threading.Thread(target=kill_when_started)
        killer.start()
        first = CliRunner().invoke(app, args)
        killer.join()
        assert first.exit_code != 0 or any(r["status"] != "completed" for r in rows(out))
        done_before = [episodes_of(d) for d in dirs]
        assert all(3 <= len(e) < 25 for e in done_before), done_before
        assert not emu.awg.channels[1].output  # the AWG's output went off with the failure
        emu.scope.revive()
        second = CliRunner().invoke(app, args)
        assert second.exit_code == 0, second.output
    assert [r["status"] for r in rows(out)] == ["completed"] * 4
    for d, before in zip(dirs, done_before, strict=True):
        eps = episodes_of(d)
        assert eps == list(range(1, 26)), eps  # each episode once: nothing repeated
        assert eps[: len(before)] == before


@pytest.mark.e2e
@pytest.mark.slow
def test_a_killed_group_resumes_and_a_second_owner_is_refused(tmp_path):
    out = tmp_path / "sweep"
    with running_emulator(EmulatorConfig(seed=2)) as emu:
        args = sweep_args(emu, out, trials=3, episodes=30)
        proc = subprocess.Popen(labrl_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        dirs = [out / "trials" / f"base-seed{s}" for s in range(3)]
        try:
            wait_until_each_has(proc, dirs, episodes=2)
            # a second owner of the same instruments: refused, nothing created, nothing sent
            n_awg = len(emu.awg.command_log)
            second = run_labrl(
                "run", str(RECIPE), *emulator_addresses(emu), "--out", str(tmp_path / "other"),
                timeout=60,
            )  # fmt: skip
            assert second.returncode == 1
            assert "is in use by" in second.stderr and "instrument" in second.stderr
            assert not (tmp_path / "other").exists()
            assert all(
                c.startswith(("WLISt:WAVeform:DATA", "SYSTem:ERRor", "TRIGger"))
                for c in emu.awg.command_log[n_awg:]
            )  # only the running group's steps
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        before = [episodes_of(d) for d in dirs]
        assert all(2 <= len(b) < 30 for b in before), before
        resumed = run_labrl(*args, timeout=240)  # the same sweep again: the group resumes
        assert resumed.returncode == 0, resumed.stderr
    assert [r["status"] for r in rows(out)] == ["completed"] * 3
    for d, b in zip(dirs, before, strict=True):
        eps = episodes_of(d)
        assert eps == list(range(1, 31)) and eps[: len(b)] == b


def test_without_noise_the_group_gives_each_trial_its_episodes_alone(tmp_path):
    from sim_backend.optics import OpticalChain

    def quiet() -> EmulatorConfig:  # no detector or scope noise, no jitter: deterministic
        return EmulatorConfig(
            seed=0, chain=OpticalChain(noise_v=0.0), scope_noise_v=0.0, trigger_jitter_ps=0.0
        )

    def steps(out: Path, seed: int) -> list[str]:
        with open(out / "trials" / f"base-seed{seed}" / "episodes.csv", newline="") as f:
            return [(r["return"], r["steps"]) for r in csv.DictReader(f)]

    # Eq. (4) from the 64th transition (agent.batch 64): the group learns as each seed alone
    episodes, learning = 12, ["--set", "run.state_interval_s=60", "--set", "agent.batch=64"]
    with running_emulator(quiet()) as emu:
        group = sweep_args(emu, tmp_path / "group", trials=3, episodes=episodes)
        group += learning
        result = CliRunner().invoke(app, group)
        assert result.exit_code == 0, result.output
    with running_emulator(quiet()) as emu:
        alone = sweep_args(emu, tmp_path / "alone", trials=3, episodes=episodes)
        alone[alone.index("--lockstep") + 1] = "1"
        alone += learning
        result = CliRunner().invoke(app, alone)
        assert result.exit_code == 0, result.output
    for seed in range(3):  # segments 1 and 2 too: the guard leaves nothing of the others
        group_steps = steps(tmp_path / "group", seed)
        assert group_steps == steps(tmp_path / "alone", seed)
        assert sum(int(n) for _, n in group_steps) > 64 + 100  # learned for 100+ steps


def test_a_group_on_instruments_updates_on_one_numba_thread():
    """The round trip and the training loop take turns: Eq. (4) of an instrument group runs on
    one thread (OpenMP's would spin on the emulator's cores); a simulated group keeps its share."""
    import numba

    from labrl.recipe import load_recipe
    from labrl.sweep.trial import update_threads
    from labrl.trial import make_backend

    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)  # the worker's share: all cores
    before = numba.get_num_threads()
    instruments = make_backend(load_recipe(RECIPE), trial_seeds=[0, 1])  # not opened
    simulated = make_backend(load_recipe(LAB_CONFIGS / "cartpole_sim.yaml"), trial_seeds=[0, 1])
    with update_threads(instruments) as n:
        assert n == 1 == numba.get_num_threads()
    assert numba.get_num_threads() == before
    with update_threads(simulated) as n:
        assert n == before == numba.get_num_threads()


@pytest.mark.e2e
@pytest.mark.slow
def test_a_hang_up_of_the_terminal_leaves_the_group_resumable_and_the_output_off(tmp_path):
    """A closed terminal or dropped SSH session: SIGHUP to the sweep's process group. Its
    default action would end the sweep (which owns the instruments) with the AWG output
    on; labrl.signals answers it as a Ctrl-C: output off, records kept, exit 130."""
    import os

    out = tmp_path / "sweep"
    with running_emulator(EmulatorConfig(seed=3)) as emu:
        args = sweep_args(emu, out, trials=2, episodes=200)
        proc = subprocess.Popen(
            labrl_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            start_new_session=True,  # its own process group, as a terminal's job
        )  # fmt: skip
        dirs = [out / "trials" / f"base-seed{s}" for s in range(2)]
        try:
            wait_until_each_has(proc, dirs, episodes=2)
            assert emu.awg.channels[1].output
            n_sent = len(emu.awg.command_log)
            os.killpg(proc.pid, signal.SIGHUP)
            _, err = proc.communicate(timeout=90)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        assert proc.returncode == 130, err.decode()
        assert "run the same command to resume" in err.decode()
        assert not emu.awg.channels[1].output and emu.awg.run_state == 0
        after = emu.awg.command_log[n_sent:]
        # the step in flight, then the shutdown on the same session: no reconnect
        assert after[-5:] == [
            "OUTPut1:STATe OFF", "OUTPut2:STATe OFF", "AWGControl:STOP",
            "OUTPut1:STATe?", "OUTPut2:STATe?",
        ] and "*IDN?" not in after  # fmt: skip
    assert all(2 <= len(episodes_of(d)) < 200 for d in dirs)
