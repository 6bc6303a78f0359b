"""The ``sim`` backend: MZM ELM physics, noise, ADC, batching, state."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labrl.backend import get_backend
from labrl.errors import InputError
from labrl.recipe import load_recipe
from sim_backend.elm import SimBackend, adc_grid
from sim_backend.optics import model_phase, mzm_transmission, node_mean_lowpass


def sim(*overrides: str, seed: int = 0) -> SimBackend:
    recipe = load_recipe(None, list(overrides))
    return SimBackend.from_recipe(recipe, np.random.default_rng(seed))


CLEAN = ("backend.sim.noise_std=0", "backend.sim.adc_bits=null")


def test_registered_as_entry_point():
    assert get_backend("sim") is SimBackend


def test_noise_free_nodes_are_cos2_through_the_detector():
    u = np.random.default_rng(1).uniform(-3, 3, 600)
    v = sim(*CLEAN).respond(u)
    assert v.shape == (600,) and v.dtype == np.float32
    expected = node_mean_lowpass(mzm_transmission(model_phase(u)), 0.4e-9, 12e9)
    np.testing.assert_allclose(v, expected, atol=1e-6)
    # with infinite bandwidth it is cos^2 itself
    v_inf = sim(*CLEAN, "backend.sim.detector_bandwidth_hz=null").respond(u)
    np.testing.assert_allclose(v_inf, np.cos(math.pi / 4 * u - math.pi / 4) ** 2, atol=1e-6)


def test_finite_bandwidth_leaks_into_the_next_node():
    u = np.zeros(600)
    u[300:] = 1.0  # phase -pi/4 -> 0: transmission 0.5 -> 1
    v = sim(*CLEAN, "backend.sim.detector_bandwidth_hz=2e9").respond(u)
    assert v[299] == pytest.approx(0.5)
    assert 0.5 < v[300] < 0.99  # the edge is slowed
    assert v[310] == pytest.approx(1.0, abs=1e-4)


def test_measurement_noise_has_the_set_rms():
    u = np.zeros(600)
    b = sim("backend.sim.noise_std=0.02", "backend.sim.adc_bits=null")
    res = np.concatenate([b.respond(u) - 0.5 for _ in range(50)])
    assert res.std() == pytest.approx(0.02, rel=0.05)
    assert abs(res.mean()) < 0.002


def test_adc_quantises_to_its_levels_and_clips():
    u = np.linspace(-2, 2, 600)
    v = sim(
        "backend.sim.noise_std=0", "backend.sim.adc_bits=4", "backend.sim.detector_offset=0.3"
    ).respond(u)
    low, high = adc_grid(15, -0.1, 1.1)  # the range on a grid exact in float32
    step = (high - low) / 15
    assert abs(low - -0.1) < step and abs(high - 1.1) < step
    codes = (v - low) / step
    np.testing.assert_allclose(codes, np.round(codes), atol=1e-4)
    assert v.max() == pytest.approx(high, abs=1e-6)  # 1 + 0.3 clipped at the top of the range


def test_rng_state_round_trips():
    u = np.random.default_rng(2).uniform(-2, 2, 600)
    noisy = sim(seed=7)
    state = noisy.get_state()
    first = noisy.respond(u)
    noisy.set_state(state)
    np.testing.assert_array_equal(noisy.respond(u), first)
    assert not np.array_equal(noisy.respond(u), first)  # noise moves on


def group(seeds: list[int], *overrides: str) -> SimBackend:
    recipe = load_recipe(None, list(overrides))
    return SimBackend.from_recipe(recipe, [np.random.default_rng(s) for s in seeds])


def test_each_trial_of_a_group_is_its_seed_alone():
    """Row i has trial i's noise, from its own generator, past a noise block's end (64 inputs);
    a trial left out draws none; its state is a one-trial backend's."""
    seeds = [3, 4, 5]
    U = np.random.default_rng(2).uniform(-2, 2, (len(seeds), 600))
    together = group(seeds)
    alone = [sim(seed=s) for s in seeds]
    for step in range(70):
        active = [0, 2] if step == 30 else None  # trial 1 sits out one step
        got = together.respond_batch(U, active)
        for i, be in enumerate(alone):
            if active is None or i in active:
                np.testing.assert_array_equal(got[i], be.respond(U[i]))
    for i, be in enumerate(alone):
        a, b = together.get_state(i), be.get_state()
        assert a["rng"] == b["rng"] and a["noise_row"] == b["noise_row"]
        np.testing.assert_array_equal(a["noise_block"], b["noise_block"])
    with pytest.raises(InputError, match="one trial"):
        together.respond(U[0])
    with pytest.raises(InputError):
        together.respond_batch(U[:2])


def test_describe_names_model_and_settings():
    d = sim().describe()
    assert d["name"] == "sim" and d["deterministic"] is True and d["n_nodes"] == 600
    assert d["settings"]["noise_std"] == 0.02
