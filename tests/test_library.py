"""The sequence library's rules (sections II.A.4, II.B): append, reinforce, weaken, prune."""

import numpy as np
import pytest

from slearn.shared.episode import Episode, PlanOutcome
from slearn.shared.library import FAILURE, SUCCESS, LibraryConfig, SequenceLibrary

N = 1000
GOAL = N - 1


def st(k, goal=False):
    """State k: ten channels of its own (states k != j never match), plus the goal flag."""
    chans = list(range(10 * k, 10 * k + 10)) + ([GOAL] if goal else [])
    return np.array(chans, dtype=np.uint16)


def cmd(*xs):
    return np.array([[x, 0] for x in xs], dtype=np.int64)


def episode(keys, commands, goal=True, plans=(), worker="w0"):
    states = [st(k) for k in keys[:-1]] + [st(keys[-1], goal)]
    return Episode(states, cmd(*commands), goal_reached=goal, plans=list(plans), worker=worker)


def only(lib, kind=SUCCESS):
    seqs = [s for s in lib.sequences.values() if s.kind == kind]
    assert len(seqs) == 1
    return seqs[0]


def test_success_is_appended_once():
    lib = SequenceLibrary(N)
    changes = lib.ingest(episode([1, 2, 3, 4], [5, 6, 7]))
    assert [c["op"] for c in changes] == ["add"]
    seq = only(lib)
    assert len(seq.commands) == 3 and seq.weight == 1.0 and seq.worker == "w0"
    assert np.array_equal(lib.states_of(seq)[-1], st(4, True))
    # The same trail again is redundant: nothing appended.
    assert lib.ingest(episode([1, 2, 3, 4], [5, 6, 7])) == []
    assert lib.counters.redundant_success == 1 and len(lib) == 1
    # So is a suffix of it (a later start along the same trail).
    assert lib.ingest(episode([2, 3, 4], [6, 7])) == []


@pytest.mark.parametrize(
    "keys,commands",
    [
        ([1, 2, 3, 4], [5, 9, 7]),  # another command
        ([1, 2, 4], [5, 7]),  # shorter (carelessness found a shortcut)
        ([1, 2, 8, 4], [5, 6, 7]),  # a state Eq. 1 does not match
        ([0, 1, 2, 3, 4], [4, 5, 6, 7]),  # longer: starts before the stored trail
    ],
)
def test_significantly_different_trails_are_appended(keys, commands):
    lib = SequenceLibrary(N)
    lib.ingest(episode([1, 2, 3, 4], [5, 6, 7]))
    lib.ingest(episode(keys, commands))
    assert len(lib) == 2


def test_at_most_n_events_are_stored():
    lib = SequenceLibrary(N, LibraryConfig(max_length=7))
    lib.ingest(episode(list(range(11)), list(range(10))))
    seq = only(lib)
    assert len(seq.commands) == 7 and len(seq.rows) == 8
    assert np.array_equal(lib.states_of(seq)[0], st(3))


def test_failed_episode_without_plan_stores_nothing():
    lib = SequenceLibrary(N)
    assert lib.ingest(episode([1, 2, 3], [1, 2], goal=False)) == []


def test_weight_lifecycle_reinforce_weaken_prune():
    cfg = LibraryConfig(initial_weight=1.0, reinforce=1.0, weaken=0.25, floor=0.25, max_weight=3.0)
    lib = SequenceLibrary(N, cfg)
    lib.ingest(episode([1, 2, 3, 4], [5, 6, 7]))
    sid = only(lib).id

    def outcome(success, start_key=1, keys=(1, 2, 3, 4)):
        po = PlanOutcome(sid, offset=0, start=0, expected=3, end=3, success=success)
        return episode(list(keys), [5, 6, 7], goal=success, plans=[po])

    lib.ingest(outcome(True))
    assert lib.sequences[sid].weight == 2.0 and lib.sequences[sid].successes == 1
    lib.ingest(outcome(True))
    lib.ingest(outcome(True))
    assert lib.sequences[sid].weight == 3.0  # capped at max_weight
    for k in range(11):
        lib.ingest(outcome(False, keys=(1, 2, 3, 20 + k)))
        assert lib.sequences[sid].weight == pytest.approx(3.0 - 0.25 * (k + 1))
    assert lib.counters.weakened == 11
    assert len([s for s in lib.sequences.values() if s.kind == FAILURE]) == 11
    rows = lib.sequences[sid].rows
    lib.ingest(outcome(False, keys=(1, 2, 3, 40)))  # 0.0 < floor: removed, with its failure records
    assert sid not in lib.sequences and len(lib) == 0 and lib.n_states == 0
    assert lib.counters.pruned == 1
    assert all(lib.index.query(lib.state(int(r))).size == 0 for r in rows)
    # An outcome for a removed sequence is counted, not applied.
    lib.ingest(outcome(True))
    assert lib.counters.stale_outcomes == 1


def test_failed_plan_is_appended_as_failure_with_source():
    lib = SequenceLibrary(N)
    lib.ingest(episode([1, 2, 3, 4], [5, 6, 7]))
    sid = only(lib).id
    # Two exploration moves, then the plan from offset 1 (state 2) fails after 2 moves.
    po = PlanOutcome(sid, offset=1, start=2, expected=2, end=4, success=False)
    lib.ingest(episode([10, 11, 2, 3, 12], [1, 1, 6, 7], goal=False, plans=[po]))
    f = only(lib, FAILURE)
    assert f.source == sid and f.source_offset == 1 and len(f.commands) == 2
    assert [int(x[0]) for x in lib.states_of(f)] == [20, 30, 120]
    # The same failure again only counts.
    lib.ingest(episode([10, 11, 2, 3, 12], [1, 1, 6, 7], goal=False, plans=[po]))
    assert lib.counters.redundant_failure == 1 and len(lib) == 2


def test_replica_replays_changes_and_snapshot_round_trips():
    engine = SequenceLibrary(N)
    replica = SequenceLibrary(N)
    eps = [episode([1, 2, 3, 4], [5, 6, 7]), episode([5, 6, 4], [1, 2])]
    for ep in eps:
        for change in engine.ingest(ep):
            replica.apply(change)
    po = PlanOutcome(0, 0, 0, 3, 3, False)
    for change in engine.ingest(episode([1, 2, 3, 9], [5, 6, 7], goal=False, plans=[po])):
        replica.apply(change)
    assert replica.stats()["sequences"] == engine.stats()["sequences"] == 3
    assert replica.version == engine.version
    for r in range(engine.index.n_rows):
        q = engine.state(r)
        assert np.array_equal(engine.index.query(q), replica.index.query(q))
    snap = engine.snapshot()
    back = SequenceLibrary.from_snapshot(snap, N)
    assert back.version == engine.version and back.next_id == engine.next_id
    assert {s.id: (s.kind, s.weight, s.source) for s in back.sequences.values()} == {
        s.id: (s.kind, s.weight, s.source) for s in engine.sequences.values()
    }
    with pytest.raises(ValueError):
        back.apply({"op": "add", "id": 0, "kind": SUCCESS, "states": [st(1)], "commands": np.zeros((0, 2)), "weight": 1})


def test_packed_snapshot_encodes_the_same_library():
    from slearn.shared import schemas as S
    from slearn.shared.channels import ChannelLayout

    layout = ChannelLayout([("all", N)])
    lib = SequenceLibrary(N)
    lib.ingest(episode([1, 2, 3, 4], [5, 6, 7]))
    lib.ingest(episode([5, 6, 4], [1, 2]))
    sparse = [S.decode_change(S.encode_change(a, layout), layout, 2, 10) for a in lib.snapshot()["sequences"]]
    packed = [S.decode_change(S.encode_change(a, layout), layout, 2, 10) for a in lib.snapshot(packed=True)["sequences"]]
    for a, b in zip(sparse, packed):
        assert [list(x) for x in a["states"]] == [list(x) for x in b["states"]]
        assert {k: v for k, v in a.items() if k not in ("states", "commands")} == \
            {k: v for k, v in b.items() if k not in ("states", "commands")}


def test_an_episode_from_the_wire_makes_the_same_changes_and_library():
    """An Engine's episodes arrive as wire states (``WireStates``): their trails are added
    from the packed rows as they came and their changes re-use the wire's bytes; that must
    be the library and the changes that the same episodes give as plain arrays."""
    from slearn.shared import schemas as S
    from slearn.shared.channels import PACKED, ChannelLayout

    layout = ChannelLayout([("all", N - 1), ("goal", 1)])
    eps = [episode([1, 2, 3, 4], [5, 6, 7]), episode([5, 6, 4], [1, 2]),
           episode([1, 2, 3, 9], [5, 6, 7], goal=False, plans=[PlanOutcome(0, 0, 0, 3, 3, False)]),
           episode([1, 2, 3, 4], [5, 6, 7]), episode([2, 3, 4], [6, 7]),  # redundant: a stored trail, a suffix of it
           episode([1, 2, 8, 4], [5, 6, 7])]  # the same commands, a state that does not match: appended
    plain, wire = SequenceLibrary(N), SequenceLibrary(N)
    for i, ep in enumerate(eps):
        msg = S.encode_episode(ep, layout, f"e{i}")
        if i != 1:  # packed, as an arm World's states come (a map each, or one block); episode 1 sparse
            msg["states"] = [S.encode_state(layout, s, PACKED) for s in ep.states]
            if i % 2 == 0:
                msg["states"] = b"".join(s["d"] for s in msg["states"])
        _, back = S.decode_episode(msg, layout, 2, 10)
        got = [S.decode_change(S.encode_change(c, layout), layout, 2, 10) for c in wire.ingest(back)]
        want = [S.decode_change(S.encode_change(c, layout), layout, 2, 10) for c in plain.ingest(ep)]
        assert [c["op"] for c in got] == [c["op"] for c in want] and bool(got) == (i not in (3, 4))
        for a, b in zip(got, want):
            assert [list(x) for x in a.get("states", [])] == [list(x) for x in b.get("states", [])]
            assert {k: v for k, v in a.items() if k not in ("states", "commands")} == \
                {k: v for k, v in b.items() if k not in ("states", "commands")}
    assert wire.counters.redundant_success == 2
    np.testing.assert_array_equal(wire.index.packed_rows(), plain.index.packed_rows())
    np.testing.assert_array_equal(wire.row_nnz.view, plain.row_nnz.view)
    assert wire.stats() == plain.stats()


def redundant_by_definition(lib, states, commands, kind, source=None):
    """The redundancy rule read straight off the module doc: some stored ``kind`` sequence has a
    suffix of as many events, the same commands and every state matching (and, for a failure,
    the same source position)."""
    from slearn.shared.similarity import matches

    for seq in lib.sequences.values():
        stored = lib.states_of(seq)
        pos = len(seq.commands) - len(commands)
        if seq.kind != kind or pos < 0 or not np.array_equal(seq.commands[pos:], commands):
            continue
        if source is not None and (seq.source, seq.source_offset + pos) != source:
            continue
        if all(matches(s, stored[pos + k], lib.config.duplicate_threshold) for k, s in enumerate(states)):
            return True
    return False


def test_the_redundancy_test_agrees_with_its_definition_through_adds_and_removals():
    """Trails over a few overlapping states and two commands, so that redundant, near and
    removed sequences are all common; each trail is judged before it is ingested."""
    rng = np.random.default_rng(3)
    base = [np.sort(rng.choice(200, 30, replace=False)) for _ in range(6)]

    def noisy(k):  # a state of base k with a few channels swapped: sometimes still a match
        s = set(base[k].tolist())
        for c in rng.choice(sorted(s), rng.integers(0, 4), replace=False):
            s.discard(int(c))
            s.add(int(rng.integers(200, 400)))
        return np.array(sorted(s), dtype=np.uint16)

    lib = SequenceLibrary(N, LibraryConfig(store_failures=True))
    checked = {True: 0, False: 0}
    for _ in range(600):
        n = int(rng.integers(1, 5))
        states = [noisy(int(k)) for k in rng.integers(0, 6, n)] + [np.append(noisy(0), GOAL).astype(np.uint16)]
        commands = np.stack([rng.integers(0, 2, 2) for _ in range(n)]).astype(np.int64)
        expect = redundant_by_definition(lib, states, commands, SUCCESS)
        assert lib._redundant(states, commands, SUCCESS) == expect
        checked[expect] += 1
        plans = []
        if lib.sequences and rng.random() < 0.5:  # weaken (and so prune) a stored sequence now and then
            seq = lib.sequences[int(rng.choice(sorted(lib.sequences)[:3]))]
            plans = [PlanOutcome(seq.id, 0, 0, len(seq.commands), 0, False)]
        lib.ingest(Episode(states, commands, goal_reached=True, plans=plans, worker="w0"))
    assert checked[True] > 50 and checked[False] > 50, checked
    assert lib.counters.pruned > 10
