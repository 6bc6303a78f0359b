"""The centred readout (``agent.readout``): the probe, its records, resume and evaluation."""

from __future__ import annotations

import numpy as np
import pytest

import labrl.trial as trial_module
from labrl.errors import InputError
from labrl.loop import Seeds, evaluate, make_backend, make_encoder, train
from labrl.readout import READOUT_FILE, load_center, measure_centers, probe_inputs
from labrl.recipe import load_recipe
from labrl.runs import RunDirectory
from labrl.task import make_env
from tests.conftest import QUICK, only_run_dir, run_labrl

SHORT = ["backend.sim.noise_std=0.02", "run.state_interval_s=0", "agent.batch=32"]


def centred_recipe(*extra: str):
    return load_recipe(None, [*SHORT, "agent.readout=centered", *extra])


def test_probe_measures_each_node_mean_and_leaves_the_reservoir_as_it_found_it():
    recipe = centred_recipe()
    env = make_env(recipe)
    encoder = make_encoder(recipe, env)
    res = recipe.reservoir
    inputs = probe_inputs(encoder.mask, res.input_scale, res.input_bias, Seeds(0).probes(), 64)
    # the probe's inputs lie where the encoder puts real states: |u| <= mu sum|m| + b|m_b|
    reach = res.input_scale * np.abs(encoder.mask[:-1]).sum(0) + res.input_bias * np.abs(
        encoder.mask[-1]
    )
    assert inputs.shape == (64, res.nodes) and np.all(np.abs(inputs) <= reach + 1e-12)
    u = encoder.encode(env.reset(seed=0)[0])
    with make_backend(recipe) as probed, make_backend(recipe) as untouched:
        (center,) = measure_centers(probed, [inputs], "centered")
        # the same seed's noise and state follow as if nothing had been probed
        after = probed.respond_batch(u[None])
        assert np.array_equal(after, untouched.respond_batch(u[None]))
        fresh = np.stack([untouched.respond_batch(x[None])[0] for x in inputs])
    np.testing.assert_allclose(center.center, fresh.mean(0), rtol=0, atol=0.02)
    np.testing.assert_allclose(center.spread, fresh.std(0), rtol=0, atol=0.02)
    assert np.all(center.scale == 1.0)
    x = center.transform(fresh)
    assert x.shape == (64, res.nodes + 1) and np.all(x[:, -1] == 1.0)
    assert abs(float(x[:, :-1].mean())) < 0.01  # centred: the common mean is gone


def test_standardized_scales_every_node_to_unit_spread():
    recipe = load_recipe(None, [*SHORT, "agent.readout=standardized"])
    encoder = make_encoder(recipe, make_env(recipe))
    res = recipe.reservoir
    inputs = probe_inputs(encoder.mask, res.input_scale, res.input_bias, Seeds(1).probes(), 128)
    with make_backend(recipe) as backend:
        (center,) = measure_centers(backend, [inputs], "standardized")
        responses = np.stack([backend.respond_batch(x[None])[0] for x in inputs])
    x = center.transform(responses)[:, :-1]
    # other noise draws than the probe's: unit spread within the noise's share
    np.testing.assert_allclose(x.std(0), 1.0, atol=0.2)


def test_centred_run_records_c_and_a_resumed_run_never_measures_again(tmp_path, monkeypatch):
    recipe = centred_recipe("run.episodes=6")
    rd = RunDirectory.create(tmp_path, "run")
    with make_backend(recipe) as backend:
        train(recipe, backend, rd)
    first = load_center(rd.path)
    assert first is not None and first.center.shape == (recipe.reservoir.nodes,)
    state = rd.load_state()
    np.testing.assert_array_equal(state["readout"]["center"], first.center)
    assert state["weights"].shape == (2, recipe.reservoir.nodes + 1)

    def refuse(*args, **kwargs):
        raise AssertionError("a resumed run measured its centre again")

    monkeypatch.setattr(trial_module, "measure_centers", refuse)
    longer = centred_recipe("run.episodes=9")
    with make_backend(longer) as backend:
        summary = train(longer, backend, rd, resume=True)
    assert summary["episodes"] == 9
    np.testing.assert_array_equal(load_center(rd.path).center, first.center)
    np.testing.assert_array_equal(rd.load_state()["readout"]["center"], first.center)


def test_resume_continues_a_centred_run_bit_for_bit(tmp_path):
    whole = RunDirectory.create(tmp_path, "whole")
    with make_backend(centred_recipe("run.episodes=8")) as backend:
        train(centred_recipe("run.episodes=8"), backend, whole)
    parts = RunDirectory.create(tmp_path, "parts")
    with make_backend(centred_recipe("run.episodes=5")) as backend:
        train(centred_recipe("run.episodes=5"), backend, parts)
    with make_backend(centred_recipe("run.episodes=8")) as backend:
        train(centred_recipe("run.episodes=8"), backend, parts, resume=True)
    assert [r["return"] for r in parts.read_episodes()] == [
        r["return"] for r in whole.read_episodes()
    ]
    np.testing.assert_array_equal(parts.load_checkpoint()[1], whole.load_checkpoint()[1])


def test_paper_readout_is_untouched_by_the_probe_machinery(tmp_path):
    recipe = load_recipe(None, [*SHORT, "run.episodes=3"])
    rd = RunDirectory.create(tmp_path, "paper")
    with make_backend(recipe) as backend:
        train(recipe, backend, rd)
    assert not (rd.path / READOUT_FILE).exists()
    assert "readout" not in rd.load_state()
    assert rd.load_checkpoint()[1].shape == (2, recipe.reservoir.nodes)


def test_frozen_evaluation_uses_the_runs_centre(tmp_path):
    recipe = centred_recipe("run.episodes=4")
    rd = RunDirectory.create(tmp_path, "run")
    with make_backend(recipe) as backend:
        train(recipe, backend, rd)
    center = load_center(rd.path)
    _, weights = rd.load_checkpoint()

    def play(c, name):
        ev = RunDirectory.create(tmp_path, name)
        with make_backend(recipe) as backend:
            evaluate(recipe, backend, weights, ev, 3, center=c)
        return ev, [r["return"] for r in ev.read_episodes()]

    ev, returns = play(center, "eval")
    assert len(returns) == 3
    np.testing.assert_array_equal(load_center(ev.path).center, center.center)
    again = play(center, "again")[1]
    assert again == returns  # frozen weights, same c: the same episodes
    with make_backend(recipe) as backend, pytest.raises(InputError, match="readout centre"):
        evaluate(recipe, backend, weights, RunDirectory.create(tmp_path, "x"), 1, center=None)


def test_cli_evaluates_a_centred_run_and_refuses_one_without_its_centre(tmp_path):
    out = tmp_path / "runs"
    proc = run_labrl("run", *QUICK, "--set", "agent.readout=centered", "--episodes", "3",
                     "--out", str(out), "--quiet")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    run = only_run_dir(out)
    assert (run / READOUT_FILE).is_file()
    proc = run_labrl("eval", str(run), "--episodes", "2", "--out", str(tmp_path / "ev"), "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert (only_run_dir(tmp_path / "ev") / READOUT_FILE).is_file()
    (run / READOUT_FILE).unlink()
    proc = run_labrl("eval", str(run), "--episodes", "2", "--out", str(tmp_path / "ev2"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "readout" in lines[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "ev2").exists() or not any((tmp_path / "ev2").iterdir())


@pytest.mark.parametrize(
    "item, key",
    [
        ("agent.readout=mean", "agent.readout"),
        ("agent.readout_probes=1", "agent.readout_probes"),
    ],
)
def test_bad_readout_keys_exit_2_naming_the_key(tmp_path, item, key):
    out = tmp_path / "runs"
    proc = run_labrl("run", "--set", item, "--episodes", "1", "--out", str(out))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0]
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("update", ["target", "double"])
def test_learner_recipe_values_reach_the_kernel_and_the_state(tmp_path, update):
    recipe = centred_recipe("run.episodes=3", f"agent.update={update}", "agent.target_every=5",
                            "agent.nlms=true", "agent.alpha=0.05")  # fmt: skip
    rd = RunDirectory.create(tmp_path, update)
    with make_backend(recipe) as backend:
        summary = train(recipe, backend, rd)
    assert summary["status"] == "completed"
    state = rd.load_state()
    learner = state["learner"]
    # w~ is a copy of the live weights from the last refresh (every 5 minibatches), not w
    assert learner["updates"] > 5
    assert learner["target_weights"].shape == state["weights"].shape
    assert not np.array_equal(learner["target_weights"], state["weights"])
    center = load_center(rd.path)
    agent, _ = trial_module.make_learner(recipe, Seeds(0), 2, recipe.reservoir.nodes, center)
    assert (agent.target, agent.target_every, agent.nlms) == (update, 5, True)


def test_the_averaged_step_refuses_a_centred_readout(tmp_path):
    out = tmp_path / "runs"
    proc = run_labrl("run", "--set", "agent.update=mean", "--set", "agent.readout=centered",
                     "--episodes", "1", "--out", str(out))  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "agent" in lines[0] and "mean" in lines[0]
    assert not out.exists() or not any(out.iterdir())


def test_readout_bias_norm_divides_the_centred_nodes_by_the_norm_of_c():
    recipe = centred_recipe("agent.readout_bias=norm")
    encoder = make_encoder(recipe, make_env(recipe))
    res = recipe.reservoir
    inputs = probe_inputs(encoder.mask, res.input_scale, res.input_bias, Seeds(0).probes(), 32)
    with make_backend(recipe) as a, make_backend(recipe) as b:
        (unit,) = measure_centers(a, [inputs], "centered")
        (norm,) = measure_centers(b, [inputs], "centered", "norm")
        v = np.asarray(a.respond_batch(inputs[:1]), np.float32)[0]
    np.testing.assert_array_equal(norm.center, unit.center)  # the same probe, the same c
    beta = float(np.linalg.norm(unit.center))
    assert norm.bias_value == pytest.approx(beta) and beta > 1.0  # 600 nodes near 0.5
    x_unit, x_norm = unit.transform(v), norm.transform(v)
    np.testing.assert_allclose(x_norm[:-1], x_unit[:-1] / beta, rtol=1e-5, atol=1e-7)
    assert x_norm[-1] == x_unit[-1] == 1.0
