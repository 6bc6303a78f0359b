"""Many trials per round trip on awg-osc: B inputs in one waveform, one capture, B node vectors.

Against the emulator over loopback TCP (pyvisa-py). Segment independence is
measured, not assumed: changing trial j's input must move the other trials'
node states by less than the measurement noise, and a guard too short for
the detector (the negative control) must not pass the same test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.awg_osc import AwgOscBackend
from drivers.waveform import analyse_steps, settle_time
from labrl.errors import InputError
from labrl.recipe import validate_recipe
from sim_backend.emulator import EmulatorConfig, running_emulator
from sim_backend.optics import OpticalChain


def make_backend(emu, **section) -> AwgOscBackend:
    awg_osc = {
        "awg": {"resource": emu.awg_resource, "timeout_s": 1.0},
        "scope": {"resource": emu.scope_resource, "timeout_s": 1.0},
        "retry_delay_s": 0.01,
        **section,
    }
    recipe = validate_recipe(
        {"name": "test-multiplex", "backend": {"kind": "awg-osc", "awg_osc": awg_osc}}, "<test>"
    )
    backend = AwgOscBackend.from_recipe(recipe, np.random.default_rng(0))
    backend.warn_nominal = False
    return backend


def inputs(backend: AwgOscBackend, b: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.95, 0.95, (b, 600)) / backend.samples_per_u


def cos2(backend: AwgOscBackend, U: np.ndarray) -> np.ndarray:
    return np.cos((math.pi / 4) * U + backend.bias_phase_rad) ** 2


def crosstalk(backend: AwgOscBackend, U: np.ndarray, j: int, repeats: int):
    """Mean node shift of every trial when trial j's input is inverted; the node noise."""
    U2 = U.copy()
    U2[j] = -U2[j]
    a = np.stack([backend.respond_batch(U) for _ in range(repeats)])
    b = np.stack([backend.respond_batch(U2) for _ in range(repeats)])
    noise = float(np.sqrt(np.mean(a.var(axis=0, ddof=1))))  # one node, one capture
    return b.mean(axis=0) - a.mean(axis=0), noise


def test_one_round_trip_for_b_trials_and_nodes_follow_cos2(emu):
    with make_backend(emu) as backend:
        U = inputs(backend, 8)
        backend.respond_batch(U)  # lays the waveform out for 8 segments
        assert backend.capacity == 8 and backend.layout.segments == 8
        a0, s0 = len(emu.awg.command_log), len(emu.scope.command_log)
        V = backend.respond_batch(U)
        awg, scope = emu.awg.command_log[a0:], emu.scope.command_log[s0:]
        n = backend.layout.batch_len(8)
        assert awg == [
            f'WLISt:WAVeform:DATA "labrl_u",{backend.layout.data_start},{n},#<{n} float32>',
            "SYSTem:ERRor:NEXT?",
            "TRIGger:SEQuence:IMMediate ATRigger",
        ]
        assert scope.count("ACQuire:STATE ON") == 1 and scope.count("CURVe?") == 1
        assert scope.count("*OPC?") == 1
        assert V.shape == (8, 600)
        err = V - cos2(backend, U)
        assert np.sqrt(np.mean(err**2)) < 0.01  # the noise of one node, about 0.004
        # row i of the batch is what a one-trial step of input i gives
        single = backend.respond(U[5])
        assert np.sqrt(np.mean((single - V[5]) ** 2)) < 0.01
        assert backend.describe()["segments"] == 8
    assert not emu.awg.channels[1].output


def test_changing_one_trial_moves_the_others_by_less_than_the_noise(emu):
    with make_backend(emu) as backend:
        U = inputs(backend, 4, seed=1)
        shift, noise = crosstalk(backend, U, j=1, repeats=8)
        step = backend.step_response
        assert step is not None and step.guard_nodes >= 1
        assert step.node_noise == pytest.approx(noise, rel=0.3)  # what the guard was set for
        assert np.sqrt(np.mean(shift[1] ** 2)) > 0.3  # trial 1 itself changed
        for i in (0, 2, 3):
            # estimation noise of a mean shift over 8 + 8 captures: noise / 2
            assert np.sqrt(np.mean(shift[i] ** 2)) < 0.75 * noise, i
        # the nodes most exposed: the first ones after trial 1's segment
        assert np.abs(shift[2, :3]).max() < 2.5 * noise


def test_node_statistics_do_not_depend_on_the_segment_position(emu):
    """Every segment of ten, first to last, gives the mean and the noise of a one-trial step.

    The same input in all ten segments, 16 captures each way: a trial in a
    group sees what it sees alone but for the noise draws. A level error of
    a third of the node noise in any segment, or 10 % more noise, fails.
    """
    repeats = 16
    with make_backend(emu) as backend:
        u = inputs(backend, 1, seed=4)[0]
        alone = np.stack([backend.respond(u) for _ in range(repeats)])  # (R, N)
        group = np.stack([backend.respond_batch(np.tile(u, (10, 1))) for _ in range(repeats)])
    noise = float(np.sqrt(alone.var(axis=0, ddof=1).mean()))
    assert 0.002 < noise < 0.008  # one node, one capture: the emulator's 4 mV over 0.28 V
    for seg in range(10):
        nodes = group[:, seg]
        assert np.sqrt(nodes.var(axis=0, ddof=1).mean()) == pytest.approx(noise, rel=0.06), seg
        z = (nodes.mean(axis=0) - alone.mean(axis=0)) / (noise * math.sqrt(2 / repeats))
        assert np.sqrt(np.mean(z**2)) < 1.3, seg  # 1 when the means agree
        assert abs(z.mean()) < 0.5, seg  # no common level offset either


def test_guard_follows_a_slower_detector_and_a_short_guard_fails():
    chain = OpticalChain(detector_bandwidth_hz=1.5e9)
    with running_emulator(EmulatorConfig(seed=3, chain=chain)) as emu:
        with make_backend(emu, max_settle_ns=4.0) as backend:
            U = inputs(backend, 3, seed=2)
            shift, noise = crosstalk(backend, U, j=0, repeats=6)
            step = backend.step_response
            # 1.5 GHz: tau 106 ps; settling to a fraction of the noise takes several tau
            assert step.settle_ns > 0.4 and step.guard_nodes >= 2
            assert np.abs(shift[1, :3]).max() < 2.5 * noise
        with make_backend(emu, segment_guard_ns=0.0) as short:
            assert short.step_response is None  # given, not measured
            shift, noise = crosstalk(short, U, j=0, repeats=6)
            assert short.guard_nodes == 0
            assert np.abs(shift[1, 0]) > 5 * noise  # node 0 of trial 1 carries trial 0's tail


def test_active_rows_only_are_played(emu):
    with make_backend(emu) as backend:
        U = inputs(backend, 5, seed=4)
        backend.respond_batch(U)
        V = backend.respond_batch(U, active=[0, 3])
        assert backend.capacity == 5
        assert np.all(V[[1, 2, 4]] == 0)
        assert np.sqrt(np.mean((V[[0, 3]] - cos2(backend, U[[0, 3]])) ** 2)) < 0.01
        n = backend.layout.batch_len(2)  # two segments uploaded
        assert any(f",{n},#<{n} float32>" in c for c in emu.awg.command_log[-3:])


def test_b_over_the_recipe_limit_is_refused_before_anything_is_played(emu):
    with make_backend(emu, max_trials=4) as backend:
        backend.respond_batch(inputs(backend, 4))
        a0 = len(emu.awg.command_log)
        plays = emu.awg.plays
        with pytest.raises(InputError, match=r"5 trials .* backend\.awg_osc\.max_trials 4"):
            backend.respond_batch(inputs(backend, 5))
        assert emu.awg.command_log[a0:] == [] and emu.awg.plays == plays


@pytest.mark.parametrize(
    "limits, message",
    [
        ({"awg_length_max": 40_000}, r"LMAXimum\? is 40000 \(at most 6 trials\)"),
        ({"scope_record_max": 50_000}, r"scope record of 86000 points.*10000 to 50000|50000"),
    ],
)
def test_b_over_an_instrument_limit_is_refused_naming_it(limits, message):
    with running_emulator(EmulatorConfig(seed=0, **limits)) as emu, make_backend(emu) as backend:
        a0 = len(emu.awg.command_log)
        with pytest.raises(InputError, match=message) as info:
            backend.respond_batch(inputs(backend, 7))
        assert "nothing was sent to the AWG output" in str(info.value)
        # nothing went to the AWG: the waveform is unchanged, nothing played
        assert emu.awg.command_log[a0:] == []
        assert backend.capacity == 1
        backend.respond(inputs(backend, 1)[0])  # the one-trial waveform still works


def test_settle_time_and_step_analysis_on_synthetic_steps():
    tau, dt = 50e-12, 20e-12
    t = np.arange(200) * dt
    r = np.exp(-t / tau)  # a unit step's tail
    k = settle_time(r, 0.0, 1e-3, 14)
    # the mean of 14 samples from k on is below 1e-3; one sample earlier it is not
    assert np.mean(r[k : k + 14]) <= 1e-3 < np.mean(r[k - 1 : k + 13])
    assert settle_time(np.ones(50), 0.0, 0.1, 14) is None  # never settles
    # a square wave through the same low-pass, with noise: the analysis recovers it
    rng = np.random.default_rng(0)
    half, spn = 400, 20
    levels = np.tile([0.28, 0.0], 4)
    x = np.repeat(levels, half)
    y = np.empty_like(x)
    a = math.exp(-dt / tau)
    y[0] = x[0]
    for i in range(1, x.size):
        y[i] = a * y[i - 1] + (1 - a) * x[i]
    records = y + rng.normal(0, 0.004, (8, x.size))
    settled, noise_v, step_v = analyse_steps(records, half, spn, 14, 0.28, 0.5)
    assert noise_v == pytest.approx(0.004 / math.sqrt(14), rel=0.2)
    assert step_v == pytest.approx(0.28, rel=0.02)
    exact = settle_time(np.exp(-t / tau), 0.0, 0.5 * noise_v / 0.28, 14)
    assert abs(settled - exact) <= 2


def test_encoded_segments_are_the_layouts_samples_for_any_number_of_rows(emu):
    with make_backend(emu) as backend:
        U = inputs(backend, 4, seed=1) * 1.5  # some samples clipped
        backend.respond_batch(U)
        lay = backend.layout
        for k in (4, 1, 3):  # fewer rows after more: nothing of the earlier rows remains
            data, clipped = backend.encode_batch(U[:k])
            x = U[:k] * backend.samples_per_u
            want = lay.batch_samples(np.repeat(np.clip(x, -1, 1), backend.awg_spn, axis=1))
            assert data.dtype == np.float32 and np.array_equal(data, want)
            assert clipped == np.count_nonzero(np.abs(x) > 1) * backend.awg_spn > 0
