"""The run lifecycle for one trial and for a group: locks, the backend closed first on every path,
each trial's summary with its own status, and cleanup errors that never hide the first one."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from labrl import lifecycle, loop, plots
from labrl.errors import InstrumentError, LockedError
from labrl.locks import run_lock
from labrl.recipe import load_recipe
from labrl.runs import RunDirectory
from tests.conftest import QUICK

QUICK_SETS = [QUICK[i + 1] for i in range(0, len(QUICK), 2)]


def trial_recipe(seed: int, episodes: int):
    return load_recipe(None, [f"run.episodes={episodes}", f"run.seed={seed}", *QUICK_SETS])


@pytest.fixture(autouse=True)
def private_lock_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("LABRL_LOCK_DIR", str(tmp_path / "locks"))


class Recorder:
    """A real sim backend that logs open/close and what the run directories held at close."""

    def __init__(self, inner, dirs_to_watch, log, close_error=None):
        self.inner, self.dirs, self.log, self.close_error = inner, dirs_to_watch, log, close_error

    def resources(self):
        return ["TCPIP0::127.0.0.1::4999::SOCKET"]

    def open(self):
        self.log.append("open")
        self.inner.open()

    def close(self):
        summaries = [d.summary_path.exists() for d in self.dirs]
        self.log.append(("close", summaries))
        self.inner.close()
        if self.close_error is not None:
            raise self.close_error

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.fixture
def group(tmp_path, monkeypatch):
    """Three trials (seeds 0-2), their run directories, and a make_backend that records."""
    recipes = [trial_recipe(s, 2) for s in (0, 1, 2)]
    dirs = []
    for r in recipes:
        d = RunDirectory.create(tmp_path, f"seed{r.run.seed}")
        d.write_recipe(r.to_yaml())
        dirs.append(d)
    calls: list[dict] = []
    real = loop.make_backend

    def make_backend(recipe, **kw):
        log: list = []
        calls.append({"recipe": recipe, "kw": kw, "log": log})
        return Recorder(real(recipe), dirs, log, calls_close_error[0])

    calls_close_error = [None]
    monkeypatch.setattr(loop, "make_backend", make_backend)  # run_group imports it from there
    return recipes, dirs, calls, calls_close_error


def write_rows(dirs, n=3):
    for i, d in enumerate(dirs):
        for e in range(n):
            d.append_episode({"episode": e + 1, "return": float(10 * i + e)})


def test_a_group_closes_first_and_writes_each_trials_own_status(group):
    recipes, dirs, calls, _ = group
    seen_locked = []

    def body(backend, run_dirs, on_episode):
        assert run_dirs == dirs
        for d in run_dirs:  # every directory is owned while the body runs
            with pytest.raises(LockedError):
                run_lock(d.path).acquire()
            seen_locked.append(d)
        write_rows(run_dirs)
        on_episode(1, {"episode": 3})
        return [{"status": "completed"}, {"status": "diverged"}, {"status": "completed"}]

    ticks = []
    progress = _progress(ticks)
    outcomes = lifecycle.run_group(recipes, dirs, body, progress=progress)
    assert calls[0]["kw"] == {"trial_seeds": [0, 1, 2]} and calls[0]["recipe"] is recipes[0]
    assert calls[0]["log"] == ["open", ("close", [False, False, False])]  # off before records
    assert [o.status for o in outcomes] == ["completed", "diverged", "completed"]
    assert [o.code for o in outcomes] == [0, 1, 0]
    assert outcomes[1].message == lifecycle.DIVERGED and outcomes[0].message is None
    for d, o, r in zip(dirs, outcomes, recipes, strict=True):
        s = d.read_summary()
        assert s["status"] == o.status and s["seed"] == r.run.seed and s["episodes"] == 3
        assert d.plot_path.stat().st_size > 0
        assert d.read_meta()["seed"] == r.run.seed
        with run_lock(d.path):  # released
            pass
    assert len(seen_locked) == 3 and ticks == [(1, {"episode": 3})]


def _progress(ticks):
    from contextlib import contextmanager

    @contextmanager
    def progress():
        yield lambda trial, row: ticks.append((trial, row))

    return progress()


def test_an_interrupted_group_is_interrupted_in_every_trial(group):
    recipes, dirs, calls, _ = group

    def body(backend, run_dirs, on_episode):
        write_rows(run_dirs, 1)
        raise KeyboardInterrupt

    outcomes = lifecycle.run_group(recipes, dirs, body)
    assert {(o.code, o.status) for o in outcomes} == {(130, "interrupted")}
    assert calls[0]["log"][-1] == ("close", [False, False, False])
    assert all(d.read_summary()["status"] == "interrupted" for d in dirs)


def test_a_close_that_fails_is_reported_with_the_first_error(group):
    recipes, dirs, calls, close_error = group
    close_error[0] = InstrumentError("could not switch the AWG output off")

    def body(backend, run_dirs, on_episode):
        raise KeyboardInterrupt

    outcomes = lifecycle.run_group(recipes[:1], dirs[:1], body)
    assert outcomes[0].code == 1
    assert outcomes[0].message == (
        "interrupted; the run can be resumed; instrument fault: could not switch the AWG output off"
    )
    assert dirs[0].read_summary()["status"] == "interrupted"
    outcomes = lifecycle.run_group(recipes[:1], dirs[:1], lambda be, ds, cb: [{}])
    assert outcomes[0].code == 1 and outcomes[0].status == "failed"
    assert "could not switch the AWG output off" in outcomes[0].message


def test_a_record_that_cannot_be_written_does_not_hide_the_first_error(group, monkeypatch):
    recipes, dirs, calls, _ = group

    def body(backend, run_dirs, on_episode):
        write_rows(run_dirs, 2)
        raise InstrumentError("scope lost")

    def no_space(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plots, "plot_rewards", no_space)  # finish_run imports it from there
    outcomes = lifecycle.run_group(recipes, dirs, body)
    assert [o.message for o in outcomes] == ["instrument fault: scope lost"] * 3
    assert [o.summary for o in outcomes] == [None] * 3
    # with nothing else wrong, the write failure is the outcome, one line naming the file
    outcomes = lifecycle.run_group(recipes[:1], dirs[:1], lambda be, ds, cb: [{}])
    assert outcomes[0].code == 1
    assert outcomes[0].message == f"no space left on device writing {dirs[0].plot_path}"


def test_one_trial_is_a_group_of_one(tmp_path):
    rec = load_recipe(None, ["run.episodes=3", *QUICK_SETS])
    out = lifecycle.run_with_cleanup(
        rec, tmp_path, lambda be, rd, cb: loop.train(rec, be, rd, on_episode=cb)
    )
    assert out.code == 0 and out.summary["episodes"] == 3
    d = RunDirectory(out.run_dir.path)
    assert d.load_state()["episode"] == 3
    d2 = RunDirectory.create(tmp_path, "group")
    d2.write_recipe(rec.to_yaml())
    (o,) = lifecycle.run_group(
        [rec],
        [d2],
        lambda be, ds, cb: [loop.train(rec, be, ds[0], on_episode=lambda row: cb(0, row))],
    )
    assert o.code == 0 and o.summary["episodes"] == 3
    assert d2.returns().tolist() == d.returns().tolist()
    assert np.array_equal(d2.load_checkpoint(3)[1], d.load_checkpoint(3)[1])


def test_a_lockstep_group_through_train_trials_equals_the_trials_alone(tmp_path):
    recipes = [trial_recipe(s, 3) for s in (0, 1)]
    dirs = []
    for r in recipes:
        d = RunDirectory.create(tmp_path, f"seed{r.run.seed}")
        d.write_recipe(r.to_yaml())
        dirs.append(d)

    def body(backend, run_dirs, on_episode):
        return loop.train_trials(recipes, backend, run_dirs, on_episode, False)

    outcomes = lifecycle.run_group(recipes, dirs, body)
    assert [o.code for o in outcomes] == [0, 0]
    for r, d in zip(recipes, dirs, strict=True):
        alone = lifecycle.run_with_cleanup(
            r, tmp_path / "alone", lambda be, rd, cb, r=r: loop.train(r, be, rd, on_episode=cb)
        )
        assert alone.run_dir.returns().tolist() == d.returns().tolist()
        assert d.read_summary()["status"] == "completed"


@pytest.fixture
def dropped(monkeypatch):
    """The types of the exceptions Python drops during the test (raised in a __del__),
    recorded in place of pytest's warning: the tests check that theirs was dropped."""
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda unraisable: seen.append(unraisable.exc_type))
    return seen


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM", "SIGHUP"])
def test_a_signal_whose_exception_python_drops_still_ends_the_run(signame, dropped):
    """Ctrl-C or SIGTERM landing in a __del__ (as in numba's compiler): Python drops the
    Interrupted raised there; the check the step loop calls every step raises it again,
    until the context is left (the handler before it back, nothing left to raise)."""
    import os
    import signal

    from labrl.signals import Interrupted, raise_if_interrupted, signals_as_interrupt

    signum = getattr(signal, signame)
    before = signal.getsignal(signum)

    class KilledWhileFreed:
        def __del__(self):
            os.kill(os.getpid(), signum)  # the handler runs here, its raise is dropped

    with signals_as_interrupt():
        with signals_as_interrupt():  # a sweep's, then its run's
            raise_if_interrupted()  # nothing received yet
            KilledWhileFreed()
            assert dropped == [Interrupted]
            with pytest.raises(Interrupted, match=f"signal {int(signum)}"):
                raise_if_interrupted()
        raise_if_interrupted()  # the run's context took its signal with it
    assert signal.getsignal(signum) is before
    raise_if_interrupted()


def test_a_run_whose_interrupt_python_dropped_stops_within_a_step(tmp_path, dropped):
    """A SIGTERM whose exception is lost in the third episode ends the run at the next step:
    status interrupted, exit code 130, no round trip more, the third episode not recorded."""
    import os
    import signal

    from labrl import loop
    from labrl.recipe import load_recipe
    from labrl.signals import Interrupted

    recipe = load_recipe(None, ["backend.sim.noise_std=0.0", "run.episodes=50"])
    steps = []  # round trips; the one the signal came in
    sent = []

    def body(backend, run_dir, on_episode):
        real_finish = backend.finish_batch

        def finish_batch(pending):
            steps.append(1)
            if not sent and len(run_dir.read_episodes()) == 2:  # in the third episode

                class KilledWhileFreed:
                    def __del__(self):
                        os.kill(os.getpid(), signal.SIGTERM)

                KilledWhileFreed()
                sent.append(len(steps))
            return real_finish(pending)

        backend.finish_batch = finish_batch
        return loop.train(recipe, backend, run_dir, on_episode=on_episode)

    outcome = lifecycle.run_with_cleanup(recipe, tmp_path, body)
    assert (outcome.code, outcome.status) == (130, "interrupted")
    assert dropped == [Interrupted]  # Python dropped it: only the step's check could see it
    assert sent and len(steps) == sent[0]  # no round trip after the one it came in
    assert outcome.run_dir.read_summary()["status"] == "interrupted"
    assert len(outcome.run_dir.read_episodes()) == 2


def test_a_signal_held_over_a_section_comes_after_it_unless_the_section_failed():
    import os
    import signal

    from labrl.signals import Interrupted, signals_as_interrupt, signals_held

    done = []
    with signals_as_interrupt():
        with pytest.raises(Interrupted, match="signal 2"), signals_held("the test's section"):
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGTERM)
            done.append("the section ran to its end")
        assert done == ["the section ran to its end"]
        with signals_held("a quiet section"):  # no signal: nothing delivered
            done.append("again")
        with (
            pytest.raises(ValueError, match="the section's own error"),
            signals_held("a failing section"),
        ):
            os.kill(os.getpid(), signal.SIGTERM)
            raise ValueError("the section's own error")


def test_a_hold_inside_a_hold_delivers_its_signal_once(caplog):
    """The backend's close holds around the AWG's own shutdown hold: one warning, and the
    signal comes when the outer section ends, not the inner."""
    import logging
    import os
    import signal

    from labrl.signals import Interrupted, signals_as_interrupt, signals_held

    order = []
    with (
        caplog.at_level(logging.WARNING, logger="labrl.signals"),
        signals_as_interrupt(),
        pytest.raises(Interrupted, match="signal 2"),
        signals_held("the backend's close"),
    ):
        with signals_held("the AWG's shutdown"):
            os.kill(os.getpid(), signal.SIGINT)
        order.append("after the inner section, still held")
    assert order == ["after the inner section, still held"]
    assert [r.getMessage() for r in caplog.records] == [
        "SIGINT held until the backend's close is done"
    ]
