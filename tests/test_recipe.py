"""Recipe schema, --set overrides and the messages of bad recipes."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from labrl.errors import RecipeError
from labrl.recipe import apply_overrides, load_recipe, validate_recipe
from tests.conftest import LAB_CONFIGS, run_labrl


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "recipe.yaml"
    p.write_text(text)
    return p


def test_defaults_are_the_paper_settings():
    r = load_recipe(None)
    assert r.env.id == "CartPole-v0" and r.env.kwargs == {"sutton_barto_reward": True}
    assert r.backend.kind == "sim"
    assert (r.reservoir.nodes, r.reservoir.node_interval_ns) == (600, 0.4)
    assert r.reservoir.input_period_ns == pytest.approx(240.0)
    assert (r.agent.alpha, r.agent.gamma, r.agent.memory, r.agent.batch) == (4e-4, 0.995, 4000, 256)
    assert (r.agent.epsilon_min, r.agent.epsilon_decay) == (0.01, 0.04)
    assert r.run.episodes == 300


def test_packaged_default_equals_lab_config():
    packaged = load_recipe(None).to_dict()
    shipped = load_recipe(LAB_CONFIGS / "cartpole_sim.yaml").to_dict()
    assert packaged == shipped


@pytest.mark.parametrize("path", sorted(LAB_CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_lab_config_validates_and_round_trips(path: Path):
    r = load_recipe(path)
    again = validate_recipe(yaml.safe_load(r.to_yaml()), "round trip")
    assert again.to_dict() == r.to_dict()


def test_unknown_key_names_file_and_dotted_key(tmp_path):
    p = write(tmp_path, "reservoir:\n  input_bais: 0.8\n")
    with pytest.raises(RecipeError) as e:
        load_recipe(p)
    assert str(p) in str(e.value) and "reservoir.input_bais" in str(e.value)
    assert "unknown key" in str(e.value)


def test_wrong_type_and_range(tmp_path):
    with pytest.raises(RecipeError, match=r"agent\.alpha.*greater than 0"):
        load_recipe(write(tmp_path, "agent: {alpha: -1}\n"))
    with pytest.raises(RecipeError, match=r"reservoir\.nodes.*integer"):
        load_recipe(write(tmp_path, "reservoir: {nodes: many}\n"))
    with pytest.raises(RecipeError, match=r"agent.*batch \(300\) must not exceed memory \(200\)"):
        load_recipe(write(tmp_path, "agent: {batch: 300, memory: 200}\n"))
    with pytest.raises(RecipeError, match=r"safety\.max_awg_vpp"):
        load_recipe(write(tmp_path, "safety: {max_awg_vpp: 2.0}\n"))


def test_backend_sections_are_validated_by_their_backend(tmp_path):
    with pytest.raises(RecipeError, match=r"backend\.sim\.noise_std"):
        load_recipe(write(tmp_path, "backend: {sim: {noise_std: -0.1}}\n"))
    with pytest.raises(RecipeError, match=r"backend\.sim\.colour.*unknown key"):
        load_recipe(write(tmp_path, "backend: {sim: {colour: red}}\n"))
    with pytest.raises(RecipeError, match=r"backend\.warp_drive.*unknown backend section"):
        load_recipe(write(tmp_path, "backend: {warp_drive: {}}\n"))
    with pytest.raises(RecipeError, match=r"backend\.kind.*unknown backend 'nope'"):
        load_recipe(write(tmp_path, "backend: {kind: nope}\n"))


def test_malformed_yaml_gives_line(tmp_path):
    with pytest.raises(RecipeError, match=r"malformed YAML at line 3"):
        load_recipe(write(tmp_path, "agent:\n  alpha: [1,\n"))
    with pytest.raises(RecipeError, match="recipe file not found"):
        load_recipe(tmp_path / "missing.yaml")
    with pytest.raises(RecipeError, match="mapping"):
        load_recipe(write(tmp_path, "- a\n- b\n"))


def test_set_overrides_are_validated_and_named():
    r = load_recipe(None, ["reservoir.input_bias=0.0", "agent.alpha=1e-5", "env.kwargs={}"])
    assert r.reservoir.input_bias == 0.0 and r.agent.alpha == 1e-5 and r.env.kwargs == {}
    with pytest.raises(RecipeError) as e:
        load_recipe(None, ["agent.gamma=2"])
    assert str(e.value).startswith("--set agent.gamma: agent.gamma")
    with pytest.raises(RecipeError, match="expected KEY=VALUE"):
        load_recipe(None, ["agent.gamma"])
    with pytest.raises(RecipeError, match="is not a section"):
        load_recipe(None, ["name.x=1"])


def test_apply_overrides_does_not_touch_input():
    data = {"agent": {"alpha": 1.0}}
    new, keys = apply_overrides(data, ["agent.alpha=2", "run.seed=3"])
    assert data == {"agent": {"alpha": 1.0}}
    assert new == {"agent": {"alpha": 2}, "run": {"seed": 3}} and keys == {
        "agent.alpha",
        "run.seed",
    }


def test_cli_validate_bad_recipe_exit_2_one_line(tmp_path):
    p = write(tmp_path, "run: {episodes: 0}\n")
    res = run_labrl("validate", str(p))
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "run.episodes" in lines[0] and str(p) in lines[0]


def test_cli_validate_prints_resolved_recipe(tmp_path):
    p = write(tmp_path, "agent: {alpha: 1.0e-5}\n")
    res = run_labrl("validate", str(p))
    assert res.returncode == 0, res.stderr
    resolved = yaml.safe_load(res.stdout)
    assert resolved["agent"]["alpha"] == 1e-5 and resolved["agent"]["gamma"] == 0.995
    assert resolved["backend"]["sim"]["noise_std"] == 0.02
