"""Daisy-chaining (section II.B): plans through several library sequences joined at matching states."""

import numpy as np
import pytest

from slearn.shared.agent import Agent
from slearn.shared.chaining import ChainConfig, ChainedPlan, chain_plan
from slearn.shared.goals import GoalSet, StateGoal
from slearn.shared.library import SequenceLibrary
from slearn.shared.planner import Planner, PlannerConfig
from slearn.shared.plans import GoalView, select_plan
from test_library import N, episode, st

NEW_GOAL = GoalSet([StateGoal(tuple(st(6)))])


def library():
    """Three trails to the goal flag; under the new goal (state 6) none leads there from state 1.

    A: 1 -> 2 -> 3 -> 9*      B: 3 -> 5 -> 6 -> 7*      C: 2 -> 10 -> 11 -> 12 -> 6 -> 13*
    From 1: A to 3 (2 moves), jump into B at 3, B to 6 (2 moves): 4 moves. Through C
    (jump at 2) it takes 1 + 4 = 5 moves.
    """
    lib = SequenceLibrary(N)
    lib.ingest(episode([1, 2, 3, 9], [11, 12, 13]))
    lib.ingest(episode([3, 5, 6, 7], [21, 22, 23]))
    lib.ingest(episode([2, 10, 11, 12, 6, 13], [31, 32, 33, 34, 35]))
    assert len(lib) == 3
    return lib


def test_no_single_sequence_reaches_the_goal_but_two_chained_do():
    lib = library()
    view = GoalView(lib, NEW_GOAL)
    assert select_plan(lib, view, [st(1)]) is None
    plan = chain_plan(lib, view, st(1))
    assert isinstance(plan, ChainedPlan)
    assert list(plan.commands[:, 0]) == [11, 12, 21, 22]  # the shortest chain, not C's 5 moves
    assert plan.expected == 4 and plan.jumps == 1
    assert plan.segments == ((0, 0, 2), (1, 0, 2))
    assert (plan.seq_id, plan.offset, plan.similarity) == (0, 0, 1.0)


def test_the_search_is_bounded():
    lib = library()
    view = GoalView(lib, NEW_GOAL)
    assert chain_plan(lib, view, st(1), ChainConfig(max_moves=3)) is None
    assert chain_plan(lib, view, st(1), ChainConfig(max_jumps=0)) is None
    assert chain_plan(lib, view, st(1), ChainConfig(max_queries=0)) is None
    # From state 2 the chain through B (1 + 2 moves) beats C (4 moves) only by jumping.
    plan = chain_plan(lib, view, st(2))
    assert list(plan.commands[:, 0]) == [12, 21, 22]
    assert chain_plan(lib, view, st(99)) is None  # nothing matches


def test_two_jumps_when_three_sequences_are_needed():
    lib = library()
    # D: 5 -> 14 -> 15*, and a new goal at 15: 1 -A-> 3 =B-> 5 =D-> 15 takes 2 + 1 + 2 moves.
    lib.ingest(episode([5, 14, 15], [41, 42]))
    view = GoalView(lib, GoalSet([StateGoal(tuple(st(15, True)))]))
    assert select_plan(lib, view, [st(1)]) is None
    plan = chain_plan(lib, view, st(1))
    assert list(plan.commands[:, 0]) == [11, 12, 21, 41, 42] and plan.jumps == 2
    assert chain_plan(lib, view, st(1), ChainConfig(max_jumps=1)) is None


def test_planner_falls_back_to_a_chain_and_the_library_learns_the_new_trail():
    lib = library()
    for chain in (False, True):
        planner = Planner(lib, Agent(NEW_GOAL), 2, 50, PlannerConfig(daisy_chain=chain, careless=0.0), seed=0)
        planner.begin_episode(st(1))
        cmd = planner.act(st(1))
        if not chain:
            assert planner.plan is None and planner.explored == 1
            continue
        assert isinstance(planner.plan, ChainedPlan) and cmd[0] == 11
        reached = False
        for nxt in (2, 3, 5, 6):
            reached = planner.observe(st(nxt))
            if not reached:
                planner.act(planner.states[-1])
        assert reached
        ep = planner.end_episode()
        assert ep.goal_reached and ep.moves == 4
        assert [(p.seq_id, p.offset, p.expected, p.success) for p in ep.plans] == [(0, 0, 4, True)]
        lib.ingest(ep)
    # The chained trail is now one sequence: a plain plan from state 1 to the new goal.
    plan = select_plan(lib, GoalView(lib, NEW_GOAL), [st(1)])
    assert plan is not None and plan.expected == 4 and list(plan.commands[:, 0]) == [11, 12, 21, 22]
    assert lib.sequences[0].successes == 1  # the entry sequence was reinforced
    assert np.isfinite(lib.seq_weight.view[0])


def test_chain_chance_leaves_some_moves_to_exploration():
    """``chain_chance``: 0 never chains (every move explores), 1 always does, between both happen."""
    chained = {}
    for chance in (0.0, 0.5, 1.0):
        planner = Planner(library(), Agent(NEW_GOAL), 2, 50,
                          PlannerConfig(daisy_chain=True, chain_chance=chance, careless=0.0), seed=1)
        chained[chance] = 0
        for _ in range(200):
            planner.begin_episode(st(1))
            planner.act(st(1))
            chained[chance] += isinstance(planner.plan, ChainedPlan)
    assert chained[0.0] == 0 and chained[1.0] == 200 and 60 < chained[0.5] < 140
    with pytest.raises(ValueError):
        PlannerConfig(chain_chance=1.5)


def test_a_failed_chain_records_its_failure_only_along_the_sequence_it_entered_through():
    """``chain_outcome = "entry"``: the chain 1 -A-> 3 =B-> 5 -> 8 misses the goal. A is
    weakened, and its failure record holds the two moves made along A (states 1, 2, 3 at A's
    positions 0-2), not the moves along B, which would name A's row after 3 (state 9), a row
    the chain never followed."""
    lib = library()
    planner = Planner(lib, Agent(NEW_GOAL), 2, 50, PlannerConfig(daisy_chain=True, careless=0.0), seed=0)
    planner.begin_episode(st(1))
    planner.act(st(1))
    for k, nxt in enumerate((2, 3, 5, 8)):
        assert not planner.observe(st(nxt))
        if k < 3:
            planner.act(planner.states[-1])
    ep = planner.end_episode()
    assert [(p.seq_id, p.offset, p.start, p.expected, p.end, p.success) for p in ep.plans] == [(0, 0, 0, 4, 2, False)]
    lib.ingest(ep)
    assert lib.sequences[0].failures == 1
    [record] = [s for s in lib.sequences.values() if s.kind == "failure"]
    assert (record.source, record.source_offset) == (0, 0)
    assert list(record.commands[:, 0]) == [11, 12]
    assert [set(lib.state(int(r)).tolist()) for r in record.rows] == [set(st(i).tolist()) for i in (1, 2, 3)]


def test_a_chain_without_an_outcome_changes_no_weight_and_still_leaves_its_trail():
    """``chain_outcome = "none"``: neither the chain that reaches the goal nor the one that
    fails reinforces, weakens or appends a failure record; the successful trail is stored."""
    for trail, reached in (((2, 3, 5, 6), True), ((2, 3, 5, 8), False)):
        lib = library()
        planner = Planner(lib, Agent(NEW_GOAL), 2, 50,
                          PlannerConfig(daisy_chain=True, chain_outcome="none", careless=0.0), seed=0)
        planner.begin_episode(st(1))
        planner.act(st(1))
        assert isinstance(planner.plan, ChainedPlan)
        for k, nxt in enumerate(trail):
            assert planner.observe(st(nxt)) == (reached and k == len(trail) - 1)
            if k < len(trail) - 1:
                planner.act(planner.states[-1])
        assert planner.plan is None  # the chain ran to its end
        ep = planner.end_episode()
        assert ep.plans == [] and ep.goal_reached == reached
        before = {i: (s.weight, s.successes, s.failures) for i, s in lib.sequences.items()}
        lib.ingest(ep)
        assert {i: (s.weight, s.successes, s.failures) for i, s in lib.sequences.items() if i in before} == before
        assert len(lib) == 3 + reached  # a new success sequence, never a failure record
    with pytest.raises(ValueError):
        PlannerConfig(chain_outcome="segment")
