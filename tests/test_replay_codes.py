"""Node states as the ADC gave them: ``sim``'s codes stored in the replay memory, exactly."""

from __future__ import annotations

import numpy as np

from labrl import loop, state_file
from labrl.recipe import load_recipe
from labrl.replay import ReplayMemory, stored_levels
from labrl.runs import RunDirectory

COLUMNS = ["episode", "return", "steps", "epsilon", "train_return", "total_steps"]


def test_sim_node_states_are_its_levels_and_decode_bit_for_bit():
    recipe = load_recipe(None, [])
    with loop.make_backend(recipe) as sim:
        levels = sim.node_levels
        assert levels.dtype == np.float32 and levels.shape == (256,)
        assert np.all(np.diff(levels) > 0)
        rng = np.random.default_rng(0)
        memory = ReplayMemory(50, sim.n_nodes, node_levels=levels)
        given = [sim.respond(rng.uniform(-2, 2, sim.n_nodes)) for _ in range(41)]
        for k in range(40):
            memory.add(given[k], k % 2, 0.0, given[k + 1], False)
    assert np.isin(np.concatenate(given), levels).all()
    assert memory.bank.codes and memory.nodes.dtype == np.uint8
    assert memory.v_index[1] == memory.next_index[0]  # v_1 is v_0's v_next, stored once
    for k in range(40):
        assert np.array_equal(memory.v[k].view(np.int32), given[k].view(np.int32))
        assert np.array_equal(memory.v_next[k].view(np.int32), given[k + 1].view(np.int32))
    recipe = load_recipe(None, ["backend.sim.adc_bits=null"])
    with loop.make_backend(recipe) as sim:
        assert sim.node_levels is None  # continuous: float32


def train(tmp_path, name, overrides):
    recipe = load_recipe(None, ["run.seed=3", "run.episodes=20", *overrides])  # later keys win
    rd = RunDirectory.create(tmp_path, name)
    with loop.make_backend(recipe) as backend:
        loop.train(recipe, backend, rd)
    rows = [{k: r[k] for k in COLUMNS} for r in rd.read_episodes()]
    return rows, rd.load_checkpoint()[1], state_file.read(rd.state_path)


def test_a_run_stored_as_codes_equals_the_float32_run(tmp_path):
    """The same sim run with codes and with float32 storage: the same episodes and weights;
    the codes run's resumable state holds uint8 node vectors and the level table."""
    codes = train(tmp_path, "codes", ["agent.replay_storage=codes"])
    floats = train(tmp_path, "floats", ["agent.replay_storage=float32"])
    assert codes[0] == floats[0] and len(codes[0]) == 20
    assert np.array_equal(codes[1], floats[1])
    mem_c, mem_f = codes[2]["memory"], floats[2]["memory"]
    assert mem_c["chain_nodes"].dtype == np.uint8 and mem_c["levels"].shape == (256,)
    assert mem_f["chain_nodes"].dtype == np.float32 and mem_f["levels"] is None
    assert mem_c["size"] == mem_f["size"] > 256
    for key in ("v_index", "next_index", "action", "reward", "terminated"):
        assert np.array_equal(mem_c[key], mem_f[key]), key
    decoded = mem_c["levels"][mem_c["chain_nodes"]]
    assert np.array_equal(decoded.view(np.int32), mem_f["chain_nodes"].view(np.int32))


def test_a_lockstep_group_stored_as_codes_equals_each_seed_alone(tmp_path):
    """Codes in a lockstep bank: every trial's episodes and weights as its float32 run alone."""
    recipe = load_recipe(None, ["run.episodes=12", "agent.replay_storage=codes"])
    seeds = [1, 2]
    dirs = [RunDirectory.create(tmp_path, f"g{s}") for s in seeds]
    with loop.make_backend(recipe, trial_seeds=seeds) as backend:
        loop.train_trials([loop.trial_recipe(recipe, s) for s in seeds], backend, dirs)
    for s, rd in zip(seeds, dirs, strict=True):
        rows, weights, _ = train(
            tmp_path, f"a{s}", [f"run.seed={s}", "run.episodes=12", "agent.replay_storage=float32"]
        )
        assert [{k: r[k] for k in COLUMNS} for r in rd.read_episodes()] == rows
        assert np.array_equal(rd.load_checkpoint()[1], weights)
        assert state_file.read(rd.state_path)["memory"]["chain_nodes"].dtype == np.uint8


def test_auto_stores_codes_only_where_one_multiply_add_decodes_them(tmp_path):
    """``agent.replay_storage: auto`` (the default): sim's ADC grid is stored as codes; a
    level table that is not affine in float32, or no levels at all, as float32."""
    recipe = load_recipe(None, [])
    assert recipe.agent.replay_storage == "auto"
    with loop.make_backend(recipe) as sim:
        grid = sim.node_levels
    assert stored_levels("auto", grid) is grid
    # levels rounded once from float64 (not on a float32 grid): only "codes" keys them
    table = (np.arange(256) * (1.2 / 255) - 0.1).astype(np.float32)
    assert stored_levels("auto", table) is None
    assert stored_levels("codes", table) is table
    assert stored_levels("float32", grid) is None and stored_levels("auto", None) is None
    _, _, state = train(tmp_path, "default", [])
    assert state["memory"]["chain_nodes"].dtype == np.uint8
