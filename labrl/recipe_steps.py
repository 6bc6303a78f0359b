"""The recipe keys of Eq. (4)'s step schedule and of how the agent explores once it stops
(``agent.alpha_decay``, ``alpha_zero_at``, ``alpha_hold``, ``alpha_shape``,
``greedy_when_stopped``; docs/training.md); part of
:class:`~labrl.recipe.AgentSection`."""

from __future__ import annotations

from typing import Literal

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
        return self
