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


# -- what every section refuses alike (issue 14, item 5) ------------------------------
def test_exponent_floats_read_as_yaml_1_2_does(tmp_path):
    r = load_recipe(write(tmp_path, "agent: {alpha: 4e-4, weight_init: 1E-1}\n"))
    assert r.agent.alpha == 4e-4 and r.agent.weight_init == 0.1
    assert load_recipe(None, ["agent.alpha=1e-5"]).agent.alpha == 1e-5


def test_aliases_and_merge_keys_within_budget_are_valid(tmp_path):
    r = load_recipe(write(tmp_path, "reservoir: {input_bias: &b 0.5}\nagent: {epsilon_min: *b}\n"))
    assert r.reservoir.input_bias == r.agent.epsilon_min == 0.5
    text = "backend:\n  sim: {<<: {noise_std: 0.0, adc_bits: 4}, noise_std: 0.1}\n"
    s = load_recipe(write(tmp_path, text)).backend_settings()
    assert (s.noise_std, s.adc_bits) == (0.1, 4)  # an explicit key overrides a merged one
    assert (
        load_recipe(write(tmp_path, "backend: {sim: null}\n")).backend_settings().noise_std == 0.02
    )


def test_nesting_budget_is_exact(tmp_path):
    from labrl.recipe_file import MAX_DEPTH

    def nested(levels: int) -> Path:  # root, env and kwargs are 3 levels
        inner = "[" * (levels - 3) + "1" + "]" * (levels - 3)
        return write(tmp_path, f"env:\n  kwargs:\n    a: {inner}\n")

    assert load_recipe(nested(MAX_DEPTH)).env.kwargs["a"]
    with pytest.raises(RecipeError, match=f"nesting deeper than {MAX_DEPTH} levels"):
        load_recipe(nested(MAX_DEPTH + 1))


def test_alias_bomb_is_refused_fast_from_the_node_graph(tmp_path):
    import resource
    import time

    lines = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 12)]
    p = write(tmp_path, "env:\n  kwargs:\n" + "".join(f"    {ln}\n" for ln in lines))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.monotonic()
    with pytest.raises(RecipeError, match="more than 100000 values once aliases are expanded"):
        load_recipe(p)  # 10**12 values if expanded
    assert time.monotonic() - t0 < 5
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100 * 1024  # KiB


def test_duplicate_keys_at_any_depth_name_the_key_and_lines(tmp_path):
    with pytest.raises(RecipeError) as e:
        load_recipe(write(tmp_path, "env:\n  kwargs:\n    x: 1\n    x: 2\n"))
    assert str(e.value).endswith("env.kwargs.x: duplicate key (lines 3 and 4)")
    with pytest.raises(RecipeError, match=r"--set env\.kwargs: env\.kwargs\.a: duplicate key"):
        load_recipe(None, ["env.kwargs={a: 1, a: 2}"])


def test_keys_must_be_text(tmp_path):
    with pytest.raises(RecipeError, match=r"the key '1' at line 1 is not text"):
        load_recipe(write(tmp_path, "1: x\n"))
    with pytest.raises(RecipeError, match=r"the key True is not text"):
        validate_recipe({True: {}}, "<test>")


@pytest.mark.parametrize(
    ("item", "ok"),
    [
        ("run.state_interval_s=1e100", True),
        ("run.state_interval_s=1e101", False),
        ("run.state_interval_s=1e-100", True),
        ("run.state_interval_s=1e-101", False),
        ("run.state_interval_s=0.0", True),
        ("run.state_interval_s=.nan", False),
        (f"run.seed={2**63 - 1}", True),
        (f"run.seed={2**63}", False),
    ],
)
def test_number_limits_are_exact(item: str, ok: bool):
    if ok:
        load_recipe(None, [item])
    else:
        with pytest.raises(RecipeError, match=f"--set {item.split('=')[0]}: "):
            load_recipe(None, [item])


@pytest.mark.parametrize(
    ("item", "words"),
    [
        ("agent.memory=true", "valid integer"),
        ("agent.memory='4000'", "valid integer"),
        ("agent.memory=4000.0", "valid integer"),
        ("agent.alpha='1e-4'", "valid number"),
        ("agent.bootstrap_truncated=1", "valid boolean"),
        ("agent.bootstrap_truncated='true'", "valid boolean"),
        ("backend.sim.adc_bits=false", "valid integer"),
        ("backend.dde.gain=yes", "valid number"),
        ("backend.awg_osc.retries='3'", "valid integer"),
    ],
)
def test_strict_types_in_every_section(item: str, words: str):
    key = item.split("=")[0]
    with pytest.raises(RecipeError, match=rf"--set {key}: {key}: Input should be a {words}"):
        load_recipe(None, [item])


def test_name_is_one_printable_line_of_bounded_length():
    with pytest.raises(RecipeError, match="control characters"):
        load_recipe(None, ['name="a\\nb"'])
    with pytest.raises(RecipeError, match="at most 100 characters"):
        load_recipe(None, [f"name={'x' * 101}"])


def test_messages_are_one_line_whatever_the_key(tmp_path):
    with pytest.raises(RecipeError) as e:
        load_recipe(write(tmp_path, 'agent: {"al\\npha\\u2028": 1}\n'))
    assert str(e.value).endswith("agent.al\\npha\\u2028: unknown key")


def test_files_that_are_not_regular_are_refused_without_blocking(tmp_path, monkeypatch):
    import os

    import labrl.recipe_file as recipe_module

    fifo = tmp_path / "pipe.yaml"
    os.mkfifo(fifo)
    with pytest.raises(RecipeError, match="a FIFO, not a recipe file"):
        load_recipe(fifo)
    # Swapped for a FIFO between the stat and the open: the non-blocking open returns
    # at once and the stat of what was opened refuses it.
    regular = write(tmp_path, "agent: {}\n")
    real_stat = os.stat
    monkeypatch.setattr(
        recipe_module.os, "stat", lambda p, *a, **k: real_stat(regular if p == fifo else p)
    )
    with pytest.raises(RecipeError, match="a FIFO, not a recipe file"):
        load_recipe(fifo)


def test_oversized_and_undecodable_files(tmp_path):
    from labrl.recipe_file import MAX_RECIPE_BYTES

    p = tmp_path / "big.yaml"
    p.write_text("#" * MAX_RECIPE_BYTES + "\n")
    with pytest.raises(RecipeError, match=r"big\.yaml: recipe is 1048577 bytes; at most"):
        load_recipe(p)
    p.write_bytes(b"name: caf\xe9\n")
    with pytest.raises(RecipeError, match=r"not UTF-8 text \(byte 9\)"):
        load_recipe(p)


def test_memory_estimate_is_the_replay_banks_size(monkeypatch):
    import labrl.memory_budget as recipe_module
    from labrl.memory_budget import check_memory, memory_estimate_bytes
    from labrl.replay import ReplayBank

    r = load_recipe(None, ["agent.memory=300", "agent.batch=32", "reservoir.nodes=7"])
    bank = ReplayBank(3, 300, 7)
    held = bank.nbytes
    assert memory_estimate_bytes(r, trials=3) == held
    monkeypatch.setattr(recipe_module, "available_memory_bytes", lambda: held)
    check_memory(r, trials=3)
    with pytest.raises(RecipeError) as e:
        check_memory(r, trials=4)
    assert str(e.value) == (
        "--set agent.memory: agent.memory: the replay memory needs 0.0 GiB (300 transitions "
        "x 7 nodes for 4 trials run together); 0.0 GiB is available"
    )


def test_available_memory_is_known_on_linux():
    from labrl.memory_budget import available_memory_bytes

    have = available_memory_bytes()
    assert have is not None and have > 0


def test_text_that_reads_as_a_float_round_trips_quoted(tmp_path):
    """recipe.yaml must load again as it was: the text '1e5' is written quoted."""
    r = load_recipe(None, ["name='1e5'"])
    p = write(tmp_path, r.to_yaml())
    assert "name: '1e5'" in p.read_text()
    assert load_recipe(p).name == "1e5"
