"""Plan selection without the candidate set (section II.B) against the readable selection.

``select_plan_fast`` walks the similarity index keeping only the best candidate so far;
``select_plan`` takes every candidate and sorts them. They must return the same plan on every
query: here thousands of queries on libraries that change between them (adds, weight
changes, removals, failure records that predict failures, goal changes to goals of several
channels, thresholds above the build threshold, history of 1 to 3 states, both rules).
Small trees and a short tail make every part of the index (big and small trees, tail,
rebuilds, tombstones) hold candidates.
"""

import numpy as np
import pytest

from slearn.shared.goals import ChannelGoal, GoalSet, StateGoal
from slearn.shared.index import SimilarityIndex
from slearn.shared.library import FAILURE, SUCCESS, LibraryConfig, SequenceLibrary
from slearn.shared.planner import Planner, PlannerConfig
from slearn.shared.plans import GoalView, select_plan, select_plan_fast

N = 120


def small_index(n_channels, threshold):
    return SimilarityIndex(n_channels, threshold, leaf_size=4, flush_rows=24, segment_rows=96)


class World:
    """States near a few prototypes, so that many stored states match each query."""

    def __init__(self, rng):
        self.rng = rng
        self.protos = [np.sort(rng.choice(N - 4, 30, replace=False)) for _ in range(5)]

    def state(self):
        base = set(self.protos[self.rng.integers(len(self.protos))].tolist())
        for c in self.rng.choice(N - 4, self.rng.integers(0, 4), replace=False):
            base ^= {int(c)}
        for c in range(N - 4, N):  # the goal channels, each on now and then
            if self.rng.random() < 0.25:
                base.add(c)
        return np.array(sorted(base), dtype=np.uint16)

    def near(self, state):
        s = set(state.tolist())
        for c in self.rng.choice(N, self.rng.integers(0, 3), replace=False):
            s ^= {int(c)}
        return np.array(sorted(s), dtype=np.uint16)


def add_sequence(lib, world, rng, weights):
    n = int(rng.integers(1, 8))
    live = [s for s in lib.sequences.values() if s.kind == SUCCESS]
    change = {"op": "add", "id": lib.next_id + int(rng.integers(0, 2)), "commands": rng.integers(0, 5, (n, 2)),
              "weight": float(rng.choice(weights)), "kind": SUCCESS}
    if live and rng.random() < 0.35:
        # A failure record: the states a plan from `src` at `off` met, close to the source's own.
        src = live[int(rng.integers(len(live)))]
        off = int(rng.integers(0, len(src.rows)))
        states = [world.near(lib.state(int(r))) for r in src.rows[off:]][: n + 1]
        change.update(kind=FAILURE, source=src.id, source_offset=off, states=states,
                      commands=rng.integers(0, 5, (len(states) - 1, 2)))
    else:
        change["states"] = [world.state() for _ in range(n + 1)]
    lib.apply(change)


def goals(rng, world):
    pick = rng.integers(3)
    if pick == 0:
        return GoalSet([ChannelGoal((N - 1,))])
    if pick == 1:  # a goal of several channels, and a second goal
        return GoalSet([ChannelGoal((N - 4, N - 3)), ChannelGoal((N - 2,), inactive=(N - 1,))])
    return GoalSet([StateGoal(tuple(world.state().tolist())), ChannelGoal((N - 3,))])


def same(a, b):
    if a is None or b is None:
        return a is None and b is None
    return (a.seq_id, a.offset, a.similarity, a.weight) == (b.seq_id, b.offset, b.similarity, b.weight) and \
        np.array_equal(a.commands, b.commands)


@pytest.mark.parametrize("seed", range(6))
def test_fast_selection_is_the_exhaustive_one(seed):
    rng = np.random.default_rng(seed)
    world = World(rng)
    threshold = [0.93, 0.8, 0.7][seed % 3]
    weights = [1.0, 0.75, 0.5, 2.0, 3.5] if seed % 2 else [1.0]  # all equal: sigma decides
    lib = SequenceLibrary(N, LibraryConfig(threshold=threshold), index_factory=small_index)
    view = GoalView(lib, goals(rng, world))
    compared = found = predicted = 0
    recent = [world.state() for _ in range(3)]
    for step in range(500):
        for _ in range(int(rng.integers(0, 3))):
            add_sequence(lib, world, rng, weights)
        seqs = list(lib.sequences)
        if seqs and rng.random() < 0.5:
            sid = seqs[int(rng.integers(len(seqs)))]
            lib.apply({"op": "weight", "id": sid, "weight": float(rng.choice(weights + [4.0, 0.25])),
                       "successes": 0, "failures": 0})
        if seqs and step == 250:  # enough weight changes that the library's log starts over
            epoch = lib.weight_log_epoch
            for sid in rng.choice(seqs, 5000):
                lib.apply({"op": "weight", "id": int(sid), "weight": float(rng.choice(weights)),
                           "successes": 0, "failures": 0})
            assert lib.weight_log_epoch > epoch
        if seqs and rng.random() < 0.08:
            lib.apply({"op": "remove", "id": seqs[int(rng.integers(len(seqs)))]})
        if rng.random() < 0.03:
            view.set_goals(goals(rng, world))
        stored = rng.random() < 0.5 and lib.n_states
        recent = recent[1:] + [lib.state(int(rng.integers(lib.n_states))) if stored else world.state()]
        for select in ("length", "weight"):
            history = int(rng.integers(1, 4))
            t = None if rng.random() < 0.7 else min(1.0, threshold + 0.05)
            avoid = bool(rng.random() < 0.2)
            want = select_plan(lib, view, recent, select, history, t, avoid)
            got = select_plan_fast(lib, view, recent, select, history, t, avoid)
            assert same(got, want), (step, select, history, t, want, got)
            compared += 1
            found += want is not None
    assert compared == 1000 and found > 200  # the comparison is not of empty answers only


def test_predicted_failure_is_demoted_in_the_fast_path():
    # A failure record of the only candidate that matches the state: predicted, so avoided or taken last.
    lib = SequenceLibrary(N)
    a, b, goal = np.arange(0, 20, dtype=np.uint16), np.arange(40, 60, dtype=np.uint16), N - 1
    end = np.append(b, goal).astype(np.uint16)
    lib.apply({"op": "add", "id": 0, "kind": SUCCESS, "states": [a, end], "commands": np.zeros((1, 2)), "weight": 5.0})
    lib.apply({"op": "add", "id": 1, "kind": SUCCESS, "states": [a, b, end], "commands": np.ones((2, 2)),
               "weight": 1.0})
    view = GoalView(lib, GoalSet([ChannelGoal((goal,))]))
    assert select_plan_fast(lib, view, [a]).seq_id == 0
    lib.apply({"op": "add", "id": 2, "kind": FAILURE, "states": [a, b], "commands": np.zeros((1, 2)),
               "weight": 1.0, "source": 0, "source_offset": 0})
    for avoid in (False, True):
        want = select_plan(lib, view, [a], avoid_predicted=avoid)
        assert same(select_plan_fast(lib, view, [a], avoid_predicted=avoid), want)
    assert select_plan_fast(lib, view, [a]).seq_id == 1
    lib.apply({"op": "remove", "id": 1})
    assert select_plan_fast(lib, view, [a]).seq_id == 0  # predicted, but the only one left
    assert select_plan_fast(lib, view, [a], avoid_predicted=True) is None


def test_planner_uses_the_fast_path_and_it_falls_back_without_numba():
    from slearn.shared.agent import Agent

    rng = np.random.default_rng(3)
    world = World(rng)
    for backend in ("numba", "numpy"):
        lib = SequenceLibrary(N, index_factory=lambda n, t: SimilarityIndex(n, t, backend=backend))
        for _ in range(60):
            add_sequence(lib, world, rng, [1.0, 2.0])
        agent = Agent(GoalSet([ChannelGoal((N - 1,))]))
        planner = Planner(lib, agent, 2, 5, PlannerConfig(select="length"), seed=0)  # the rule the walk finds
        planner.begin_episode(world.state())
        q = planner.states[-1]
        want = select_plan(lib, planner.view, [q])
        assert same(select_plan_fast(lib, planner.view, [q]), want)
        planner.act(q)
        assert (planner.plan is None) == (want is None)
        if want is not None:
            assert planner.plan.seq_id == want.seq_id
            assert (planner.plan.candidates is None) == (backend == "numba")  # numpy: the exhaustive one


@pytest.mark.parametrize("bad", [np.array([5, 3]), np.array([N]), np.array([[1, 2]]), np.array([0.5])])
def test_fast_path_refuses_what_the_exhaustive_one_refuses(bad):
    rng = np.random.default_rng(1)
    world = World(rng)
    lib = SequenceLibrary(N)
    for _ in range(40):
        add_sequence(lib, world, rng, [1.0])
    view = GoalView(lib, GoalSet([ChannelGoal((N - 1,))]))
    for select in (select_plan, select_plan_fast):
        with pytest.raises(ValueError):
            select(lib, view, [bad])
        with pytest.raises(ValueError):
            select(lib, view, [world.state()], threshold=0.5)  # below the index's build threshold
