"""Matching and plan selection (section II.B, "Control in S-Learning is straightforward").

"All sequences that contain the most recently observed state(s) and terminate in a goal
state are candidates for plans. The Planner selects one plan from the candidate set on the
basis of some criterion, say distance to goal or past success rate."

Here a candidate is an index row (a stored state of some sequence at some position) that
matches the current state by Eq. 1 and from which the sequence goes on to reach a state
satisfying the goals in force. Goals may change, so "terminates in a goal" is judged on the
stored states against the current goals (a :class:`GoalView`), not fixed at storage time:
a trail that passes through a newly chosen goal state serves as a plan to it (the dynamic
TD problem of section I.A). The plan is the sequence's commands from that position up to
the goal, and the move at which the goal is expected.

Selection (``select``): ``"length"`` takes the fewest remaining moves, then the highest
weight; ``"weight"`` the highest weight, then the fewest moves. Ties go to the higher Eq. 1
similarity. A candidate whose failure the library predicts (the current state matches a
stored failure of that sequence from that position) comes after every other candidate.
With ``history`` = k > 1 the k most recent states must match consecutive stored states.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slearn.shared.goals import GoalSet
from slearn.shared.growable import Growable
from slearn.shared.library import FAILURE, KIND_CODE, SequenceLibrary, position_key
from slearn.shared.similarity import overlap_matches

SELECT_RULES = ("length", "weight")


@dataclass
class Plan:
    """A course of action taken from the library: commands and when the goal is expected."""

    seq_id: int
    offset: int
    commands: np.ndarray
    similarity: float
    weight: float
    candidates: int
    """How many candidate rows the match had (a figure worth watching)."""

    @property
    def expected(self) -> int:
        return len(self.commands)


class GoalView:
    """For every stored state: moves to the first later goal state in its sequence.

    ``to_goal[row]`` is 0 when the row's state satisfies the goals, k >= 1 when the state k
    rows later in the same sequence is the first that does, -1 when none does. It is kept
    current lazily: new rows are evaluated on the next :meth:`refresh`.
    """

    def __init__(self, library: SequenceLibrary, goals: GoalSet):
        self.library = library
        self.goals = goals
        self.to_goal = Growable(np.int16)

    def set_goals(self, goals: GoalSet) -> None:
        if goals.fingerprint != self.goals.fingerprint:
            self.goals = goals
            self.to_goal = Growable(np.int16)

    def refresh(self) -> np.ndarray:
        lib = self.library
        lo, hi = len(self.to_goal), lib.index.n_rows
        if hi > lo:
            # Rows of one sequence are consecutive and added together, so [lo, hi) holds
            # whole sequences; propagate "goal k rows ahead" backwards, at most N + 1 times.
            is_goal = self.goals.mask_packed(lib.index.packed_rows()[lo:hi])
            left = lib.row_left.view[lo:hi]
            tg = np.where(is_goal, 0, -1).astype(np.int16)
            for _ in range(int(left.max(initial=0))):
                nxt = np.append(tg[1:], -1)
                tg = np.where(is_goal, 0, np.where((left > 0) & (nxt >= 0), nxt + 1, -1)).astype(np.int16)
            self.to_goal.extend(tg)
        return self.to_goal.view


def select_plan(
    library: SequenceLibrary,
    view: GoalView,
    recent: list[np.ndarray],
    select: str = "length",
    history: int = 1,
    threshold: float | None = None,
    avoid_predicted: bool = False,
) -> Plan | None:
    """The best plan for the most recent state(s), or None when no candidate matches.

    A candidate that a matching failure record predicts to fail is taken only when every
    candidate is so predicted; with ``avoid_predicted`` it is not taken at all (None).
    """
    if select not in SELECT_RULES:
        raise ValueError(f"select must be one of {SELECT_RULES}")
    state = recent[-1]
    rows = library.index.query(state, threshold)
    if not rows.size:
        return None
    to_goal = view.refresh()
    seq_of = library.row_seq.view[rows]
    pos = library.row_pos.view[rows].astype(np.int64)

    # Failures predicted from here: the (source sequence, source position) each matching
    # failure record stands for.
    fail = library.row_kind.view[rows] == KIND_CODE[FAILURE]
    predicted = library.seq_failure_key.view[seq_of[fail]] + pos[fail]

    tg = to_goal[rows].astype(np.int64)
    keep = tg >= 1
    if history > 1:
        keep &= _history_matches(library, rows, pos, recent, history, threshold)
    if not keep.any():
        return None
    rows, seq_of, pos, tg = rows[keep], seq_of[keep], pos[keep], tg[keep]
    weight = library.seq_weight.view[seq_of]
    demoted = np.isin(position_key(seq_of, pos), predicted) if predicted.size else np.zeros(len(rows), bool)
    primary, secondary = (tg, -weight) if select == "length" else (-weight, tg)
    order = np.lexsort((secondary, primary, demoted))
    best = order[0]
    if avoid_predicted and demoted[best]:
        return None
    ties = order[(demoted[order] == demoted[best]) & (primary[order] == primary[best]) & (secondary[order] == secondary[best])]
    shared = library.index.overlaps(state, rows[ties])
    sims = shared / np.maximum(np.minimum(library.row_nnz.view[rows[ties]], len(state)), 1)
    pick = ties[int(np.argmax(sims))]
    seq = library.sequences[int(seq_of[pick])]
    p0 = int(pos[pick])
    return Plan(
        seq_id=seq.id,
        offset=p0,
        commands=seq.commands[p0 : p0 + int(tg[pick])].copy(),
        similarity=float(sims.max()),
        weight=float(weight[pick]),
        candidates=int(len(rows)),
    )


def _history_matches(library, rows, pos, recent, history, threshold) -> np.ndarray:
    """Whether the states before each candidate row match the states observed before now."""
    t = library.config.threshold if threshold is None else threshold
    ok = np.ones(len(rows), dtype=bool)
    for back in range(1, min(history, len(recent))):
        prev_state = recent[-1 - back]
        has = pos >= back
        ok &= has
        idx = np.flatnonzero(ok)
        if not idx.size:
            break
        prev_rows = rows[idx] - back
        shared = library.index.overlaps(prev_state, prev_rows)
        m = np.minimum(library.row_nnz.view[prev_rows], len(prev_state))
        ok[idx] = overlap_matches(shared, m.astype(np.int64), t)
    return ok
