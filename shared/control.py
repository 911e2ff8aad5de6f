"""One control step of BECCA (Fig. 1) for one World: a state in, a command or an episode out.

Every runner drives a World through :class:`Control` and nothing else, so the serial runner
(``slearn learn``, function calls) and the Planner service (``slearn planner``, Zenoh
messages) make the same decisions from the same states. A step takes the state a World
reports after its ``move``-th command of the task (move 0: the start state after a reset)
and runs the stages of the architecture in order: the Planner begins the episode or
observes the state, the Agent judges the goals, the curriculum updates p (Eq. 2, section
II.C.2), and either the episode ends (its report goes to the S-Learning Engine) or the
Planner chooses the next command (section II.B).

A reset cuts the episode in progress (:meth:`Control.cut`): a World that went silent with a
command outstanding, a World that came back, a second start state. A cut episode is
discarded, not reported: its last command may or may not have moved the World, so its trail
is not one the Engine can trust. Its moves still counted in Eq. 2, as they did when made.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from slearn.shared.curriculum import Curriculum
from slearn.shared.episode import Episode


class Learner(Protocol):
    """What a runner drives: the S-Learning Planner or a baseline (``shared/qlearning.py``)."""

    def begin_episode(self, state: np.ndarray, progress: float = 0.0) -> None: ...
    def act(self, state: np.ndarray) -> np.ndarray: ...
    def observe(self, next_state: np.ndarray) -> bool: ...
    def end_episode(self) -> Episode | None: ...


@dataclass(frozen=True)
class Step:
    """What one control step decided."""

    command: np.ndarray | None = None
    """The command the World executes next; None when the episode ended (or the state was stale)."""
    reached: bool = False
    """Whether the state reached the Agent's goals."""
    ended: bool = False
    """The state ended the episode (goal reached, or the World terminated or truncated it)."""
    episode: Episode | None = None
    """The ended episode's report for the Engine (None from learners that keep none)."""


STALE = Step()
"""The answer to a state this control did not wait for (a late or repeated one): nothing to do."""


class Control:
    """BECCA's loop for one World: the Planner (or a baseline) and the curriculum of Eq. 2.

    The counters are this World's: ``moves`` observed, ``episodes`` ended, ``successes``
    among them, ``cut`` episodes discarded by a reset.
    """

    def __init__(self, learner: Learner, curriculum: Curriculum):
        self.learner = learner
        self.curriculum = curriculum
        self.moves = 0
        self.episodes = 0
        self.successes = 0
        self.cut_episodes = 0
        self.issued = 0
        """Commands issued in the episode in progress: the ``move`` of the state awaited."""
        self.active = False
        """An episode is in progress (begun, not ended or cut)."""

    def step(self, state: np.ndarray, move: int, terminated: bool = False, truncated: bool = False) -> Step:
        """Advance by the state the World reports after its ``move``-th command of the task."""
        if move == 0:
            self.cut()  # a start state ends whatever episode was in progress
            self.learner.begin_episode(state, self.curriculum.p)  # Planner: the trail starts here
            self.active = True
        else:
            if not self.active or move != self.issued:
                return STALE  # the answer to a command this control did not send
            reached = self.learner.observe(state)  # Planner: extend the trail, close a plan; Agent: goals?
            self.curriculum.update(reached)  # Eq. 2: p follows the successes of the last moves
            self.moves += 1
            if reached or terminated or truncated:
                return self._end(reached)  # the episode's report, for the Engine
        self.issued += 1
        return Step(command=self.learner.act(state))  # Planner: follow the plan, find one, or explore

    def _end(self, reached: bool) -> Step:
        self.active, self.issued = False, 0
        self.episodes += 1
        self.successes += reached
        return Step(reached=reached, ended=True, episode=self.learner.end_episode())

    def cut(self) -> bool:
        """Discard the episode in progress, if any; return whether there was one.

        The learner's partial trail is dropped when the next episode begins.
        """
        if not self.active:
            return False
        self.active, self.issued = False, 0
        self.cut_episodes += 1
        return True
