"""What a Planner reports to the S-Learning Engine once per episode.

An :class:`Episode` is the trail of one task attempt: the states it observed, the commands
the Planner issued, whether it ended in a goal, and the outcome of every plan it executed
(which library sequence the plan came from, where in it, and whether the goal came as
predicted). The Engine turns it into library changes (section II.B): reinforce or weaken
the sequences behind the plans, append a failed plan's events so the same failure can be
predicted, append the successful trail when it is new.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PlanOutcome:
    """One executed plan: library sequence ``seq_id`` followed from position ``offset``."""

    seq_id: int
    offset: int
    start: int
    """Move index in the episode at which the plan's first command was issued."""
    expected: int
    """Number of moves after ``start`` at which the goal was predicted."""
    end: int
    """Move index after the plan's last executed move (events [start, end) belong to it)."""
    success: bool


@dataclass
class Episode:
    """The trail of one task attempt, s_0 c_0 s_1 ... c_{T-1} s_T."""

    states: list[np.ndarray]
    commands: np.ndarray
    goal_reached: bool
    plans: list[PlanOutcome] = field(default_factory=list)
    worker: str = ""
    progress: float = 0.0

    def __post_init__(self):
        self.commands = np.asarray(self.commands, dtype=np.int64)
        if len(self.commands) != len(self.states) - 1:
            raise ValueError(f"{len(self.states)} states need {len(self.states) - 1} commands, got {len(self.commands)}")

    @property
    def moves(self) -> int:
        return len(self.states) - 1
