"""The ``dde`` backend: Eq. (5)-(6) physics, settings validation, state and batches."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from labrl import state_file
from labrl.backend import get_backend
from labrl.errors import InputError, RecipeError
from labrl.recipe import load_recipe, validate_recipe
from sim_backend.dde import DdeBackend
from sim_backend.dde_kernels import cos2_array

N = 600


def make(seed: int = 0, reservoir: dict | None = None, **dde) -> DdeBackend:
    """A dde backend built the way the loop builds it: from a validated recipe."""
    data = {"backend": {"kind": "dde", "dde": dde}}
    if reservoir:
        data["reservoir"] = reservoir
    recipe = validate_recipe(data, "<test>")
    return DdeBackend.from_recipe(recipe, np.random.default_rng(seed))


def make_group(seeds: list[int], **dde) -> DdeBackend:
    """A dde backend for one trial per seed, as the loop builds it for a lockstep group."""
    recipe = validate_recipe({"backend": {"kind": "dde", "dde": dde}}, "<test>")
    return DdeBackend.from_recipe(recipe, [np.random.default_rng(s) for s in seeds])


def masked_inputs(n: int, seed: int = 5, mu: float = 0.6, b: float = 0.8) -> np.ndarray:
    """n inputs of Eq. (1) for random 4-element states: (n, N)."""
    rng = np.random.default_rng(seed)
    mask = rng.uniform(-1, 1, (5, N))
    states = rng.uniform(-1, 1, (n, 4))
    return mu * states @ mask[:4] + b * mask[4]


def run(be: DdeBackend, inputs: np.ndarray) -> np.ndarray:
    return np.array([be.respond(u) for u in inputs])


# -- an independent reference: classical RK4 on the full system ----------------


@njit(cache=True)
def rk4_reference(u, spn, theta_ns, delay_steps, tau_l, tau_h, kappa, beta, phi0):
    """x at the end of every node, RK4 at step theta/spn from rest (delay = whole steps).

    The delayed x at RK4's half steps is the cubic (4-point) interpolation
    of the stored grid: no shared code with the exact-step integrator.
    """
    n_in, n = u.shape
    h = theta_ns / spn
    total = n_in * n * spn
    pad = delay_steps + 2
    x = np.zeros(total + pad + 2)
    y = beta * math.cos(phi0) ** 2
    eps = tau_l / tau_h
    ends = np.empty((n_in, n))
    for k in range(total):
        i = pad + k
        p = (math.pi / 4) * u[k // (n * spn), (k // spn) % n] + phi0
        xd0 = x[i - delay_steps]
        xd1 = x[i + 1 - delay_steps]
        xdm = (9 * (xd0 + xd1) - x[i - 1 - delay_steps] - x[i + 2 - delay_steps]) / 16
        f0 = beta * math.cos(kappa * xd0 + p) ** 2
        fm = beta * math.cos(kappa * xdm + p) ** 2
        f1 = beta * math.cos(kappa * xd1 + p) ** 2
        x1 = x[i]
        k1x, k1y = (-(1 + eps) * x1 - y + f0) / tau_l, x1 / tau_h
        x2, y2 = x1 + 0.5 * h * k1x, y + 0.5 * h * k1y
        k2x, k2y = (-(1 + eps) * x2 - y2 + fm) / tau_l, x2 / tau_h
        x3, y3 = x1 + 0.5 * h * k2x, y + 0.5 * h * k2y
        k3x, k3y = (-(1 + eps) * x3 - y3 + fm) / tau_l, x3 / tau_h
        x4, y4 = x1 + h * k3x, y + h * k3y
        k4x, k4y = (-(1 + eps) * x4 - y4 + f1) / tau_l, x4 / tau_h
        x[i + 1] = x1 + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        y = y + h / 6 * (k1y + 2 * k2y + 2 * k3y + k4y)
        if (k + 1) % spn == 0:
            ends[k // (n * spn), (k // spn) % n] = x[i + 1]
    return ends


def test_cos2_matches_libm():
    a = np.linspace(-40, 40, 400_001)
    assert np.abs(cos2_array(a) - np.cos(a) ** 2).max() < 2e-15


# -- convergence -----------------------------------------------------------------


def test_end_sampling_converges_to_independent_rk4():
    """samples_per_node 8 ('end') is within 3e-3 of RK4 at 256 (node states ~0.5).

    Measured: 8 -> 2.3e-3, 256 -> 5e-4 against RK4 at 256 over 6 inputs, so
    the exact-step scheme converges to the same solution as RK4.
    """
    inputs = masked_inputs(4)
    be8 = make(samples_per_node=8, node_sampling="end")
    ref = rk4_reference(
        inputs, 256, 0.4, 599 * 256, be8.tau_l_ns, be8.tau_h_ns, 0.9, 1.0, -math.pi / 4
    )
    v8 = run(be8, inputs)
    v64 = run(make(samples_per_node=64, node_sampling="end"), inputs)
    assert np.abs(ref).max() > 0.3  # the test drives the reservoir hard
    assert np.abs(v8 - ref).max() < 3e-3
    assert np.abs(v64 - ref).max() < 1e-3
    assert np.abs(v64 - ref).max() < np.abs(v8 - ref).max()


def test_end_sampling_converges_with_step():
    """'end' at 8 samples per node within 2e-3 of 64 (measured 1.0e-3) over 20 inputs."""
    inputs = masked_inputs(20)
    v8 = run(make(samples_per_node=8, node_sampling="end"), inputs)
    v16 = run(make(samples_per_node=16, node_sampling="end"), inputs)
    v64 = run(make(samples_per_node=64, node_sampling="end"), inputs)
    e8, e16 = np.abs(v8 - v64).max(), np.abs(v16 - v64).max()
    assert e8 < 2e-3
    assert e16 < e8 / 2  # at least first order; measured ~3x per halving


def test_mean_sampling_converges_with_step():
    """'mean' carries the first-order-hold error of each node's fast first step.

    Measured against 64 over 20 inputs: 8 -> max 0.029, mean 0.0056;
    16 -> max 0.0087; 32 -> max 0.0019 (second order).
    """
    inputs = masked_inputs(20)
    v8 = run(make(samples_per_node=8, node_sampling="mean"), inputs)
    v16 = run(make(samples_per_node=16, node_sampling="mean"), inputs)
    v64 = run(make(samples_per_node=64, node_sampling="mean"), inputs)
    e8, e16 = np.abs(v8 - v64), np.abs(v16 - v64)
    assert e8.max() < 0.04 and e8.mean() < 0.008
    assert e16.max() < e8.max() / 2.5


# -- dynamics ----------------------------------------------------------------------


def kick_then_free(kappa: float, n_free: int) -> np.ndarray:
    """One random input, then u = 0 for n_free inputs; node states per input."""
    be = make(feedback_strength=kappa)
    be.respond(masked_inputs(1)[0])
    return run(be, np.zeros((n_free, N)))


def test_below_bifurcation_perturbation_decays():
    v = kick_then_free(0.9, 120)
    amp = np.abs(v).max(axis=1)
    assert amp[0] > 0.05
    assert amp[-1] < 1e-4 * amp[0]
    assert np.all(np.diff(amp[10:]) < 0)  # a steady decay, no oscillation left


def test_above_bifurcation_oscillates_on_its_own():
    v = kick_then_free(1.2, 120)
    amp = np.abs(v).max(axis=1)
    assert amp[-1] > 0.1  # self-sustained: no input for 120 x 240 ns
    assert amp[-20:].min() > 0.5 * amp[-20:].max()  # a steady oscillation, not a decay
    assert np.std(v[-1]) > 0.03


def test_consistency_from_two_initial_histories():
    """kappa < 1, no noise: the same drive gives the same nodes from any history."""
    a, b = make(), make()
    run(a, masked_inputs(3, seed=1))  # two different pasts
    run(b, 2.0 * masked_inputs(7, seed=2))
    drive = masked_inputs(150, seed=3)
    va, vb = run(a, drive), run(b, drive)
    assert np.abs(va[0] - vb[0]).max() > 1e-2  # the histories do differ at first
    assert np.abs(va[-1] - vb[-1]).max() < 1e-8


def test_no_feedback_constant_input_decays_to_zero():
    """kappa = 0: the high-pass (0.625 MHz) removes the DC of a constant drive."""
    be = make(feedback_strength=0.0)
    u = np.full(N, 0.7)
    v = run(be, np.tile(u, (30, 1)))
    assert np.abs(v[0]).max() > 0.1  # the step goes through at first
    assert np.abs(v[-1]).max() < 1e-6
    assert be.get_state()["y"] == pytest.approx(math.cos(math.pi / 4 * 0.7 - math.pi / 4) ** 2)


def test_rest_is_a_fixed_point():
    """Rest (x = 0, y = beta cos^2 phi0) stays put up to rounding with u = 0."""
    be = make()
    assert np.abs(run(be, np.zeros((3, N)))).max() < 1e-13


# -- noise ---------------------------------------------------------------------------


@pytest.mark.parametrize("spn", [4, 16])
def test_noise_integrated_independently_of_step(spn):
    """Stationary std of x from xi alone matches the Lyapunov value at any step size."""
    be = make(
        seed=3,
        feedback_strength=0.0,
        noise_strength=1e-5,
        samples_per_node=spn,
        node_sampling="end",
    )
    run(be, np.zeros((2, N)))
    v = run(be, np.zeros((6, N)))
    expected = be.describe()["physics"]["noise_x_std"]
    assert expected == pytest.approx(math.sqrt(1e-5 / (2 * be.tau_l_ns)), rel=1e-3)
    assert np.std(v) == pytest.approx(expected, rel=0.05)


def test_noise_is_seeded_and_mean_sampling_averages_it():
    a = run(make(seed=1, noise_strength=1e-5, node_sampling="end"), np.zeros((2, N)))
    b = run(make(seed=1, noise_strength=1e-5, node_sampling="end"), np.zeros((2, N)))
    c = run(make(seed=2, noise_strength=1e-5, node_sampling="end"), np.zeros((2, N)))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    m = run(make(seed=1, noise_strength=1e-5, node_sampling="mean"), np.zeros((4, N)))
    # The node mean over theta = 31 tau_L averages the noise down by about sqrt(31 / 2).
    assert np.std(m) < 0.4 * np.std(a)


# -- settings ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("dde", "reservoir", "key", "words"),
    [
        ({"delay_ns": 300.0}, None, "backend.dde.delay_ns", "at most T_m"),
        ({"delay_ns": 100.0}, {"nodes": 200}, "backend.dde.delay_ns", "at most T_m"),
        ({"delay_ns": 0.0}, None, "backend.dde.delay_ns", "greater than 0"),
        ({"delay_ns": 0.01}, None, "backend.dde.delay_ns", "at least one integration step"),
        ({"samples_per_node": 0}, None, "backend.dde.samples_per_node", "greater than or equal"),
        ({"samples_per_node": 2.5}, None, "backend.dde.samples_per_node", "integer"),
        ({"lowpass_hz": -1.0}, None, "backend.dde.lowpass_hz", "greater than 0"),
        ({"highpass_hz": 2e10}, None, "backend.dde.highpass_hz", "below lowpass_hz"),
        ({"noise_strength": -1e-6}, None, "backend.dde.noise_strength", "greater than or equal"),
        ({"node_sampling": "middle"}, None, "backend.dde.node_sampling", "'mean' or 'end'"),
        ({"reset_mode": "never"}, None, "backend.dde.reset_mode", "'keep' or 'rest'"),
        ({"feedback_strength": float("nan")}, None, "backend.dde.feedback_strength", "finite"),
        ({"kappa": 0.9}, None, "backend.dde.kappa", "unknown key"),
    ],
)
def test_bad_settings_are_recipe_errors(dde, reservoir, key, words):
    data = {"backend": {"kind": "dde", "dde": dde}}
    if reservoir:
        data["reservoir"] = reservoir
    with pytest.raises(RecipeError) as info:
        validate_recipe(data, "lab.yaml")
    assert info.value.key == key
    assert info.value.source == "lab.yaml"
    assert words in info.value.message


def test_delay_equal_to_input_period_is_allowed():
    be = make(delay_ns=240.0)
    assert be.di == 4800 and be.frac == 0.0
    assert be.respond(masked_inputs(1)[0]).shape == (N,)


def test_delay_off_the_step_grid_converges():
    """A delay between grid points (interpolated) converges like one on the grid.

    239.61 ns is 0.2 steps off the grid at 8 samples per node and 0.8 at 32;
    measured against 64 (also off-grid): 2.1e-3 and 5e-5.
    """
    inputs = masked_inputs(10)
    end = {"delay_ns": 239.61, "node_sampling": "end"}
    ref = run(make(samples_per_node=64, **end), inputs)
    b8, b32 = make(**end), make(samples_per_node=32, **end)
    assert b8.frac == pytest.approx(0.2) and b32.frac == pytest.approx(0.8)
    assert np.abs(run(b8, inputs) - ref).max() < 4e-3
    assert np.abs(run(b32, inputs) - ref).max() < 2e-4


def test_recipes_validate():
    for name, env_id in [("cartpole_dde", "CartPole-v0"), ("mountaincar_dde", "MountainCar-v0")]:
        recipe = load_recipe(f"lab_configs/{name}.yaml")
        assert recipe.env.id == env_id and recipe.backend.kind == "dde"
        s = recipe.backend_settings()
        assert (s.feedback_strength, s.delay_ns, s.samples_per_node) == (0.9, 239.6, 8)
        assert (recipe.reservoir.input_scale, recipe.reservoir.input_bias) == (0.6, 0.8)


def test_set_override_reaches_the_backend():
    recipe = load_recipe("lab_configs/cartpole_dde.yaml", ["backend.dde.feedback_strength=0"])
    assert recipe.backend_settings().feedback_strength == 0.0
    with pytest.raises(RecipeError) as info:
        load_recipe("lab_configs/cartpole_dde.yaml", ["backend.dde.delay_ns=241"])
    assert info.value.source == "--set backend.dde.delay_ns"


def test_registered_and_described():
    assert get_backend("dde") is DdeBackend
    d = make().describe()
    assert d["name"] == "dde" and d["settings"]["feedback_strength"] == 0.9
    phys = d["physics"]
    assert phys["tau_l_ns"] == pytest.approx(1e9 / (2 * math.pi * 12.5e9))
    assert phys["delay_mismatch_ns"] == pytest.approx(0.4)
    assert phys["steps_per_input"] == 4800


def test_wrong_input_shape_is_an_input_error():
    be = make()
    with pytest.raises(InputError):
        be.respond(np.zeros(599))
    with pytest.raises(InputError):
        be.respond_batch(np.zeros(N))
    with pytest.raises(InputError):  # one row per trial
        be.respond_batch(np.zeros((2, N)))
    with pytest.raises(InputError, match="one trial"):
        make_group([0, 1]).respond(np.zeros(N))


# -- state and episodes --------------------------------------------------------------


def test_state_round_trip_continues_bit_for_bit():
    a = make(seed=4, noise_strength=1e-6, delay_ns=239.63)
    inputs = masked_inputs(8)
    run(a, inputs[:3])
    state = state_file.decode(*state_file.encode(a.get_state()))
    cont = run(a, inputs[3:])

    b = make(seed=99, noise_strength=1e-6, delay_ns=239.63)
    b.set_state(state)
    assert np.array_equal(run(b, inputs[3:]), cont)


def test_a_trials_state_moves_between_a_group_and_a_single_backend():
    """Trial 1 of a group saved, restored alone (and back into another group's trial 2)."""
    noisy = {"noise_strength": 1e-6, "delay_ns": 239.63}
    inputs = masked_inputs(9, seed=3)
    group = make_group([5, 6, 7], **noisy)
    for k in range(4):
        group.respond_batch(inputs[k : k + 3])
    state = state_file.decode(*state_file.encode(group.get_state(1)))
    cont = np.stack([group.respond_batch(inputs[k : k + 3]) for k in range(4, 6)])[:, 1]

    alone = make(seed=0, **noisy)
    alone.set_state(state)
    assert np.array_equal(run(alone, inputs[5:7]), cont)

    other = make_group([1, 2, 3], **noisy)
    other.respond_batch(inputs[:3])  # a different past, at another ring index
    other.set_state(state, 2)
    got = np.stack([other.respond_batch(np.stack([inputs[0], inputs[1], inputs[k + 1]]))
                    for k in range(4, 6)])  # fmt: skip
    assert np.array_equal(got[:, 2], cont)


def test_state_from_other_settings_is_rejected():
    state = make(delay_ns=200.0).get_state()
    with pytest.raises(InputError):
        make().set_state(state)


def test_reset_modes():
    inputs = masked_inputs(3)
    keep, rest, fresh = make(), make(reset_mode="rest"), make()
    for be in (keep, rest):
        run(be, inputs)
        be.reset()
    first_fresh = fresh.respond(inputs[0])
    assert np.array_equal(rest.respond(inputs[0]), first_fresh)
    assert not np.allclose(keep.respond(inputs[0]), first_fresh)


# -- trials --------------------------------------------------------------------------


@pytest.mark.parametrize("n_trials", [3, 8])
def test_each_trial_of_a_group_is_its_seed_alone(n_trials):
    """Row i: trial i's input, trial i's noise (its own generator), its own episode starts."""
    noisy = {"noise_strength": 1e-6, "reset_mode": "rest"}
    drives = [masked_inputs(5, seed=10 + i) for i in range(n_trials)]
    seeds = [20 + i for i in range(n_trials)]
    group = make_group(seeds, **noisy)
    got = []
    for t in range(5):
        if t == 3:
            group.reset([1])  # an episode start of trial 1 only
        got.append(group.respond_batch(np.stack([d[t] for d in drives])))
    got = np.stack(got)
    for i, d in enumerate(drives):
        alone = make(seed=seeds[i], **noisy)
        single = []
        for t in range(5):
            if t == 3 and i == 1:
                alone.reset()
            single.append(alone.respond(d[t]))
        assert np.array_equal(got[:, i], np.stack(single)), i


def test_trials_left_out_draw_no_noise():
    noisy = {"noise_strength": 1e-6}
    u = masked_inputs(3)
    group, alone = make_group([1, 2, 3], **noisy), make(seed=2, **noisy)
    before = group.get_state(0)["rng"]
    out = group.respond_batch(u, active=[1, 2])
    assert group.get_state(0)["rng"] == before  # trial 0 sat out
    assert np.array_equal(out[1], alone.respond(u[1]))
