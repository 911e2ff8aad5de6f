"""Compiling the numba kernels before a service serves.

numba compiles a kernel at its first call, for the types of that call, and keeps the result
in its cache beside the code. On a machine where that cache is empty (a fresh clone) the
index's, plan selection's and the state codec's kernels took 15-20 s to compile in a Planner's
first moves: its Worlds were silent so long that it reset them, again and again, before the
first task went through. :func:`compile_kernels` runs each of them once, through the code
that calls them in service (the library's rules on wire states, its trees, a match, a plan
selection, a state's decode), on a small library of random states with the service's
layout, before the service takes requests; a World does the same with a throwaway World
(:func:`world_compiled`: the arm's kinematics, contact and camera kernels took 20 s in its
first moves). With the cache filled it takes a few tens of ms.
"""

from __future__ import annotations

import time

import numpy as np

from slearn.shared import schemas as S
from slearn.shared.channels import ChannelLayout
from slearn.shared.episode import Episode, PlanOutcome
from slearn.shared.goals import flag_goal
from slearn.shared.index import SimilarityIndex
from slearn.shared.library import SequenceLibrary
from slearn.shared.plans import GoalView, select_plan_fast

TRAILS = 24
"""Success trails of the throwaway library: enough rows for small trees and their merge."""
SMALL = {"flush_rows": 16, "segment_rows": 64}
"""Tree sizes of its index: the same kernels as the defaults', reached with a few rows."""


def compile_kernels(layout: ChannelLayout, n_actuators: int, n_magnitudes: int, seed: int = 0) -> float:
    """Call every kernel once as a service would (see the module doc); the seconds it took."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    k = max(1, layout.size // 12)  # about as dense as the arm's states

    def wire_states(n: int):
        states = [np.sort(rng.choice(layout.size, k, replace=False)).astype(layout.dtype) for _ in range(n)]
        return S.decode_states(layout, [S.encode_state(layout, s, "packed") for s in states])

    library = SequenceLibrary(layout.size, index_factory=lambda n, t: SimilarityIndex(n, t, **SMALL))
    goals = flag_goal(layout.offset("goal")) if "goal" in layout else None
    view = GoalView(library, goals) if goals is not None else None
    for i in range(TRAILS):
        states = wire_states(8)
        commands = rng.integers(0, n_magnitudes, (7, n_actuators))
        library.ingest(Episode(states, commands, True))
        library.ingest(Episode(states, commands, True))  # redundant: the redundancy test's overlaps
        # A plan of the trail just stored that failed: a weight change, then re-keyed selection.
        seq_id = library.next_id - 1
        library.ingest(Episode(states[:3], commands[:2], False, [PlanOutcome(seq_id, 0, 0, 2, 2, False)]))
        if view is not None and i % 8 == 7:
            for state in wire_states(2):
                select_plan_fast(library, view, [state], avoid_predicted=True)
    probe = wire_states(1)
    library.index.query(probe[0])
    S.decode_state(layout, {"f": "packed", "d": layout.encode(probe[0], "packed")[1]})
    return time.perf_counter() - t0


def compiled(world: dict) -> None:
    """:func:`compile_kernels` for a World's description, saying so when it took long (an empty cache)."""
    _said(compile_kernels(ChannelLayout.from_list(world["layout"]), world["n_actuators"], world["n_magnitudes"]))


def world_compiled(world, moves: int = 3) -> None:
    """A World's own kernels (the arm's kinematics, contact and camera), compiled the same way:
    a throwaway World of the same settings, reset and moved ``moves`` times with random
    commands, then closed; the World that serves is a fresh one, its random draws untouched."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    try:
        world.reset(seed=0)
        for _ in range(moves):
            world.step(rng.integers(0, world.n_magnitudes, world.n_actuators))
    finally:
        world.close()
    _said(time.perf_counter() - t0)


def _said(seconds: float) -> None:
    if seconds > 1.0:
        print(f"numba kernels compiled in {seconds:.1f} s (their cache was empty: the next start takes "
              "milliseconds)", flush=True)
