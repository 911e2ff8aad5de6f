"""Goals (section II.A.1) and plan selection (section II.B), goal changes and several goals."""

import numpy as np
import pytest

from slearn.shared.agent import Agent
from slearn.shared.channels import pack
from slearn.shared.episode import Episode, PlanOutcome
from slearn.shared.goals import AnyStateGoal, ChannelGoal, GoalSet, StateGoal, flag_goal, goal_from_dict
from slearn.shared.library import SequenceLibrary
from slearn.shared.planner import Planner, PlannerConfig
from slearn.shared.plans import GoalView, select_plan, select_plan_fast
from test_library import GOAL, N, cmd, episode, st


def test_goal_kinds_one_state_and_packed_agree():
    rng = np.random.default_rng(0)
    states = [np.sort(rng.choice(N, rng.integers(1, 40), replace=False)) for _ in range(200)]
    states += [st(3), st(3, True), st(4)]
    rows = np.array([pack(s, N) for s in states])
    goals = [
        ChannelGoal((GOAL,)),
        ChannelGoal((30, 31), inactive=(GOAL,)),
        StateGoal(tuple(st(3)), 0.93),
        AnyStateGoal((StateGoal(tuple(st(4))), StateGoal(tuple(st(3))))),
    ]
    for g in [*goals, GoalSet(goals[1:])]:
        assert list(g.mask_packed(rows)) == [g.satisfied(s) for s in states]
        assert [g.satisfied_packed(r) for r in rows] == [g.satisfied(s) for s in states]  # one row at a time
        if not isinstance(g, GoalSet):
            assert goal_from_dict(g.to_dict(), N) == g
    assert goals[1].satisfied(st(3)) and not goals[1].satisfied(st(3, True))


@pytest.mark.parametrize(
    "bad",
    [None, [], {"kind": "x"}, {"kind": "channels"}, {"kind": "channels", "active": ["a"]},
     {"kind": "channels", "active": [N]}, {"kind": "state", "state": []},
     {"kind": "state", "state": [1], "threshold": 2}, {"kind": "any", "states": [{"kind": "channels", "active": [1]}]}],
)
def test_goal_from_dict_rejects_malformed(bad):
    with pytest.raises(ValueError):
        goal_from_dict(bad, N)


def lib_with(*eps):
    lib = SequenceLibrary(N)
    for ep in eps:
        lib.ingest(ep)
    return lib


def test_select_fewest_moves_then_weight():
    # Two trails from state 1 to the goal: 3 moves and 2 moves.
    lib = lib_with(episode([1, 2, 3, 4], [5, 6, 7]), episode([1, 8, 4], [2, 3]))
    view = GoalView(lib, flag_goal(GOAL))
    plan = select_plan(lib, view, [st(1)])
    assert plan.expected == 2 and list(plan.commands[:, 0]) == [2, 3]
    assert plan.similarity == 1.0 and plan.candidates == 2
    # By weight: reinforce the long one.
    for _ in range(2):
        lib.ingest(episode([1, 2, 3, 4], [5, 6, 7], plans=[PlanOutcome(0, 0, 0, 3, 3, True)]))
    assert select_plan(lib, view, [st(1)], select="weight").seq_id == 0
    assert select_plan(lib, view, [st(1)], select="length").seq_id == 1
    # Mid-trail states give the remaining commands; unknown states give nothing.
    plan = select_plan(lib, view, [st(3)])
    assert plan.offset == 2 and list(plan.commands[:, 0]) == [7]
    assert select_plan(lib, view, [st(50)]) is None


def test_select_by_similarity_takes_the_nearest_stored_case():
    # Two trails whose first states both match the query: the longer one's matches it exactly,
    # the shorter one's misses 1 of its 30 channels (sigma 29/30 = 0.967).
    near, far = np.arange(100, 130, dtype=np.uint16), np.arange(101, 131, dtype=np.uint16)
    goal = np.r_[st(5), GOAL].astype(np.uint16)
    lib = SequenceLibrary(N)
    lib.ingest(Episode([near, st(2), st(3), goal], cmd(1, 2, 3), goal_reached=True, plans=[], worker="w0"))
    lib.ingest(Episode([far, st(4), goal], cmd(4, 5), goal_reached=True, plans=[], worker="w0"))
    view = GoalView(lib, flag_goal(GOAL))
    assert select_plan(lib, view, [near], select="length").expected == 2
    plan = select_plan(lib, view, [near], select="similarity")
    assert plan.expected == 3 and plan.similarity == 1.0 and list(plan.commands[:, 0]) == [1, 2, 3]
    fast = select_plan_fast(lib, view, [near], select="similarity")
    assert (fast.seq_id, fast.offset, fast.expected) == (plan.seq_id, plan.offset, plan.expected)


def test_select_nearest_counts_the_channels_on_in_either_state():
    """The arm (channels 100-129) with the block beside it (200-204) holds both stored states:
    the arm alone (the block under the hand) and the arm with that block, so Eq. 1 gives each
    sigma 1 and "similarity" goes by moves. "nearest" takes the one that differs least."""
    arm, block = np.arange(100, 130, dtype=np.uint16), np.arange(200, 205, dtype=np.uint16)
    now = np.r_[arm, block].astype(np.uint16)
    goal = np.r_[st(5), GOAL].astype(np.uint16)
    lib = SequenceLibrary(N)
    lib.ingest(Episode([arm, st(4), goal], cmd(4, 5), goal_reached=True, plans=[], worker="w0"))
    lib.ingest(Episode([now, st(2), st(3), goal], cmd(1, 2, 3), goal_reached=True, plans=[], worker="w0"))
    view = GoalView(lib, flag_goal(GOAL))
    assert select_plan(lib, view, [now], select="similarity").expected == 2  # both sigma 1: fewest moves
    plan = select_plan(lib, view, [now], select="nearest")
    assert plan.expected == 3 and list(plan.commands[:, 0]) == [1, 2, 3]
    fast = select_plan_fast(lib, view, [now], select="nearest")
    assert (fast.seq_id, fast.offset, fast.expected) == (plan.seq_id, plan.offset, plan.expected)
    # From the arm alone both differ from it by 0 and 5 channels: the arm alone's own trail.
    assert select_plan(lib, view, [arm], select="nearest").expected == 2


def test_a_guess_takes_the_nearest_stored_state_when_nothing_matches_and_gets_no_outcome():
    """Half of state 1's channels, half of state 2's and five others match nothing (sigma 0.5
    at best). States 1 and 2 are the nearest stored ones (15 channels apart each; the failure
    record from 1 does not count), and 1's trail is the shorter to the goal. The guess
    replays it; it reports no outcome, and its success is stored."""
    from slearn.shared.plans import GuessedPlan, guess_plan

    lib = SequenceLibrary(N)
    lib.ingest(episode([1, 3, 4], [5, 6]))
    lib.ingest(episode([2, 5, 6, 7], [7, 8, 9]))
    lib.ingest(episode([1, 8, 30], [1, 2], goal=False, plans=[PlanOutcome(0, 0, 0, 2, 2, False)]))
    view = GoalView(lib, flag_goal(GOAL))
    now = np.r_[st(1)[:5], st(2)[:5], np.arange(500, 505)].astype(np.uint16)
    assert select_plan(lib, view, [now]) is None
    guess = guess_plan(lib, view, now)
    assert isinstance(guess, GuessedPlan) and (guess.seq_id, guess.offset) == (0, 0) and guess.expected == 2
    assert guess_plan(lib, view, st(1)) is None  # a state that matches: the Planner's own rules
    for on in (False, True):
        planner = Planner(lib, Agent(flag_goal(GOAL)), 2, 50, PlannerConfig(guess=on, careless=0.0), seed=0)
        planner.begin_episode(now)
        command = planner.act(now)
        assert (planner.guessed, planner.explored) == ((1, 0) if on else (0, 1))
        if not on:
            continue
        assert command[0] == 5
        assert not planner.observe(st(3))
        planner.act(st(3))
        assert planner.observe(st(4, True))
        ep = planner.end_episode()
        assert ep.plans == [] and ep.goal_reached
        weights = {i: q.weight for i, q in lib.sequences.items()}
        lib.ingest(ep)
        assert {i: lib.sequences[i].weight for i in weights} == weights and len(lib) == len(weights) + 1


def test_predicted_failure_is_demoted():
    lib = lib_with(episode([1, 2, 3, 4], [5, 6, 7]), episode([1, 8, 9, 4], [2, 3, 4]))
    view = GoalView(lib, flag_goal(GOAL))
    assert select_plan(lib, view, [st(2)]).seq_id == 0
    # The first trail failed from state 2 once: a failure record whose first state is 2.
    lib.ingest(episode([2, 3, 30], [6, 7], goal=False, plans=[PlanOutcome(0, 1, 0, 2, 2, False)]))
    assert select_plan(lib, view, [st(1)]).seq_id in (0, 1)
    # From state 2 the only candidate is the first trail: predicted to fail, still returned.
    assert select_plan(lib, view, [st(2)]).seq_id == 0
    # It says so; so does the selection that walks the index.
    assert select_plan(lib, view, [st(2)]).predicted_failure and select_plan_fast(lib, view, [st(2)]).predicted_failure
    assert not select_plan(lib, view, [st(1)]).predicted_failure and not select_plan_fast(lib, view, [st(1)]).predicted_failure
    # ... unless predicted failures are avoided: then nothing (the Planner explores).
    assert select_plan(lib, view, [st(2)], avoid_predicted=True) is None
    assert select_plan(lib, view, [st(1)], avoid_predicted=True) is not None
    # From state 1 both trails match; the first is shorter... make them equal length to see demotion.
    lib2 = lib_with(episode([1, 2, 4], [5, 6]), episode([1, 8, 4], [2, 3]))
    v2 = GoalView(lib2, flag_goal(GOAL))
    first = select_plan(lib2, v2, [st(1)]).seq_id
    lib2.ingest(episode([1, 2, 31], [5, 6] if first == 0 else [2, 3], goal=False,
                        plans=[PlanOutcome(first, 0, 0, 2, 2, False)]))
    assert select_plan(lib2, v2, [st(1)]).seq_id == 1 - first


def test_a_predicted_failure_is_avoided_by_chance_near_the_goal_or_early_when_asked():
    lib = lib_with(episode([1, 2, 3, 4], [5, 6, 7]))
    lib.ingest(episode([2, 3, 30], [6, 7], goal=False, plans=[PlanOutcome(0, 1, 0, 2, 2, False)]))

    def replayed(chance, tries=400, within=0, first=0, after=0):
        """How often the predicted failure from state 2 is replayed after ``after`` other moves."""
        cfg = PlannerConfig(careless=0.0, avoid_predicted_failures=True, avoid_chance=chance, avoid_within=within,
                            avoid_first=first)
        planner = Planner(lib, Agent(flag_goal(GOAL)), 2, 9, cfg, seed=0)
        n = explored = 0
        for _ in range(tries):
            # From state 2 the only plan is predicted to fail; nothing matches state 40.
            planner.begin_episode(st(40) if after else st(2))
            for i in range(after):
                planner.act(planner.states[-1])
                planner.observe(st(2) if i == after - 1 else st(40))
            start = planner.explored
            n += int(planner.act(st(2))[0]) == 6 and planner.plan is not None
            explored += planner.explored - start
            planner.observe(st(3))
            planner.end_episode()
        return n / tries, explored

    assert replayed(0.0) == (1.0, 0)  # always replayed, as avoid_predicted_failures = false
    assert replayed(1.0) == (0.0, 400)  # always avoided: a random command
    share, explored = replayed(0.5)
    assert 0.4 < share < 0.6 and explored == 400 - round(share * 400)
    # Avoided only near the goal: the predicted failure from state 2 has 2 moves to go.
    assert replayed(1.0, within=1) == (1.0, 0) and replayed(1.0, within=2) == (0.0, 400)
    # Avoided only in the first moves of a task.
    assert replayed(1.0, first=2, after=1) == (0.0, 400) and replayed(1.0, first=2, after=2) == (1.0, 0)
    with pytest.raises(ValueError):
        PlannerConfig(avoid_chance=1.5)


def test_goal_change_plans_to_a_state_inside_a_trail():
    lib = lib_with(episode([1, 2, 3, 4], [5, 6, 7]))
    view = GoalView(lib, flag_goal(GOAL))
    assert select_plan(lib, view, [st(1)]).expected == 3
    # The Agent now wants state 3, which the trail passes through.
    view.set_goals(GoalSet([StateGoal(tuple(st(3)))]))
    plan = select_plan(lib, view, [st(1)])
    assert plan.expected == 2 and list(plan.commands[:, 0]) == [5, 6]
    assert select_plan(lib, view, [st(3)]) is None  # already there
    # Several goals at once: the nearest one wins under "length".
    view.set_goals(GoalSet([StateGoal(tuple(st(3))), StateGoal(tuple(st(2)))]))
    assert select_plan(lib, view, [st(1)]).expected == 1


def test_history_requires_the_previous_state_to_match():
    lib = lib_with(episode([1, 2, 3, 4], [5, 6, 7]))
    view = GoalView(lib, flag_goal(GOAL))
    assert select_plan(lib, view, [st(1), st(2)], history=2).offset == 1
    assert select_plan(lib, view, [st(9), st(2)], history=2) is None


def run_plan(planner, states):
    planner.begin_episode(states[0])
    commands = []
    for s in states[1:]:
        commands.append(planner.act(planner.states[-1]))
        if planner.observe(s):
            break
    return planner.end_episode(), commands


def test_planner_executes_plan_and_reports_outcome():
    lib = lib_with(episode([1, 2, 3, 4], [5, 6, 7]))
    agent = Agent(flag_goal(GOAL))
    planner = Planner(lib, agent, 2, 9, PlannerConfig(careless=0.0), seed=0)
    ep, commands = run_plan(planner, [st(1), st(2), st(3), st(4, True)])
    assert [int(c[0]) for c in commands] == [5, 6, 7]
    assert ep.goal_reached and len(ep.plans) == 1 and ep.plans[0].success and ep.plans[0].expected == 3
    # The world goes elsewhere: the plan runs out and fails.
    ep, _ = run_plan(planner, [st(1), st(20), st(21), st(22)])
    assert not ep.goal_reached and ep.plans == [PlanOutcome(0, 0, 0, 3, 3, False)]
    # Goals change between episodes: the Planner follows the Agent.
    agent.set_goals(GoalSet([StateGoal(tuple(st(3)))]))
    ep, commands = run_plan(planner, [st(1), st(2), st(3)])
    assert ep.goal_reached and ep.plans[0].expected == 2 and len(commands) == 2


def test_a_plan_off_its_trail_is_dropped_there_when_asked():
    lib = lib_with(episode([1, 2, 3, 4], [5, 6, 7]))
    planner = Planner(lib, Agent(flag_goal(GOAL)), 2, 9, PlannerConfig(careless=0.0, drop_off_track=True), seed=0)
    # On the trail (a state with an extra channel still matches the stored one): followed to the goal.
    ep, commands = run_plan(planner, [st(1), np.append(st(2), 500).astype(np.uint16), st(3), st(4, True)])
    assert [int(c[0]) for c in commands] == [5, 6, 7] and ep.plans[0].success and planner.off_track == 0
    # Off it after one move: the plan fails there, and the next move no longer replays it.
    ep, commands = run_plan(planner, [st(1), st(20), st(21), st(22)])
    assert ep.plans == [PlanOutcome(0, 0, 0, 3, 1, False)] and planner.off_track == 1
    assert int(commands[0][0]) == 5 and planner.explored == 2
    # Without the option the same trail replays all three commands before it fails.
    planner = Planner(lib, Agent(flag_goal(GOAL)), 2, 9, PlannerConfig(careless=0.0), seed=0)
    ep, commands = run_plan(planner, [st(1), st(20), st(21), st(22)])
    assert ep.plans == [PlanOutcome(0, 0, 0, 3, 3, False)] and [int(c[0]) for c in commands] == [5, 6, 7]


def test_carelessness_merges_two_plan_commands():
    lib = lib_with(episode([1, 2, 3, 4], [5, 6, 7]))
    merged = []
    planner = Planner(lib, Agent(flag_goal(GOAL)), 2, 9, PlannerConfig(careless=1.0), seed=0,
                      combine=lambda a, b: merged.append((a, b)) or a + b)
    planner.begin_episode(st(1))
    first = planner.act(st(1))
    assert int(first[0]) == 11 and len(merged) == 1 and planner.plan_step == 2


def test_combine_commands_adds_step_values_on_any_ladder():
    from slearn.shared.world import combine_commands

    ladder = np.array([[-0.4, -0.1, -0.025, 0.0, 0.025, 0.1, 0.4], [-3, -2, -1, 0, 1, 2, 3]], dtype=float)
    # 0.1 + 0.1 = 0.2: nearest is 0.1 (index 5) on the geometric ladder; -1 + 3 = 2 on the linear one.
    assert list(combine_commands([5, 2], [5, 6], ladder)) == [5, 5]
    assert list(combine_commands([3, 3], [6, 0], ladder)) == [6, 0]  # a no-step adds nothing
    assert list(combine_commands([6, 6], [6, 6], ladder)) == [6, 6]  # clipped at the largest step
