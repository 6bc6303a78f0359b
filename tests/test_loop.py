"""The step loop with one trial (``train``): episode ends, divergence, resume."""

from __future__ import annotations

import numpy as np
import pytest

from labrl.errors import DivergenceError
from labrl.loop import make_backend, train
from labrl.progress import ma100_last
from labrl.recipe import load_recipe
from labrl.runs import RunDirectory


def train_run(tmp_path, overrides, name="run", on_episode=None, resume=False, run_dir=None):
    recipe = load_recipe(None, overrides)
    run_dir = run_dir or RunDirectory.create(tmp_path, name)
    with make_backend(recipe) as backend:
        summary = train(recipe, backend, run_dir, on_episode, resume)
    return run_dir, summary


@pytest.mark.parametrize("bootstrap_truncated", [True, False])
def test_time_limit_is_terminal_only_when_the_recipe_says_so(tmp_path, bootstrap_truncated):
    # MountainCar never reaches the flag in 6 steps: the episode ends by its time limit
    run_dir, summary = train_run(
        tmp_path,
        [
            "env.id=MountainCar-v0",
            "env.kwargs={max_episode_steps: 6}",
            f"agent.bootstrap_truncated={str(bootstrap_truncated).lower()}",
            "agent.batch=2",
            "run.episodes=1",
        ],
    )
    assert summary["episodes"] == 1 and summary["status"] == "completed"
    (row,) = run_dir.read_episodes()
    assert (row["steps"], row["return"], row["total_steps"]) == ("6", "-6.0", "6")
    memory = run_dir.load_state()["memory"]  # saved at the last episode
    assert memory["size"] == 6
    # only the time-limit step may be stored as terminal, and only when asked
    assert not memory["terminated"][:5].any()
    assert bool(memory["terminated"][5]) is (not bootstrap_truncated)
    # the stored next state is the one the next step acted on (one node vector, two uses)
    assert np.array_equal(memory["next_index"][:5], memory["v_index"][1:6])


def test_diverging_weights_stop_the_run_before_the_episode_is_recorded(tmp_path):
    rd = RunDirectory.create(tmp_path, "run")
    with pytest.raises(DivergenceError, match="NaN/inf at step"):
        train_run(tmp_path, ["run.episodes=6", "agent.alpha=5", "agent.batch=32"], run_dir=rd)
    rows = rd.read_episodes()
    assert len(rows) < 6
    _, weights = rd.load_checkpoint()
    assert np.isfinite(weights).all()  # checkpoints hold only finite weights


def test_an_interrupted_run_resumes_bit_for_bit(tmp_path):
    overrides = ["run.episodes=12", "run.state_interval_s=1e9"]

    def stop_at_7(row):
        if row["episode"] == 7:
            raise KeyboardInterrupt

    rd = RunDirectory.create(tmp_path, "resumed")
    with pytest.raises(KeyboardInterrupt):
        train_run(tmp_path, overrides, on_episode=stop_at_7, run_dir=rd)
    assert rd.load_state()["episode"] == 1  # the state is saved after the first episode
    _, summary = train_run(tmp_path, overrides, resume=True, run_dir=rd)
    whole, _ = train_run(tmp_path, overrides, name="whole")
    cols = ["episode", "return", "steps", "epsilon", "train_return", "total_steps"]
    assert [[r[c] for c in cols] for r in rd.read_episodes()] == [
        [r[c] for c in cols] for r in whole.read_episodes()
    ]
    assert np.array_equal(rd.load_checkpoint(12)[1], whole.load_checkpoint(12)[1])
    assert summary["episodes"] == 12


def test_ma100_last_is_the_mean_of_the_last_hundred():
    returns = [float(x) for x in range(150)]
    assert ma100_last(returns) == pytest.approx(np.mean(returns[-100:]))
    assert ma100_last(returns[:3]) == pytest.approx(1.0)
    assert np.isnan(ma100_last([]))


def test_eq4_runs_while_the_reservoir_answers(tmp_path, monkeypatch):
    """Between ``start_batch`` and ``finish_batch`` (on the instruments: while they play
    and acquire) the loop runs Eq. (4) for every trial whose minibatch does not hold the
    pending transition, and the rest after; the run is the one with all of Eq. (4) after."""
    import labrl.agent

    overrides = ["run.episodes=12", "agent.memory=400", "agent.batch=32",
                 "agent.learn_start=32"]  # fmt: skip
    with monkeypatch.context() as m:  # every Eq. (4) after the answer, as without the split
        m.setattr(labrl.agent.Readouts, "learn_ahead", lambda self, trials: ([], list(trials)))
        m.setattr(labrl.agent.Readouts, "learn_deferred", labrl.agent.Readouts.learn)
        reference, _ = train_run(tmp_path, overrides, "reference")
    in_flight, updates = [False], {True: 0, False: 0}
    real_update = labrl.agent.Readouts._update

    def counting_update(self, trials):
        updates[in_flight[0]] += len(trials)
        return real_update(self, trials)

    monkeypatch.setattr(labrl.agent.Readouts, "_update", counting_update)
    recipe = load_recipe(None, overrides)
    run_dir = RunDirectory.create(tmp_path, "split")
    with make_backend(recipe) as backend:
        start, finish = backend.start_batch, backend.finish_batch

        def started(U, active=None):
            pending = start(U, active)
            in_flight[0] = True
            return pending

        def finished(pending):
            in_flight[0] = False
            return finish(pending)

        backend.start_batch, backend.finish_batch = started, finished
        train(recipe, backend, run_dir)
    steps = sum(int(r["steps"]) for r in run_dir.read_episodes())
    assert updates[True] + updates[False] == steps - 31  # one minibatch a step from the 32nd
    assert updates[True] > 0.5 * steps and updates[False] > 0
    assert run_dir.read_episodes() == [
        {**r, "wall_s": s["wall_s"]} for r, s in zip(reference.read_episodes(),
                                                    run_dir.read_episodes(), strict=True)
    ]  # fmt: skip
    assert np.array_equal(reference.load_state()["weights"], run_dir.load_state()["weights"])
