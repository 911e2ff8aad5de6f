"""Daisy-chaining library sequences into novel plans (section II.B, beyond the paper).

"Other, more sophisticated control methods based on the sequence library are possible as
well. For instance, daisy-chaining sequences together, creating trees of possible plans,
would allow the Planner to create novel plans and generate a series of sub-goals."

:func:`select_plan` needs one stored sequence that matches the current state and goes on to
a goal state. When none does, :func:`chain_plan` searches the library as a graph:

- a *node* is an index row (one stored state of one sequence);
- *follow* (one move): from a row to the next row of its sequence, with the command stored
  between them;
- *jump* (no move): from a row reached by following to any row whose stored state matches
  it by Eq. 1 (an index query), i.e. the state this trail arrives at is one another trail
  passed through, so the other trail's commands may be taken from there. A jump must follow
  at least one move: jumping straight from the rows that match the current state would only
  loosen the match (two Eq. 1 hops at 0.93 are not one), not chain anything.

The search runs breadth first by moves (jumps cost none), so the first goal found is the
fewest-moves chain, and it stops as soon as no later layer can be shorter. It is bounded by
``max_moves`` (the World resets after 10 moves without the goal), ``max_jumps`` and
``max_queries`` (index queries, its cost). Goals are judged on the stored states against
the goals in force (the Planner's :class:`GoalView`), as in plan selection.

The plan is reported as a plan of the sequence whose row matched the current state (its
first segment), from that row: that is where the Planner's state met the library, as for a
plan from :func:`select_plan`, so the Engine reinforces or weakens the entry point it came
through, and a chain that succeeds leaves its trail in the library as a new sequence. A
chain that fails leaves a failure record of its moves along that first sequence only (the
Planner ends the outcome at the first jump): the later moves followed other sequences, and
the record's positions must be the first sequence's own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slearn.shared.library import SequenceLibrary
from slearn.shared.plans import GoalView, Plan

FOLLOW, JUMP = 1, 2


@dataclass
class ChainConfig:
    """Bounds of the chain search."""

    max_moves: int = 10
    """Longest chained plan in moves (the World resets after 10 moves without the goal)."""
    max_jumps: int = 2
    """Most jumps between sequences in one plan (2: three segments)."""
    max_queries: int = 32
    """Most index queries (jump look-ups) per search: the bound on its cost."""
    threshold: float | None = None
    """Eq. 1 threshold for matches and jumps (default: the library's)."""


@dataclass
class ChainedPlan(Plan):
    """A plan made of several library segments; ``segments`` are (sequence id, first
    position, moves) in the order executed."""

    segments: tuple = ()

    @property
    def jumps(self) -> int:
        return max(len(self.segments) - 1, 0)


def chain_plan(library: SequenceLibrary, view: GoalView, state: np.ndarray,
               config: ChainConfig | None = None) -> ChainedPlan | None:
    """The fewest-moves chain of library sequences from ``state`` to the goals, or None."""
    cfg = config or ChainConfig()
    start = library.index.query(state, cfg.threshold)
    if not start.size:
        return None
    to_goal = view.refresh().astype(np.int64)
    left = library.row_left.view
    n = library.index.n_rows
    parent = np.full(n, -1, np.int64)
    how = np.zeros(n, np.int8)  # 0: not reached, FOLLOW, JUMP; start rows get FOLLOW's parent -1
    jumps = np.zeros(n, np.int16)
    seen = np.zeros(n, bool)
    seen[start] = True
    layer, followed = start, np.empty(0, np.int64)
    best_total, best_row, queries = None, -1, 0
    for depth in range(cfg.max_moves + 1):
        if followed.size and queries < cfg.max_queries:
            layer = np.concatenate([layer, _jump(library, followed, to_goal, left, jumps, cfg, seen, parent, how,
                                                 cfg.max_queries - queries)])
            queries += min(followed.size, cfg.max_queries - queries)
        tg = to_goal[layer]
        total = np.where(tg >= 0, depth + tg, np.iinfo(np.int64).max)
        total[total < 1] = np.iinfo(np.int64).max  # a goal state matched now is no plan
        if total.size and total.min() <= cfg.max_moves and (best_total is None or total.min() < best_total):
            i = int(np.argmin(total))
            best_total, best_row = int(total[i]), int(layer[i])
        if best_total is not None and best_total <= depth + 1:
            break  # every later completion takes at least depth + 1 moves
        nxt = layer[(left[layer] > 0) & (tg < 0)] + 1
        nxt = np.unique(nxt[~seen[nxt]])
        seen[nxt] = True
        parent[nxt], how[nxt] = nxt - 1, FOLLOW
        jumps[nxt] = jumps[nxt - 1]
        layer = followed = nxt
        if not layer.size:
            break
    if best_total is None:
        return None
    return _plan(library, state, best_row, to_goal, parent, how, int(start.size))


def _jump(library, rows, to_goal, left, jumps, cfg, seen, parent, how, budget) -> np.ndarray:
    """Rows reached by one jump from ``rows`` (reached by following), marked seen."""
    rows = rows[(jumps[rows] < cfg.max_jumps) & (to_goal[rows] < 0)][:budget]
    found = []
    for r in rows:
        targets = library.index.query(library.state(int(r)), cfg.threshold)
        targets = targets[~seen[targets]]
        last = jumps[r] + 1 >= cfg.max_jumps
        # Keep only targets that can still lead somewhere: a goal ahead in their sequence,
        # or (with jumps left) at least one more move to follow before the next jump.
        useful = (to_goal[targets] >= 1) | (~last & (left[targets] > 0))
        targets = targets[useful]
        if not targets.size:
            continue
        seen[targets] = True
        parent[targets], how[targets], jumps[targets] = r, JUMP, jumps[r] + 1
        found.append(targets)
    return np.concatenate(found) if found else np.empty(0, np.int64)


def _plan(library, state, row, to_goal, parent, how, candidates) -> ChainedPlan:
    """Walk back from the completing row to the start row; the commands and segments."""
    path = [row]
    while parent[path[-1]] >= 0:
        path.append(int(parent[path[-1]]))
    path.reverse()
    seq_of, pos_of = library.row_seq.view, library.row_pos.view
    commands, segments = [], []
    seg_start = path[0]
    for a, b in zip(path, path[1:]):
        if how[b] == FOLLOW:
            commands.append(library.sequences[int(seq_of[a])].commands[int(pos_of[a])])
        else:  # a jump ends the segment that arrived at a
            segments.append((int(seq_of[seg_start]), int(pos_of[seg_start]), int(pos_of[a] - pos_of[seg_start])))
            seg_start = b
    tail = int(to_goal[row])
    last = library.sequences[int(seq_of[row])]
    p = int(pos_of[row])
    commands.extend(last.commands[p : p + tail])
    segments.append((int(seq_of[seg_start]), int(pos_of[seg_start]), int(pos_of[row] - pos_of[seg_start]) + tail))
    first = int(path[0])
    nnz = int(library.row_nnz.view[first])
    shared = int(library.index.overlaps(state, np.array([first]))[0])
    first_seq = library.sequences[int(seq_of[first])]
    return ChainedPlan(
        seq_id=first_seq.id,
        offset=int(pos_of[first]),
        commands=np.array(commands, dtype=np.int64).reshape(len(commands), -1),
        similarity=shared / max(min(nnz, len(state)), 1),
        weight=float(first_seq.weight),
        candidates=candidates,
        segments=tuple(segments),
    )
