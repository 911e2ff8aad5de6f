"""The Agent of BECCA (section II.A.1): it sets the goals the Planner pursues.

Goals are raw-channel conditions (:mod:`slearn.shared.goals`). Several may be in force at once,
and they may change between any two moves; every change bumps ``version`` so the Planner
and the reports can tell which goals a move was judged against.
"""

from __future__ import annotations

from slearn.shared.goals import GoalSet


class Agent:
    """Holds the goals in force; replace or extend them at any time."""

    def __init__(self, goals: GoalSet):
        self.goals = goals
        self.version = 0

    def set_goals(self, goals: GoalSet) -> None:
        self.goals = goals
        self.version += 1

    def reached(self, state) -> bool:
        return self.goals.satisfied(state)
