"""Eq. (1): normalisation bounds, the input mask and the masked input."""

from __future__ import annotations

import numpy as np
import pytest

from labrl.encoding import InputEncoder, make_mask, observation_bounds
from labrl.errors import InputError


def test_builtin_bounds_for_the_papers_tasks():
    inf = np.inf
    low, high = observation_bounds("CartPole-v0", [-4.8, -inf, -0.42, -inf], [4.8, inf, 0.42, inf])
    assert low.tolist() == [-2.4, -3.0, -0.2095, -3.5] and high.tolist() == [2.4, 3.0, 0.2095, 3.5]
    low, high = observation_bounds("MountainCar-v0", [-1.2, -0.07], [0.6, 0.07])
    assert low.tolist() == [-1.2, -0.07] and high.tolist() == [0.6, 0.07]


def test_other_tasks_use_recipe_or_finite_space():
    low, high = observation_bounds("Acrobot-v1", [-1, -2], [1, 2])
    assert high.tolist() == [1, 2]
    low, high = observation_bounds("X-v0", [-np.inf], [np.inf], [-5.0], [5.0])
    assert (low[0], high[0]) == (-5.0, 5.0)
    with pytest.raises(InputError, match=r"unbounded observation elements \[1\]"):
        observation_bounds("X-v0", [0, -np.inf], [1, np.inf])
    with pytest.raises(InputError, match="has 2 observation elements, the recipe gives 1"):
        observation_bounds("X-v0", [0, 0], [1, 1], [0.0], [1.0])


def test_mask_is_uniform_in_minus_one_one_and_seeded():
    m = make_mask(4, 600, seed=3)
    assert m.shape == (5, 600)
    assert m.min() >= -1 and m.max() <= 1 and abs(m.mean()) < 0.05
    assert np.array_equal(m, make_mask(4, 600, seed=3))
    assert not np.array_equal(m, make_mask(4, 600, seed=4))


def test_encode_is_eq1():
    rng = np.random.default_rng(0)
    mask = make_mask(2, 50, seed=1)
    low, high = np.array([-1.2, -0.07]), np.array([0.6, 0.07])
    enc = InputEncoder(mask, input_scale=0.6, input_bias=0.8, low=low, high=high)
    obs = np.array([-0.5, 0.01])
    s = 2 * (obs - low) / (high - low) - 1
    expected = np.concatenate([0.6 * s, [0.8]]) @ mask
    assert np.allclose(enc.encode(obs), expected)
    batch = rng.uniform(low, high, size=(7, 2))
    assert np.allclose(enc.encode_batch(batch), np.stack([enc.encode(o) for o in batch]))


def test_encode_clips_out_of_bounds_and_bias_alone_at_zero_scale():
    mask = make_mask(1, 10, seed=0)
    enc = InputEncoder(mask, 1.0, 0.5, np.array([0.0]), np.array([1.0]))
    assert np.allclose(enc.encode(np.array([7.0])), enc.encode(np.array([1.0])))
    zero = InputEncoder(mask, 0.0, 0.5, np.array([0.0]), np.array([1.0]))
    assert np.allclose(zero.encode(np.array([0.3])), 0.5 * mask[1])


def test_null_mask_seed_draws_one_mask_per_run_seed():
    """reservoir.mask_seed null: the mask follows run.seed; an integer fixes it for every seed."""
    from labrl.loop import make_encoder
    from labrl.recipe import load_recipe
    from labrl.task import make_env

    def mask(*overrides: str) -> np.ndarray:
        recipe = load_recipe(None, list(overrides))
        env = make_env(recipe)
        try:
            return make_encoder(recipe, env).mask
        finally:
            env.close()

    per_seed = [mask("reservoir.mask_seed=null", f"run.seed={s}") for s in (0, 1, 0)]
    assert not np.array_equal(per_seed[0], per_seed[1])
    assert np.array_equal(per_seed[0], per_seed[2])
    assert not np.array_equal(per_seed[0], mask("run.seed=0"))  # not mask_seed 0's mask
    fixed = [mask("reservoir.mask_seed=3", f"run.seed={s}") for s in (0, 1)]
    assert np.array_equal(fixed[0], fixed[1])
    assert np.array_equal(fixed[0], make_mask(fixed[0].shape[0] - 1, fixed[0].shape[1], 3))


def test_bound_errors_name_the_source_and_key():
    from labrl.errors import RecipeError

    with pytest.raises(RecipeError) as e:
        observation_bounds("X-v0", [0, 0], [1, 1], [0.0], [1.0], source="lab.yaml")
    assert (e.value.source, e.value.key) == ("lab.yaml", "env.obs_low")
    with pytest.raises(RecipeError, match=r"recipe's bounds of element 1 must be finite"):
        observation_bounds("X-v0", [0, 0], [1, 1], [0.0, 0.0], [1.0, float("nan")])
    with pytest.raises(RecipeError, match=r"element 0 must be finite with high > low"):
        observation_bounds("X-v0", [0, 0], [1, 1], [2.0, 0.0], [1.0, 1.0])


def test_a_space_element_without_range_is_refused():
    """low == high in the observation space would divide by zero in the normalisation."""
    with pytest.raises(InputError, match=r"X-v0's observation space bounds of element 1"):
        observation_bounds("X-v0", [0.0, 3.0], [1.0, 3.0])
