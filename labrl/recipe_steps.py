"""The recipe keys of Eq. (4)'s step schedule and of how the agent explores once it stops
(``agent.alpha_decay``, ``alpha_zero_at``, ``alpha_hold``, ``alpha_shape``,
``greedy_when_stopped``, ``stop_window``, ``stop_margin``, ``stop_gain``, ``stop_patience``,
``stop_retry``;
docs/training.md);
part of :class:`~labrl.recipe.AgentSection`. :class:`ReturnStop` is the rule that starts the
step's fall from the agent's own training returns."""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class StepSchedule(BaseModel):
    """The step after n minibatches, and the epsilon the agent acts with once it stops."""

    model_config = ConfigDict(extra="forbid")

    alpha_decay: int = Field(0, ge=0, description="tau: step alpha / (1 + n / tau) after n "
                             "minibatches (0: a constant alpha, the paper's)")  # fmt: skip
    alpha_zero_at: int = Field(0, ge=0, description="T: the step falls from alpha to 0 over T "
                               "minibatches, then stays 0 (a learner that stops; 0: no such "
                               "schedule)")  # fmt: skip
    alpha_hold: int = Field(0, ge=0, description="H: with alpha_zero_at T, minibatches at alpha "
                            "before the step starts to fall")  # fmt: skip
    greedy_when_stopped: bool = Field(
        False,
        description="with alpha_zero_at: epsilon 0 in the episodes that start after the step "
        "has reached 0 (the readout no longer learns, so nothing is explored for)",
    )
    alpha_shape: Literal["linear", "cosine"] = Field(
        "linear",
        description="with alpha_zero_at T: alpha (1 - f) or alpha (1 + cos(pi f)) / 2, "
        "f = min(max(n - H, 0) / (T - H), 1) after n minibatches",
    )

    stop_window: int = Field(0, ge=0, description="K > 0, with alpha_zero_at: the fall starts "
                             "from the training returns, at the first episode end after H "
                             "minibatches where the mean return of the last K episodes is "
                             "within stop_margin of its best and that best is stop_gain above "
                             "the first K episodes' mean; it lasts T - H minibatches (0: the "
                             "fall starts at H)")  # fmt: skip
    stop_margin: float = Field(0.0, ge=0, description="m: with stop_window, how far below its "
                               "best (return units) the last K episodes' mean may be")  # fmt: skip
    stop_gain: float = Field(0.0, ge=0, description="g: with stop_window, how far the best "
                             "K-episode mean must be above the first (return units)")  # fmt: skip
    stop_patience: int = Field(0, ge=0, description="P: with stop_window, episodes the best "
                               "K-episode mean must have stood unbeaten (0: any)")  # fmt: skip
    stop_retry: bool = Field(False, description="with stop_window: the first K episodes played "
                             "with the step at 0 are checked; a mean below the best K-episode "
                             "mean - m: alpha again until the rule fires again")  # fmt: skip

    @model_validator(mode="after")
    def _one_schedule(self) -> StepSchedule:
        if self.alpha_decay and self.alpha_zero_at:
            raise ValueError("alpha_decay and alpha_zero_at are two step schedules: choose one")
        if self.greedy_when_stopped and not self.alpha_zero_at:
            raise ValueError("greedy_when_stopped needs a step that stops (alpha_zero_at)")
        if self.alpha_zero_at and self.alpha_hold >= self.alpha_zero_at:
            raise ValueError(
                f"alpha_hold ({self.alpha_hold}) must be below alpha_zero_at ({self.alpha_zero_at})"
            )
        if self.stop_window and not self.alpha_zero_at:
            raise ValueError("stop_window needs a step that stops (alpha_zero_at)")
        rule = self.stop_margin or self.stop_gain or self.stop_patience or self.stop_retry
        if rule and not self.stop_window:
            raise ValueError(
                "stop_margin, stop_gain, stop_patience and stop_retry need stop_window"
            )
        return self


class ReturnStop:
    """When the step's fall starts, from the returns G of counted training episodes.

    After episode e, M_e is the mean of G over its last K episodes (e >= K), B_e =
    max(M_K .. M_e) and M_K the first such mean, b_e the episodes since B last rose. The
    fall starts at n0, the minibatch count at the first episode end with n0 >= H,
    B_e >= M_K + g, b_e >= P and M_e >= B_e - m: the last K episodes are near the best this
    learner has played, that best is a gain on its start and has stood for P episodes
    (learning has levelled off). With ``retry``, once K episodes have been played with
    the step at 0 (from n0 + D, D = T - H), their mean M_e is checked: below B_e - m the
    step returns to alpha and the rule waits to fire again; else the weights are kept.
    """

    def __init__(self, window: int, margin: float, gain: float, hold: int, patience: int = 0,
                 fall: int = 1, retry: bool = False):  # fmt: skip
        self.window, self.margin, self.gain, self.hold = window, margin, gain, hold
        self.patience, self.fall, self.retry = patience, fall, retry
        self.since_best = 0  # b_e
        self.returns: deque[float] = deque(maxlen=window)  # the last K returns, oldest first
        self.first: float | None = None  # M_K
        self.best: float | None = None  # B_e
        self.fall_from: int | None = None  # n0, None until the rule fires
        self.previous = 0  # minibatches at the end of the episode before
        self.frozen = 0  # episodes played with the step at 0 since n0
        self.kept = False  # the frozen weights passed the check: nothing moves any more
        self.retries = 0  # times the step returned to alpha

    @classmethod
    def of(cls, schedule: StepSchedule) -> ReturnStop | None:
        """The rule of a recipe's ``agent`` section, None without ``stop_window``."""
        if not schedule.stop_window:
            return None
        return cls(schedule.stop_window, schedule.stop_margin, schedule.stop_gain,
                   schedule.alpha_hold, schedule.stop_patience,
                   schedule.alpha_zero_at - schedule.alpha_hold, schedule.stop_retry)  # fmt: skip

    def fresh(self) -> ReturnStop:
        """The same rule with nothing observed (one per trial)."""
        return ReturnStop(self.window, self.margin, self.gain, self.hold, self.patience,
                          self.fall, self.retry)  # fmt: skip

    def episode_end(self, episode_return: float, updates: int) -> None:
        """Count one finished training episode's return G, ``updates`` minibatches in."""
        n0 = self.fall_from
        played_stopped = n0 is not None and self.previous >= n0 + self.fall
        self.previous = int(updates)
        if self.kept or (n0 is not None and not self.retry):
            return
        self.returns.append(float(episode_return))
        if len(self.returns) < self.window:
            return
        mean = math.fsum(self.returns) / self.window
        self.first = mean if self.first is None else self.first
        if self.best is None or mean > self.best:
            self.best, self.since_best = mean, 0
        else:
            self.since_best += 1
        if n0 is None:
            if (
                updates >= self.hold
                and self.best >= self.first + self.gain
                and self.since_best >= self.patience
                and mean >= self.best - self.margin
            ):
                self.fall_from, self.frozen = int(updates), 0
            return
        if not played_stopped:
            return
        self.frozen += 1
        if self.frozen < self.window:
            return
        if mean >= self.best - self.margin:  # the last K episodes all played the frozen weights
            self.kept = True
        else:
            self.fall_from, self.retries = None, self.retries + 1

    def state(self) -> dict[str, Any]:
        """What ``--resume`` needs (no pickle: an array, floats, ints, bools or None)."""
        return {"returns": np.asarray(self.returns, np.float64), "first": self.first,
                "best": self.best, "since_best": self.since_best, "fall_from": self.fall_from,
                "previous": self.previous, "frozen": self.frozen, "kept": self.kept,
                "retries": self.retries}  # fmt: skip

    def load_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state` returned."""
        self.returns = deque((float(g) for g in np.asarray(state["returns"], np.float64)),
                             maxlen=self.window)  # fmt: skip
        self.first, self.best = state["first"], state["best"]
        self.since_best = int(state["since_best"])
        self.fall_from = None if state["fall_from"] is None else int(state["fall_from"])
        self.previous, self.frozen = int(state["previous"]), int(state["frozen"])
        self.kept, self.retries = bool(state["kept"]), int(state["retries"])
