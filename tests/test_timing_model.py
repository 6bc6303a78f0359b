"""The emulator's instrument timing model and its reproducible noise.

Costs are measured in wall time over loopback TCP (pyvisa-py): each must be
at least what the profile says, grow with the bytes moved, and stay near it
(the emulator's own work counts towards a cost, it is not added to it).
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from drivers.awg70002a import AWG70002A
from labrl.cli import app
from sim_backend.emulator import EmulatorConfig, TimingProfile, running_emulator, timing_profile
from tests.conftest import LAB_CONFIGS, emulator_addresses, only_run_dir

#: Large, round costs so that a loaded machine cannot blur them.
SLOW = TimingProfile(
    "slow",
    message_latency_s=0.01,
    link_bytes_per_s=1e6,
    awg_commit_s=0.05,
    awg_commit_per_sample_s=1e-6,
    scope_rearm_s=0.03,
    scope_record_s=0.02,
    scope_record_per_sample_s=1e-6,
)


def test_profiles_are_named_and_validated():
    assert timing_profile("none").active is False
    assert timing_profile("lan").active and timing_profile("paper").active
    with pytest.raises(ValueError, match="unknown timing profile 'wan'.*none, lan, paper"):
        timing_profile("wan")
    with pytest.raises(ValueError, match="awg_commit_s must be >= 0"):
        TimingProfile("bad", awg_commit_s=-1.0)


def timed_upload(awg: AWG70002A, samples: int) -> float:
    x = np.zeros(samples, dtype=np.float32)
    t0 = time.perf_counter()
    awg.upload_waveform("w", x)  # the data block, then SYSTem:ERRor:NEXT? (a round trip)
    return time.perf_counter() - t0


def test_a_data_write_costs_latency_transfer_and_commit_and_grows_with_samples():
    with running_emulator(EmulatorConfig(timing=SLOW)) as emu:
        awg = AWG70002A(emu.awg_resource, timeout_s=5.0)
        awg.open()
        try:
            awg.new_waveform("w", 20_000)
            small, large = timed_upload(awg, 1_000), timed_upload(awg, 20_000)
        finally:
            awg.close()

    def expected(n: int) -> float:
        # two messages; the block's bytes over the link; the commit
        return 2 * 0.01 + (4 * n + 40) / 1e6 + 0.05 + n * 1e-6

    assert expected(1_000) <= small < expected(1_000) + 0.05
    assert expected(20_000) <= large < expected(20_000) + 0.08
    assert large - small == pytest.approx(expected(20_000) - expected(1_000), abs=0.04)


def test_a_step_pays_for_a_longer_waveform_and_record():
    from tests.test_multiplex import inputs, make_backend

    emulator = running_emulator(EmulatorConfig(timing=SLOW))
    with emulator as emu, make_backend(emu, segment_guard_ns=0.4) as backend:
        t0 = time.perf_counter()
        backend.respond(inputs(backend, 1)[0])
        one = time.perf_counter() - t0
        U = inputs(backend, 4)
        backend.respond_batch(U)  # lays the waveform out for 4
        t0 = time.perf_counter()
        backend.respond_batch(U)
        four = time.perf_counter() - t0
        record = backend.record_length
    # the fixed costs once: commit, re-arm, record preparation, a dozen messages
    assert one > 0.05 + 0.03 + 0.02
    # 3 more segments: 3 x 6,010 AWG samples (4 bytes and 1 us each), about 3 x 12,000
    # scope points (1 byte and 1 us each) more
    extra = 3 * 6010 * (4e-6 + 1e-6)
    assert four - one > 0.8 * extra
    assert record > 4 * 12_000


def runs_against(emu, tmp_path: Path, tag: str, seed: int) -> list[dict[str, str]]:
    out = tmp_path / tag
    args = ["run", str(LAB_CONFIGS / "cartpole_awg_osc.yaml"), *emulator_addresses(emu)]
    args += ["--episodes", "3", "--seed", str(seed), "--quiet", "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    with open(only_run_dir(out) / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    keep = ("episode", "return", "steps", "epsilon", "train_return")
    return [{k: r[k] for k in keep if k in r} for r in rows]


def test_two_runs_with_the_same_seeds_give_the_same_episodes(tmp_path):
    with running_emulator(EmulatorConfig(seed=7)) as emu:
        first = runs_against(emu, tmp_path, "a", seed=3)
        second = runs_against(emu, tmp_path, "b", seed=3)
        other = runs_against(emu, tmp_path, "c", seed=4)
    with running_emulator(EmulatorConfig(seed=7)) as emu:
        fresh = runs_against(emu, tmp_path, "d", seed=3)
    assert first == second == fresh
    assert other != first  # the run's seed still matters


def test_another_emulator_seed_gives_other_node_noise():
    from tests.test_multiplex import inputs, make_backend

    nodes = []
    for seed in (1, 1, 2):
        with running_emulator(EmulatorConfig(seed=seed)) as emu, make_backend(emu) as backend:
            nodes.append(backend.respond(inputs(backend, 1)[0]))
    assert np.array_equal(nodes[0], nodes[1])
    assert not np.array_equal(nodes[0], nodes[2])


@pytest.mark.parametrize("command", [["emulate"], ["bench", "--backend", "awg-osc"]])
def test_an_unknown_timing_profile_exits_2_with_one_line(command):
    result = CliRunner().invoke(app, [*command, "--timing", "wan"])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "--timing 'wan': expected" in lines[0] and "paper" in lines[0]


def test_labrl_emulate_serves_the_profile_and_the_seed_it_is_given():
    import os
    import selectors
    import signal
    import subprocess

    from tests.conftest import labrl_cmd

    proc = subprocess.Popen(
        labrl_cmd("emulate", "--timing", "paper", "--seed", "5", "--fault", "no-trigger"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        text, deadline = "", time.monotonic() + 60
        while "scope.resource=" not in text and time.monotonic() < deadline:
            if sel.select(timeout=0.2):
                text += os.read(proc.stdout.fileno(), 4096).decode()
        assert "timing: paper, seed: 5" in text and "fault: no-trigger" in text
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
