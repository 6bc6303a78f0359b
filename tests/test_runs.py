"""Run directory records: moving average, solved_at, atomic state, truncation."""

from __future__ import annotations

import numpy as np
import pytest

from labrl.errors import InputError
from labrl.runs import RunDirectory, moving_average, solved_at


def test_moving_average_and_solved_at():
    r = np.r_[np.zeros(30), np.full(200, 200.0)]
    ma = moving_average(r)
    assert ma.size == 131 and ma[0] == pytest.approx(140.0) and ma[-1] == 200
    # the window ending at episode 130 is the first full of 200s (paper's Fig. 3a)
    assert solved_at(r, 200.0) == 130
    assert solved_at(r, 195.0) == 128
    assert solved_at(np.full(99, 200.0), 195.0) is None
    assert solved_at(r, None) is None


def test_moving_average_element_k_averages_returns_k_to_k_plus_window_minus_1():
    r = np.arange(10, dtype=np.float64) ** 2
    ma = moving_average(r, window=4)
    assert ma.size == 7
    for k in range(ma.size):
        assert ma[k] == pytest.approx(r[k : k + 4].mean())
    assert moving_average(r, window=11).size == 0


def test_create_unique_and_open(tmp_path):
    a = RunDirectory.create(tmp_path, "x")
    b = RunDirectory.create(tmp_path, "x")
    assert a.path != b.path and (a.path / "checkpoints").is_dir()
    with pytest.raises(InputError, match="not a labrl run directory"):
        RunDirectory.open(a.path)
    a.write_recipe("name: x\n")
    assert RunDirectory.open(a.path).path == a.path
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(InputError, match="cannot create a run directory"):
        RunDirectory.create(f, "x")


def test_episodes_append_truncate_and_checkpoints(tmp_path):
    d = RunDirectory.create(tmp_path, "x")
    for i in range(5):
        d.append_episode({"episode": i + 1, "return": float(i)})
    assert d.returns().tolist() == [0, 1, 2, 3, 4]
    d.truncate_episodes(3)
    assert d.returns().tolist() == [0, 1, 2]
    w = np.arange(6, dtype=np.float32).reshape(2, 3)
    d.save_checkpoint(7, w)
    d.save_checkpoint(12, w + 1)
    assert d.load_checkpoint()[0] == 12
    ep, got = d.load_checkpoint(7)
    assert ep == 7 and np.array_equal(got, w)
    with pytest.raises(InputError, match=r"no checkpoint for episode 8 \(checkpoints: 7-12\)"):
        d.load_checkpoint(8)


def test_state_is_replaced_atomically(tmp_path):
    d = RunDirectory.create(tmp_path, "x")
    assert d.load_state() is None
    d.save_state({"episode": 1, "w": np.zeros(3)})
    d.save_state({"episode": 2, "w": np.ones(3)})
    s = d.load_state()
    assert s["episode"] == 2 and s["w"].tolist() == [1, 1, 1]
    assert [p.name for p in (d.path / "state").iterdir()] == ["latest.npz"]


def test_recipe_is_rewritten_only_when_it_changes(tmp_path):
    d = RunDirectory.create(tmp_path, "x")
    assert d.write_recipe("name: x\n") is True
    before = d.recipe_path.stat()
    assert d.write_recipe("name: x\n") is False
    assert d.recipe_path.stat().st_ino == before.st_ino
    assert d.write_recipe("name: y\n") is True and d.recipe_path.read_text() == "name: y\n"
    assert not list(d.path.glob("*.tmp"))


def test_owning_a_run_is_reentrant_and_clears_leftovers(tmp_path):
    from labrl.errors import LockedError
    from labrl.locks import run_lock

    d = RunDirectory.create(tmp_path, "x")
    (d.path / "state" / "latest.npz.tmp").write_bytes(b"half")
    (d.path / "rewards.tmp.png").write_bytes(b"half")
    with d.owned():
        assert not list(d.path.rglob("*.tmp*"))
        with d.owned():
            pytest.raises(LockedError, run_lock(d.path).acquire)
        pytest.raises(LockedError, run_lock(d.path).acquire)  # still held by the outer
    with run_lock(d.path):
        pass
