"""A full disk, for real: a 2 MB tmpfs (needs root and mount, as the CI machine has) and
/dev/full (the kernel's ENOSPC device, for any user). One line, exit 1, no temporary file
left, the last good state intact, and the run resumes once there is space."""

from __future__ import annotations

import contextlib
import csv
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from labrl.errors import StorageError
from labrl.runs import RunDirectory, atomic_write_text
from tests.conftest import only_run_dir, read_summary, run_labrl


@contextlib.contextmanager
def tmpfs(where: Path, size: str):
    where.mkdir(parents=True)
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {res.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


def leftovers(root: Path) -> list[str]:
    return [str(p) for p in root.rglob("*") if ".tmp" in p.name]


def first_columns(run_dir: Path) -> list[list[str]]:
    with open(run_dir / "episodes.csv", newline="") as fh:
        return [row[:5] for row in csv.reader(fh)]


def test_a_full_disk_ends_in_one_line_and_the_run_resumes_once_there_is_space(tmp_path):
    ref = run_labrl("run", "--episodes", "60", "--out", str(tmp_path / "ref"), "--quiet")
    assert ref.returncode == 0, ref.stderr
    with tmpfs(tmp_path / "disk", "2m") as disk:
        res = run_labrl("run", "--episodes", "60", "--out", str(disk))
        assert res.returncode == 1, res.stderr
        assert "Traceback" not in res.stderr
        errors = [ln for ln in res.stderr.splitlines() if ln.startswith("labrl")]
        d = only_run_dir(disk)
        assert len(errors) == 1, res.stderr
        assert errors[0].startswith(f"labrl: error: no space left on device writing {d}/")
        assert res.stderr.rstrip().endswith(errors[0])  # the last line; nothing after it
        assert leftovers(disk) == []
        state = RunDirectory(d).load_state()  # the last good state, intact
        assert 1 <= state["episode"] < 60
        assert not (d / "state" / "lock").read_text()  # released

        subprocess.run(["mount", "-o", "remount,size=64m", str(disk)], check=True, timeout=30)
        res = run_labrl("run", "--resume", str(d), "--quiet")
        assert res.returncode == 0, res.stderr
        assert read_summary(d)["status"] == "completed" and read_summary(d)["episodes"] == 60
        assert (d / "rewards.png").stat().st_size > 0 and leftovers(disk) == []
        # noise on: the resumed run continues the same sequence as one that never stopped
        assert first_columns(d) == first_columns(only_run_dir(tmp_path / "ref"))


def test_a_failed_atomic_write_removes_its_temporary_file_and_keeps_the_old(tmp_path):
    target = tmp_path / "summary.json"
    target.write_text("old\n")
    tmp = tmp_path / "summary.json.tmp"
    tmp.symlink_to("/dev/full")  # the temporary file lands on a device that is always full
    with pytest.raises(StorageError, match=f"^no space left on device writing {target}$"):
        atomic_write_text(target, "new\n" * 10_000)
    assert target.read_text() == "old\n" and not tmp.exists() and not tmp.is_symlink()


def test_an_append_that_fills_the_disk_is_cut_back(tmp_path):
    with tmpfs(tmp_path / "disk", "256k") as disk:
        d = RunDirectory.create(disk, "x")
        for i in range(3):
            d.append_episode({"episode": i + 1, "return": float(i), "note": ""})
        before = d.episodes_path.read_bytes()
        with contextlib.suppress(OSError), open(disk / "filler", "wb", buffering=0) as fh:
            while True:
                fh.write(b"\0" * 4096)
        full = f"^no space left on device writing {d.episodes_path}$"
        with pytest.raises(StorageError, match=full):
            # the first bytes fit in the file's last page, the rest does not: a short write
            d.append_episode({"episode": 4, "return": 3.0, "note": "x" * 40_000})
        assert d.episodes_path.read_bytes() == before
        assert d.returns().tolist() == [0.0, 1.0, 2.0]
        (disk / "filler").unlink()
        d.append_episode({"episode": 4, "return": 3.0, "note": ""})
        assert d.returns().tolist() == [0.0, 1.0, 2.0, 3.0]
        with pytest.raises(StorageError, match="no space left on device writing .*episodes.csv"):
            os.replace(d.episodes_path, disk / "kept.csv")
            d.episodes_path.symlink_to("/dev/full")
            d.append_episode({"episode": 5, "return": 4.0, "note": ""})


def test_a_row_cut_by_a_kill_is_ignored_and_cut_on_resume(tmp_path):
    d = RunDirectory.create(tmp_path, "x")
    for i in range(3):
        d.append_episode({"episode": i + 1, "return": float(i)})
    with open(d.episodes_path, "ab") as fh:
        fh.write(b"4,3.")  # a kill in the middle of a row
    assert d.returns().tolist() == [0.0, 1.0, 2.0]
    d.truncate_episodes(3)
    assert d.episodes_path.read_bytes().endswith(b"3,2.0\r\n")
    d.append_episode({"episode": 4, "return": 3.0})
    assert d.returns().tolist() == [0.0, 1.0, 2.0, 3.0]


def test_a_state_save_on_a_full_disk_keeps_the_last_good_state(tmp_path):
    d = RunDirectory.create(tmp_path, "x")
    d.save_state({"episode": 1, "w": np.ones(3)})
    os.symlink("/dev/full", d.state_path.with_name("latest.npz.tmp"))
    with pytest.raises(StorageError, match="no space left on device writing .*latest.npz$"):
        d.save_state({"episode": 2, "w": np.zeros(100_000)})
    assert d.load_state()["episode"] == 1
    assert sorted(p.name for p in (d.path / "state").iterdir()) == ["latest.npz"]
