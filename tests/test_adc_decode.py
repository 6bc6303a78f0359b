"""``sim``'s ADC levels are exactly affine in float32; the update decodes codes with one
multiply-add and gives the float32 memory's weights bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from labrl.features import NodeFeatures
from labrl.replay import ReplayBank, affine_levels
from labrl.update_kernel import node_row, options, sequential_update_many
from sim_backend.elm import adc_grid, adc_output_levels

#: float32(c * step + low) computed in float64: the same range, not affine in float32.
TABLE = (np.arange(256) * (1.2 / 255) - 0.1).astype(np.float32)


@pytest.mark.parametrize(("bits", "low", "high"), [(8, -0.1, 1.1), (4, -0.1, 1.1), (8, -1, 1)])
def test_adc_levels_are_integers_times_the_step(bits, low, high):
    levels = adc_output_levels(bits, low, high)
    n = (1 << bits) - 1
    step = (high - low) / n
    grid_low, grid_high = adc_grid(n, low, high)
    assert abs(grid_low - low) < step and abs(grid_high - high) < step
    exact = affine_levels(levels)
    assert exact is not None
    lo, st = (np.float64(x) for x in exact[0])
    assert (np.float64(levels) - lo) / st == pytest.approx(np.arange(n + 1), abs=0)
    k = lo / st
    assert k == round(k)  # low is an integer multiple of the step


def test_the_float64_table_is_not_affine_and_keeps_the_table_decode():
    assert affine_levels(TABLE) is None
    assert ReplayBank(1, 10, 4, TABLE).kernel_levels.shape == (256,)
    assert ReplayBank(1, 10, 4, adc_output_levels(8)).kernel_levels.shape == (1, 2)
    assert ReplayBank(1, 10, 4).kernel_levels.shape == (1,)  # float32: unused


def banks(levels, rng, n_trials=2, memory=60, n=600, n_actions=3):
    """The same transitions stored as codes into ``levels`` and as float32."""
    codes, floats = ReplayBank(n_trials, memory, n, levels), ReplayBank(n_trials, memory, n)
    for mc, mf in zip(codes.memories(), floats.memories(), strict=True):
        v = levels[rng.integers(0, levels.size, n)]
        for k in range(memory + 15):
            v_next = levels[rng.integers(0, levels.size, n)]
            a, r, done = int(rng.integers(n_actions)), -float(rng.random() < 0.1), k % 9 == 8
            mc.add(v, a, r, v_next, done)
            mf.add(v, a, r, v_next, done)
            v = levels[rng.integers(0, levels.size, n)] if done else v_next
    assert codes.codes and not floats.codes
    return codes, floats


def test_node_row_decodes_exactly_compiled_and_not():
    rng = np.random.default_rng(3)
    for levels in (adc_output_levels(8), TABLE):
        codes, floats = banks(levels, rng, n_trials=1, memory=20, n=37)
        nodes, kernel_levels = codes.arrays()[:2]
        out = np.zeros(37, np.float32)
        for slot in range(codes.n_chain):
            got = node_row(nodes[0], kernel_levels, slot, out)
            assert np.array_equal(got.view(np.int32), floats.nodes[0, slot].view(np.int32))


@pytest.mark.parametrize("n_actions", [2, 3, 4])
@pytest.mark.parametrize("general", [False, True], ids=["plain", "features"])
def test_codes_decoded_affinely_give_the_float32_weights(n_actions, general):
    rng = np.random.default_rng(n_actions)
    codes, floats = banks(adc_output_levels(8), rng, n_actions=n_actions)
    w = rng.uniform(-0.1, 0.1, (2, n_actions, 600 + general)).astype(np.float32)
    got, expected = w.copy(), w.copy()
    features = NodeFeatures(center=np.full(600, 0.4, np.float32), bias=True)
    c, s = features.kernel_arrays(600)
    kw = {"center": np.stack([c, c]), "scale": np.stack([s, s]), "bias": True} if general else {}
    opts_c, opts_f = options(got, **kw), options(expected, **kw)
    for _ in range(30):
        idx = rng.integers(0, 60, (2, 64))
        sequential_update_many(got, codes.arrays(), idx, np.arange(2), 4e-4, 0.995, opts_c)
        sequential_update_many(expected, floats.arrays(), idx, np.arange(2), 4e-4, 0.995, opts_f)
    assert np.abs(got - w).max() > 1e-3  # it did move
    assert np.array_equal(got.view(np.int32), expected.view(np.int32))
