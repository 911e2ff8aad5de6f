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
similarity. ``"similarity"`` takes the candidate most like the current state first (the
nearest stored case), then the fewest moves, then the weight. ``"nearest"`` does the same
by the number of channels in which the two states differ (on in one, off in the other):
Eq. 1 divides by the smaller state, so a state that holds another (the same arm with the
block in view beside it, the stored one with the hand over the block) has sigma 1 with it,
and only a count both ways tells the nearer block. The fast selection's walk knows only the
first two rules, so the last two are the exhaustive selection. A candidate whose failure
the library predicts (the current state matches a stored failure of that sequence from that
position) comes after every other candidate.
With ``history`` = k > 1 the k most recent states must match consecutive stored states.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slearn.shared.goals import GoalSet
from slearn.shared.growable import Growable
from slearn.shared.library import FAILURE, KIND_CODE, SequenceLibrary, position_key
from slearn.shared.similarity import required_overlap

SELECT_RULES = ("length", "weight", "similarity", "nearest")
FAST_RULES = ("length", "weight")
"""The rules that :func:`select_plan_fast` finds without the candidate set."""


@dataclass
class Plan:
    """A course of action taken from the library: commands and when the goal is expected."""

    seq_id: int
    offset: int
    commands: np.ndarray
    similarity: float
    weight: float
    candidates: int | None
    """How many candidate rows the match had (a figure worth watching); None from
    :func:`select_plan_fast`, which does not look at them all."""
    predicted_failure: bool = False
    """A stored failure record of this candidate matches the state: it was taken because
    every candidate is so predicted."""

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
        self._keys: dict[str, SelectionKeys] = {}

    def set_goals(self, goals: GoalSet) -> None:
        if goals.fingerprint != self.goals.fingerprint:
            self.goals = goals
            self.to_goal = Growable(np.int16)
            self._keys = {}

    def selection_keys(self, select: str) -> "SelectionKeys":
        """The static selection keys for these goals and one rule, current with the library."""
        keys = self._keys.get(select)
        if keys is None:
            keys = self._keys[select] = SelectionKeys(self.library, select)
        keys.sync(self.refresh())
        return keys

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
    sigma = None
    if select in ("similarity", "nearest"):
        sigma, apart = _likeness(library, state, rows)
        primary, secondary = (-sigma if select == "similarity" else apart), tg
        order = np.lexsort((-weight, tg, primary, demoted))
    else:
        primary, secondary = (tg, -weight) if select == "length" else (-weight, tg)
        order = np.lexsort((secondary, primary, demoted))
    best = order[0]
    if avoid_predicted and demoted[best]:
        return None
    ties = order[(demoted[order] == demoted[best]) & (primary[order] == primary[best]) & (secondary[order] == secondary[best])]
    sims = _likeness(library, state, rows[ties])[0] if sigma is None else sigma[ties]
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
        predicted_failure=bool(demoted[best]),
    )


@dataclass
class GuessedPlan(Plan):
    """A plan from a stored state that does *not* match the current one by Eq. 1: the
    nearest stored case beyond the threshold (:func:`guess_plan`)."""


def guess_plan(library: SequenceLibrary, view: GoalView, state: np.ndarray) -> GuessedPlan | None:
    """The plan of the stored state nearest ``state`` among those Eq. 1 does not match.

    For a state that matches nothing: instead of a random command, head the way the most
    similar stored case went. Nearest is the fewest channels on in one state and off in the
    other, then the fewest moves to the goals, then the weight; only stored states with a
    goal ahead count, and only success sequences (a failure record leads nowhere). It
    scans every stored state (some milliseconds for 100,000), so the Planner asks for it once
    a task at most. None when the state matches any stored state (then the Planner's own
    rules apply: a plan, or a predicted failure avoided) or no stored state qualifies.
    """
    n = library.index.n_rows
    if n == 0 or len(state) == 0 or library.index.query(state).size:
        return None
    to_goal = view.refresh()[:n]
    weight = library.seq_weight.view[library.row_seq.view[:n]]  # nan once a sequence is removed
    rows = np.flatnonzero((to_goal >= 1) & np.isfinite(weight) & (library.row_kind.view[:n] != KIND_CODE[FAILURE]))
    if not rows.size:
        return None
    sigma, apart = _likeness(library, state, rows)
    tg = to_goal[rows].astype(np.int64)
    pick = int(np.lexsort((-weight[rows], tg, apart))[0])
    seq = library.sequences[int(library.row_seq.view[rows[pick]])]
    p0 = int(library.row_pos.view[rows[pick]])
    return GuessedPlan(seq_id=seq.id, offset=p0, commands=seq.commands[p0 : p0 + int(tg[pick])].copy(),
                       similarity=float(sigma[pick]), weight=float(seq.weight), candidates=0)


def _likeness(library, state, rows) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1's sigma of ``state`` with each stored row, and the number of channels on in
    one of the two and off in the other."""
    shared = library.index.overlaps(state, rows).astype(np.int64)
    nnz = library.row_nnz.view[rows].astype(np.int64)
    return shared / np.maximum(np.minimum(nnz, len(state)), 1), len(state) + nnz - 2 * shared


def _history_matches(library, rows, pos, recent, history, threshold) -> np.ndarray:
    """Whether the states before each candidate row match the states observed before now."""
    ok = np.ones(len(rows), dtype=bool)
    for back in range(1, min(history, len(recent))):
        prev_state = recent[-1 - back]
        has = pos >= back
        ok &= has
        idx = np.flatnonzero(ok)
        if not idx.size:
            break
        ok[idx] = library.rows_match(prev_state, rows[idx] - back, threshold)
    return ok


# -- selection without the candidate set ----------------------------------------------------


def select_plan_fast(
    library: SequenceLibrary,
    view: GoalView,
    recent: list[np.ndarray],
    select: str = "length",
    history: int = 1,
    threshold: float | None = None,
    avoid_predicted: bool = False,
) -> Plan | None:
    """The plan :func:`select_plan` returns (``candidates`` aside), without its candidate set.

    A walk of the index keeps the best candidate so far and skips every subtree that cannot
    beat it (:mod:`slearn.shared.plans_numba`). Without numba, or for a library beyond what
    the kernels assume (a sequence of more than 1024 rows, ids from 2**53), it is
    :func:`select_plan`.
    """
    if select not in SELECT_RULES:
        raise ValueError(f"select must be one of {SELECT_RULES}")
    index = library.index
    nb = _kernels(index)
    if nb is None or select not in FAST_RULES or library.longest > 1024 or library.next_id >= 2**53:
        return select_plan(library, view, recent, select, history, threshold, avoid_predicted)
    req = index._req(threshold)  # refuses a threshold below the build threshold, as query does
    n_back = max(0, min(history, len(recent)) - 1)
    q, packed, qd = index.query_bits(recent[-1])
    if q.size == 0 or index.n_rows == 0:
        return None
    earlier = _pack_states(index, recent[-2 : -2 - n_back : -1])  # the newest first
    keys = view.selection_keys(select)
    to_goal = view.to_goal.view
    forests, tail_start, words, sizes, live = index.walk_parts()
    t = library.config.threshold if threshold is None else threshold
    req_h = _required_table(index.n_channels, float(t)) if n_back else req
    earlier_n = np.array([len(recent[-1 - b]) for b in range(1, n_back + 1)], np.int64)
    ctx = (words, packed.view(np.uint64), live, library.row_pos.view, sizes, library.row_pred_head.view,
           library.row_pred_next.view, earlier, earlier_n, req_h)
    best_i, best_f = np.zeros(3, np.int64), np.zeros(3, np.float64)
    for forest, fk in zip(forests, keys.forests):
        if len(forest.roots):
            nb.best_in_forest(forest.tables(), fk.root_words.view, fk.nb_p.view, fk.nb_s.view, fk.pos_p.view, fk.pos_s.view,
                              qd, len(q), req, ctx, best_i, best_f)
    nb.best_in_rows(tail_start, index.n_rows, keys.code, to_goal, library.row_seq.view, library.seq_weight.view,
                    ctx[1], len(q), req, ctx, best_i, best_f)
    if not best_i[0] or (avoid_predicted and best_i[1]):
        return None
    row = int(best_i[2])
    seq = library.sequences[int(library.row_seq.view[row])]
    p0 = int(library.row_pos.view[row])
    return Plan(seq_id=seq.id, offset=p0, commands=seq.commands[p0 : p0 + int(to_goal[row])].copy(),
                similarity=float(best_f[2]), weight=float(library.seq_weight.view[seq.id]), candidates=None,
                predicted_failure=bool(best_i[1]))


class _ForestKeys:
    """Static keys at the positions of one forest of the index, and their bounds per node."""

    def __init__(self, generation: int, n_words: int):
        self.generation = generation
        self.root_words = Growable(np.uint64, (n_words,))
        self.pos_p, self.pos_s = Growable(np.float64), Growable(np.float64)
        self.pos_leaf = Growable(np.int64)
        self.nb_p, self.nb_s = Growable(np.float64), Growable(np.float64)
        self.parent = Growable(np.int64)
        self.loosened = 0


class SelectionKeys:
    """The static part of plan selection's key (section II.B's criterion: distance to goal,
    then weight, or weight first) at every indexed row, with a lower bound per tree node.

    It follows the library and its index: new trees get their keys when built, a weight
    change (the library's ``weight_log``) rekeys that sequence's rows and lowers the bounds
    above them; a cleared forest, a restarted log or new goals (a new :class:`GoalView`
    state) start it over. Bounds only loosen when weights fall; past a quarter of the
    positions loosened, a forest's bounds are recomputed.
    """

    def __init__(self, library: SequenceLibrary, select: str):
        from slearn.shared import plans_numba

        self.library, self.select = library, select
        self.code = plans_numba.RULE_CODE[select]
        self._nb = plans_numba
        self.forests: list[_ForestKeys] = []
        self.slot = Growable(np.int64)  # per row: 2 * position + forest, -1 outside the trees
        self._log = (library.weight_log_epoch, len(library.weight_log))
        self._seen: tuple = ()

    def static_key(self, rows: np.ndarray, to_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As plans_numba.static_key, for many rows."""
        lib = self.library
        tg = to_goal[rows].astype(np.float64)
        w = lib.seq_weight.view[lib.row_seq.view[rows]]
        p, s = (tg, -w) if self.code == 0 else (-w, tg)
        none = (tg < 1) | np.isnan(w)
        return np.where(none, np.inf, p), np.where(none, np.inf, s)

    def sync(self, to_goal: np.ndarray) -> None:
        lib = self.library
        forests, _, words, _, _ = lib.index.walk_parts()
        seen = (lib.index.n_rows, lib.weight_log_epoch, len(lib.weight_log),
                *[(f.generation, len(f.nodes)) for f in forests])
        if seen == self._seen:
            return
        self._seen = seen
        n_words = words.shape[1]
        self.slot.extend(np.full(lib.index.n_rows - len(self.slot), -1))
        epoch, at = self._log
        restart = epoch != lib.weight_log_epoch
        if restart:
            self.forests = []
        while len(self.forests) < len(forests):
            self.forests.append(_ForestKeys(-1, n_words))
        for f, (forest, fk) in enumerate(zip(forests, self.forests)):
            if fk.generation != forest.generation:
                fk = self.forests[f] = _ForestKeys(forest.generation, n_words)
            self._add_trees(f, forest, fk, to_goal)
        if not restart and len(lib.weight_log) > at:
            self._rekey(np.unique(lib.weight_log.view[at:]), forests, to_goal)
        self._log = (lib.weight_log_epoch, len(lib.weight_log))

    def _add_trees(self, f: int, forest, fk: _ForestKeys, to_goal: np.ndarray) -> None:
        first, n_nodes, n_pos = len(fk.nb_p), len(forest.nodes), len(forest.perm)
        if n_nodes == first:
            return
        p0 = len(fk.pos_p)
        rows = forest.perm.view[p0:n_pos]
        p, s = self.static_key(rows, to_goal)
        fk.pos_p.extend(p)
        fk.pos_s.extend(s)
        fk.pos_leaf.grow_zeroed(n_pos - p0)
        for g in (fk.nb_p, fk.nb_s, fk.parent):
            g.grow_zeroed(n_nodes - first)
        self.slot.view[rows] = 2 * np.arange(p0, n_pos) + f
        self._bounds(forest, fk, first)
        t0 = len(fk.root_words)
        self._nb.root_words(forest.nodes.view, forest.d_ent.view, forest.roots.view[t0:],
                            fk.root_words.grow_zeroed(len(forest.roots) - t0))

    def _bounds(self, forest, fk: _ForestKeys, first: int) -> None:
        self._nb.tree_keys(forest.nodes.view, first, forest.perm.view, fk.pos_p.view, fk.pos_s.view,
                           fk.nb_p.view, fk.nb_s.view, fk.parent.view, fk.pos_leaf.view)

    def _rekey(self, seq_ids: np.ndarray, forests, to_goal: np.ndarray) -> None:
        lib = self.library
        rows = [lib.sequences[int(i)].rows for i in seq_ids if int(i) in lib.sequences]
        if not rows:
            return
        rows = np.concatenate(rows)
        slot = self.slot.view[rows]
        for f, (forest, fk) in enumerate(zip(forests, self.forests)):
            mine = slot >= 0
            mine[mine] = (slot[mine] & 1) == f
            pos = slot[mine] >> 1
            ok = pos < len(forest.perm)
            ok[ok] = forest.perm.view[pos[ok]] == rows[mine][ok]  # a rebuilt forest reused the slot
            pos = pos[ok]
            if not pos.size:
                continue
            p, s = self.static_key(forest.perm.view[pos], to_goal)
            self._nb.rekey_positions(pos, p, s, fk.pos_p.view, fk.pos_s.view, fk.nb_p.view, fk.nb_s.view,
                                     fk.parent.view, fk.pos_leaf.view)
            fk.loosened += len(pos)
            if fk.loosened > len(fk.pos_p) // 4:
                self._bounds(forest, fk, 0)
                fk.loosened = 0


def _pack_states(index, states) -> np.ndarray:
    """States packed as index words, one row each (checked)."""
    arrays = [index._check(x, full=False) for x in states]
    packed = np.zeros((len(arrays), index._stride), np.uint8)
    sizes = np.array([len(x) for x in arrays], np.int64)
    channels = np.concatenate(arrays) if sizes.sum() else np.empty(0, np.int64)
    if not index._nb.pack_states(sizes, channels, index.n_channels, packed):
        raise ValueError(f"a state must be strictly increasing channel indices in [0, {index.n_channels})")
    return packed.view(np.uint64)


def _kernels(index):
    if getattr(index, "backend", None) != "numba":
        return None
    from slearn.shared import plans_numba

    return plans_numba


_REQUIRED: dict[tuple[int, float], np.ndarray] = {}


def _required_table(n_channels: int, t: float) -> np.ndarray:
    """required_overlap(m, t) for m = 0 .. n_channels (the history check's threshold)."""
    table = _REQUIRED.get((n_channels, t))
    if table is None:
        if len(_REQUIRED) > 16:
            _REQUIRED.clear()
        table = _REQUIRED[(n_channels, t)] = required_overlap(np.arange(n_channels + 1, dtype=np.int64), t)
    return table
