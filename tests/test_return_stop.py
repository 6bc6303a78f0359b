"""A learner that chooses when its step falls to 0 from its own training returns
(``agent.stop_window`` K, ``stop_margin`` m, ``stop_gain`` g; :class:`ReturnStop`)."""

from __future__ import annotations

import numpy as np
import pytest

from labrl.agent import LinearQAgent
from labrl.errors import RecipeError
from labrl.recipe import load_recipe
from labrl.recipe_steps import ReturnStop
from labrl.runs import RunDirectory
from labrl.trial import Seeds, make_learner
from tests.test_agent import memory_with
from tests.test_loop import train_run

N = 12


def fires_at(returns, updates, window, margin, gain, hold):
    """The rule of docs/training.md written out: the episode index where the fall starts."""
    means = [np.mean(returns[e - window + 1 : e + 1]) for e in range(window - 1, len(returns))]
    for k, mean in enumerate(means):
        e = k + window - 1
        best = max(means[: k + 1])
        if updates[e] >= hold and best >= means[0] + gain and mean >= best - margin:
            return e
    return None


def test_the_fall_starts_near_the_best_window_after_the_hold_and_a_gain():
    rule = ReturnStop(window=3, margin=2.0, gain=10.0, hold=50)
    # flat -200 (no gain), a rise, a dip of 9 below the best window, then back near it
    returns = [-200.0] * 5 + [-150, -120, -110, -110, -140, -140, -140, -112, -111, -110]
    updates = [20 * (e + 1) for e in range(len(returns))]
    fired = []
    for g, n in zip(returns, updates, strict=True):
        rule.episode_end(g, n)
        fired.append(rule.fall_from)
    e = fires_at(returns, updates, 3, 2.0, 10.0, 50)
    # episodes 2-4: past the hold and at their best, but no gain on the start (-200)
    assert e == 5  # the first window 10 above the start: (-200 - 200 - 150) / 3
    assert fired[e] == updates[e] and all(f is None for f in fired[:e])
    assert rule.best == pytest.approx(np.mean(returns[3:6])) and rule.first == -200.0
    # a later hold (episode 9 on) meets the dip: more than m below the best window (8)
    late = ReturnStop(window=3, margin=2.0, gain=10.0, hold=200)
    for g, n in zip(returns, updates, strict=True):
        late.episode_end(g, n)
    e = fires_at(returns, updates, 3, 2.0, 10.0, 200)
    assert e == 14 and late.fall_from == updates[14]  # not in the dip (episodes 9-13)
    long = ReturnStop(window=20, margin=0.0, gain=1e9, hold=0)
    for k in range(45):  # it keeps the last K returns, oldest first
        long.episode_end(float(k), k)
        assert list(long.returns) == [float(j) for j in range(max(k - 19, 0), k + 1)]
    assert long.best == pytest.approx(np.mean(np.arange(25, 45)))
    flat = ReturnStop(window=3, margin=5.0, gain=10.0, hold=0)
    for n in range(30):  # a run that never improves on its start never stops
        flat.episode_end(-200.0, n)
    assert flat.fall_from is None


def test_the_agent_holds_alpha_until_the_rule_fires_then_falls_over_t_minus_h():
    rng = np.random.default_rng(0)
    m = memory_with(rng, 100, N, 3)
    w0 = rng.uniform(-0.1, 0.1, (3, N)).astype(np.float32)
    rule = ReturnStop(window=1, margin=0.0, gain=0.0, hold=2)
    agent = LinearQAgent(w0.copy(), 0.4, 0.95, np.random.default_rng(1), alpha_zero_at=6,
                         alpha_hold=2, return_stop=rule)  # fmt: skip
    for _ in range(5):  # past H: without the rule the step would be 0.4 * (1 - 3 / 4)
        agent.learn(m, 8)
    assert agent.step_size() == 0.4 and not agent.stopped
    rule.episode_end(-10.0, agent.updates)  # fires at n0 = 5: the fall over 6 - 2 minibatches
    assert rule.fall_from == 5
    for k in range(4):
        assert agent.step_size() == pytest.approx(0.4 * (1 - k / 4))
        agent.learn(m, 8)
    assert agent.stopped and agent.step_size() == 0.0
    frozen = agent.weights.copy()
    agent.learn(m, 8)
    assert np.array_equal(agent.weights, frozen)


def test_the_recipe_keys_reach_the_agent_and_need_a_step_that_stops():
    keys = ["agent.alpha_zero_at=300", "agent.alpha_hold=100", "agent.stop_window=20",
            "agent.stop_margin=5", "agent.stop_gain=20"]  # fmt: skip
    agent, _ = make_learner(load_recipe(None, keys), Seeds(0), 2, 10)
    rule = agent.return_stop
    assert (rule.window, rule.margin, rule.gain, rule.hold) == (20, 5.0, 20.0, 100)
    assert make_learner(load_recipe(None, keys[:2]), Seeds(0), 2, 10)[0].return_stop is None
    with pytest.raises(RecipeError, match="stop_window"):
        load_recipe(None, ["agent.stop_window=20"])
    with pytest.raises(RecipeError, match="stop_window"):
        load_recipe(None, keys[:2] + ["agent.stop_margin=5"])


def test_the_rule_in_the_loop_and_a_resume_give_the_same_run(tmp_path):
    overrides = ["run.episodes=14", "run.state_interval_s=0", "agent.batch=16",
                 "agent.alpha_hold=100", "agent.alpha_zero_at=250", "agent.stop_window=3",
                 "agent.greedy_when_stopped=true"]  # fmt: skip
    whole, _ = train_run(tmp_path, overrides, name="whole")
    rows = whole.read_episodes()
    returns = [float(r["train_return"]) for r in rows]  # the G the agent saw
    updates = [int(r["total_steps"]) - 16 + 1 for r in rows]  # minibatches by each episode end
    e = fires_at(returns, updates, 3, 0.0, 0.0, 100)
    assert e is not None and 3 <= e < 10  # the rule fired, from the returns episodes.csv holds
    n0 = whole.load_state()["learner"]["return_stop"]["fall_from"]
    assert n0 == updates[e]
    first_greedy = next(k for k, n in enumerate(updates) if n >= n0 + 150) + 1
    eps = [float(r["epsilon"]) for r in rows]
    assert (
        first_greedy < len(rows)
        and eps[first_greedy - 1] > 0
        and eps[first_greedy:] == [0.0] * (len(rows) - first_greedy)
    )

    def stop_before_it_fires(row):
        if row["episode"] == e - 1:  # (from 1) the state holds part of the window that fires
            raise KeyboardInterrupt

    rd = RunDirectory.create(tmp_path, "resumed")
    with pytest.raises(KeyboardInterrupt):
        train_run(tmp_path, overrides, on_episode=stop_before_it_fires, run_dir=rd)
    assert rd.load_state()["learner"]["return_stop"]["fall_from"] is None
    train_run(tmp_path, overrides, resume=True, run_dir=rd)
    cols = ["episode", "return", "steps", "epsilon", "total_steps"]
    assert [[r[c] for c in cols] for r in rd.read_episodes()] == [
        [r[c] for c in cols] for r in rows
    ]
    assert np.array_equal(rd.load_checkpoint(14)[1], whole.load_checkpoint(14)[1])
    assert rd.load_state()["learner"]["return_stop"]["fall_from"] == n0


def test_frozen_weights_that_play_worse_than_the_best_window_learn_again():
    rule = ReturnStop(window=2, margin=1.0, gain=0.0, hold=0, fall=10, retry=True)
    returns = [-100, -100, -150, -150, -150, -150, -100, -100, -99, -99, -99, -99, -200, -200]
    fall_from = []
    for e, g in enumerate(returns):
        rule.episode_end(float(g), 5 * (e + 1))
        fall_from.append(rule.fall_from)
    # fires at episode 1 (n0 = 10); the step is 0 from minibatch 20, so episodes 4 and 5
    # are the first two played stopped: their mean -150 is below -100 - 1, alpha again
    assert fall_from[1:6] == [10, 10, 10, 10, None] and rule.retries == 1
    # back within m of the best at episode 7 (n0 = 40); episodes 10, 11 played stopped
    # at -99: kept for good, whatever is played after
    assert fall_from[6:8] == [None, 40] and rule.kept and fall_from[-1] == 40
    once = ReturnStop(window=2, margin=1.0, gain=0.0, hold=0, fall=10)
    for e, g in enumerate(returns):
        once.episode_end(float(g), 5 * (e + 1))
    assert once.fall_from == 10 and once.retries == 0  # without retry the first stop stays
    resumed = rule.fresh()
    resumed.load_state(rule.state())
    listed = [{k: getattr(v, "tolist", lambda v=v: v)() for k, v in r.state().items()}
              for r in (rule, resumed)]  # fmt: skip
    assert listed[0] == listed[1] and listed[0]["retries"] == 1
