"""The similarity index returns exactly what Eq. 1 by brute force returns.

Randomized: many seeds, build thresholds, query thresholds at and above them, states whose
sizes differ a lot, subsets, empties, removals and re-adds, and index parameters small
enough that every part (tail, small trees, big trees, merges) is exercised. Plus the API,
the tree's bound invariant, the numba kernels against their numpy twins, and the shape of
the synthetic arm states. No timing here: speed is `slearn bench match`.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from slearn.shared import index as ix
from slearn.services.bench.arm_like_states import ArmLikeStates
from slearn.shared.channels import arm_layout, pack
from slearn.shared.index import BruteForceIndex, SimilarityIndex
from slearn.shared.similarity import matches, shared_count

nb = pytest.importorskip("slearn.shared.index_numba")

SMALL = dict(leaf_size=4, flush_rows=16, segment_rows=64)  # every part of the index in use


def random_states(rng, n, n_channels, n_clusters=4):
    """Clustered states (as in a run), sizes from 1 to half the channels, subsets, empties."""
    centers = [np.sort(rng.choice(n_channels, rng.integers(2, n_channels // 2), replace=False))
               for _ in range(n_clusters)]
    out = []
    for _ in range(n):
        kind = rng.random()
        if kind < 0.6:  # near a cluster centre: drop and add a few channels
            c = centers[rng.integers(n_clusters)]
            keep = c[rng.random(len(c)) > rng.uniform(0, 0.12)]
            extra = rng.choice(n_channels, rng.integers(0, 1 + len(c) // 15), replace=False)
            s = np.union1d(keep, extra)
        elif kind < 0.75 and out:  # a subset of an earlier state
            prev = out[rng.integers(len(out))]
            s = prev[rng.random(len(prev)) < rng.uniform(0.3, 1.0)]
        elif kind < 0.82:
            s = np.empty(0, np.int64)
        elif kind < 0.9:  # tiny
            s = np.sort(rng.choice(n_channels, rng.integers(1, 4), replace=False))
        else:  # anything
            s = np.sort(rng.choice(n_channels, rng.integers(1, n_channels), replace=False))
        out.append(np.asarray(s, np.int64).astype(np.uint16))
    return out


def queries_for(rng, stored, n_channels, k=12):
    qs = random_states(rng, k, n_channels)
    for s in (stored[i] for i in rng.integers(0, len(stored), 6)):
        qs += [s, s[rng.random(len(s)) < 0.9], np.union1d(s, rng.choice(n_channels, 3)).astype(np.uint16)]
    return qs + [np.empty(0, np.uint16)]


def check_same(index, oracle, queries, thresholds):
    for q in queries:
        for t in thresholds:
            got, want = index.query(q, t), oracle.query(q, t)
            assert got.dtype == np.int64
            np.testing.assert_array_equal(got, want, err_msg=f"|q|={len(q)} t={t}")


def run_scenario(seed, backend, n, n_channels, build_t, params):
    rng = np.random.default_rng(seed)
    index = SimilarityIndex(n_channels, build_t, backend=backend, **params)
    oracle = BruteForceIndex(n_channels, build_t)
    states = random_states(rng, n, n_channels)
    half = n // 2
    for s in states[:half]:  # one by one, as the library stores episodes ...
        assert index.add(s) == oracle.add(s)
    np.testing.assert_array_equal(index.add_many(states[half:]), oracle.add_many(states[half:]))  # ... and in bulk
    thresholds = sorted({t for t in (build_t, build_t + 0.02, 0.97, 1.0, 1.2) if t >= build_t})
    check_same(index, oracle, queries_for(rng, states, n_channels), thresholds)
    # Removals, then re-adds of some removed states (new ids), then more removals.
    gone = rng.choice(n, n // 3, replace=False)
    for r in gone:
        index.remove(r)
        oracle.remove(r)
    again = [states[r] for r in gone[: len(gone) // 2]] + random_states(rng, n // 2, n_channels)
    for s in again[: len(again) // 2]:
        index.add(s)
        oracle.add(s)
    index.add_many(again[len(again) // 2 :])
    oracle.add_many(again[len(again) // 2 :])
    for r in rng.choice(index.n_rows, n // 10, replace=False):
        index.remove(r)
        oracle.remove(r)
    assert len(index) == len(oracle) and index.n_rows == oracle.n_rows
    check_same(index, oracle, queries_for(rng, states + again, n_channels), thresholds)


@pytest.mark.parametrize("seed", range(40))
def test_matches_brute_force_numba(seed):
    rng = np.random.default_rng(1000 + seed)
    n_channels = int(rng.choice([9, 64, 300, 700, 4141]))
    build_t = float(rng.choice([0.5, 0.8, 0.93, 0.93, 0.99]))
    params = SMALL if seed % 3 else dict(leaf_size=int(rng.integers(1, 40)), flush_rows=int(rng.integers(1, 200)),
                                         segment_rows=400)
    run_scenario(seed, "numba", int(rng.integers(50, 900)), n_channels, build_t, params)


@pytest.mark.parametrize("seed", range(4))
def test_background_builds_change_no_result(seed):
    """The Engine's index builds its trees on another thread; queried at any moment (a build
    running, just done, or waited for) it answers as the brute force does, and the trees
    do go in."""
    rng = np.random.default_rng(3000 + seed)
    n_channels = int(rng.choice([64, 700, 4141]))
    index = SimilarityIndex(n_channels, 0.93, background=True, **SMALL)
    oracle = BruteForceIndex(n_channels, 0.93)
    states = random_states(rng, 600, n_channels)
    for k, s in enumerate(states):
        assert index.add(s) == oracle.add(s)
        if k % 7 == 0:
            index.remove(k // 2)
            oracle.remove(k // 2)
        if k % 50 == 0:
            check_same(index, oracle, queries_for(rng, states[: k + 1], n_channels, k=3), [0.93, 1.0])
    index.wait_built()
    info = index.info()
    assert info["tail_rows"] < SMALL["flush_rows"] and info["big_trees"] + info["small_trees"] > 0
    check_same(index, oracle, queries_for(rng, states, n_channels), [0.93, 0.97])


@pytest.mark.parametrize("seed", range(6))
def test_matches_brute_force_numpy(seed):
    rng = np.random.default_rng(2000 + seed)
    run_scenario(seed, "numpy", int(rng.integers(40, 200)), int(rng.choice([64, 700])), 0.93, SMALL)


def test_brute_force_agrees_with_eq1():
    rng = np.random.default_rng(7)
    states = random_states(rng, 200, 300)
    oracle = BruteForceIndex(300)
    oracle.add_many(states)
    for q in queries_for(rng, states, 300):
        want = [i for i, s in enumerate(states) if matches(q, s, 0.93)]
        np.testing.assert_array_equal(oracle.query(q), want)


def test_arm_like_states_big_index():
    """Realistic states, a bulk load that makes big trees directly, then single adds."""
    stream = ArmLikeStates(seed=3)
    stored = stream.states(6000)
    index = SimilarityIndex(4141, flush_rows=256, segment_rows=2048)
    oracle = BruteForceIndex(4141)
    index.add_many(stored[:5000])
    oracle.add_many(stored[:5000])
    for s in stored[5000:]:
        index.add(s)
        oracle.add(s)
    assert index.info()["big_trees"] >= 2
    fresh = ArmLikeStates(seed=4).states(25)
    check_same(index, oracle, fresh + stored[:5], [0.93, 0.95])
    assert np.mean([len(oracle.query(q)) for q in fresh]) > 100  # the bounds are really used


# -- the API the sequence library relies on ------------------------------------------------


NUMPY_INDEX = functools.partial(SimilarityIndex, backend="numpy")


@pytest.mark.parametrize("cls", [SimilarityIndex, NUMPY_INDEX, BruteForceIndex])
def test_api(cls):
    index = cls(20)
    assert index.threshold == 0.93 and index.n_rows == 0 and len(index) == 0
    assert index.query(np.array([1, 2, 3])).size == 0
    a = np.array([1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15], np.uint16)
    assert index.add(a) == 0
    assert index.add(np.array([], np.uint16)) == 1  # an empty state: stored, never matched
    np.testing.assert_array_equal(index.add_many([a[:14], a[1:], np.array([0, 19])]), [2, 3, 4])
    assert index.n_rows == 5 and len(index) == 5
    got = index.query(a)
    assert got.dtype == np.int64 and list(got) == [0, 2, 3]  # 14/14 and 14/14 >= 0.93
    assert list(index.query(a[:14], 1.0)) == [0, 2]
    assert list(index.query(np.array([19]))) == [4]
    assert index.query(np.array([], np.int64)).size == 0 and index.query([]).size == 0
    np.testing.assert_array_equal(index.overlaps(a, [0, 1, 2, 4]), [15, 0, 14, 0])
    index.remove(2)
    index.remove(2)  # twice is harmless
    assert len(index) == 4 and index.n_rows == 5 and list(index.query(a)) == [0, 3]
    assert index.add(a[:14]) == 5 and list(index.query(a)) == [0, 3, 5]  # ids never reused
    with pytest.raises(ValueError):
        index.query(a, 0.9)  # below the build threshold
    with pytest.raises(ValueError):
        index.query(a, float("nan"))
    with pytest.raises(IndexError):
        index.remove(6)
    with pytest.raises(IndexError):
        index.overlaps(a, [6])
    for bad in ([3, 2], [1, 1], [-1], [20], [[1, 2]], [1.5]):
        with pytest.raises(ValueError):
            index.add(np.array(bad))
        with pytest.raises(ValueError):
            index.query(np.array(bad))
    assert index.n_rows == 6
    with pytest.raises(ValueError):  # one bad state: none of them is added
        index.add_many([a, np.array([5, 19]), np.array([7, 3]), a])
    assert index.n_rows == 6 and len(index.packed_rows()) == 6
    assert index.add(np.array([2, 17])) == 6 and list(index.query(np.array([2, 17]))) == [6]
    assert type(index.add(np.array([3]))) is int and index.add_many([]).size == 0


@pytest.mark.parametrize("cls", [SimilarityIndex, NUMPY_INDEX, BruteForceIndex])
def test_packed_rows(cls):
    layout = arm_layout()
    states = ArmLikeStates(seed=1).states(50)
    index = cls(layout.size)
    index.add_many(states[:20])
    for s in states[20:]:
        index.add(s)
    rows = index.packed_rows()
    assert rows.shape == (50, layout.n_bytes) and rows.dtype == np.uint8
    assert np.shares_memory(rows, index.packed_rows())
    for s, r in zip(states, rows):
        np.testing.assert_array_equal(r, pack(s, layout.size))
    np.testing.assert_array_equal(index.overlaps(states[0], range(50)), [shared_count(states[0], s) for s in states])


@pytest.mark.parametrize("cls", [SimilarityIndex, NUMPY_INDEX, BruteForceIndex])
def test_packed_states_add_as_the_states_do(cls):
    layout = arm_layout()
    states = ArmLikeStates(seed=2).states(300)
    one, two = cls(layout.size), cls(layout.size)
    one.add_many(states)
    np.testing.assert_array_equal(two.add_packed(np.array([pack(s, layout.size) for s in states[:150]])), range(150))
    two.add_packed(np.array([pack(s, layout.size) for s in states[150:]]))
    np.testing.assert_array_equal(one.packed_rows(), two.packed_rows())
    np.testing.assert_array_equal(one.sizes(range(300)), [len(s) for s in states])
    np.testing.assert_array_equal(two.sizes(range(300)), one.sizes(range(300)))
    for q in ArmLikeStates(seed=3).states(20) + states[:5]:
        np.testing.assert_array_equal(one.query(q), two.query(q))
        rows = np.arange(0, 300, 7)
        np.testing.assert_array_equal(two.overlaps_packed(pack(q, layout.size), rows), one.overlaps(q, rows))
    for bad in (np.zeros((1, layout.n_bytes - 1), np.uint8), np.zeros((1, layout.n_bytes), np.int16),
                np.full((1, layout.n_bytes), 0xFF, np.uint8)):  # too narrow, not bytes, bits past the last channel
        with pytest.raises(ValueError):
            two.add_packed(bad)
    assert two.n_rows == 300


def test_parameters_checked():
    with pytest.raises(ValueError):
        SimilarityIndex(0)
    with pytest.raises(ValueError):
        SimilarityIndex(10, flush_rows=100, segment_rows=10)
    with pytest.raises(ValueError):
        SimilarityIndex(10, backend="gpu")
    assert SimilarityIndex(10, backend="numpy").backend == "numpy"


# -- structure and twins ---------------------------------------------------------------------


def _tree_inputs(seed, n=300, n_channels=500):
    states = [s for s in random_states(np.random.default_rng(seed), n, n_channels) if len(s)]
    store = SimilarityIndex(n_channels, backend="numpy", flush_rows=10**6, segment_rows=10**6)
    store.add_many(states)
    return store._packed.view, store._sizes.view, states, n_channels


@pytest.mark.parametrize("seed", range(4))
def test_tree_bounds_hold(seed):
    """Every row below a node lacks at most A and adds at most B channels to its P."""
    packed, sizes, states, n_channels = _tree_inputs(seed)
    nodes, d_ent, perm, meta, r_ent = ix.build_tree(packed, sizes, n_channels, leaf_size=5)
    reps = []
    for v, nd in enumerate(nodes):
        parent = next((reps[p] for p in range(v) if v in (nodes[p, ix.LEFT], nodes[p, ix.RIGHT])), set())
        rep = (parent | set(d_ent[nd[ix.DSTART] : nd[ix.DMID]])) - set(d_ent[nd[ix.DMID] : nd[ix.DEND]])
        reps.append(rep)
        below = [set(states[r]) for r in perm[nd[ix.LO] : nd[ix.HI]]]
        assert max(len(rep - x) for x in below) == nd[ix.A]
        assert max(len(x - rep) for x in below) == nd[ix.B]
        assert min(map(len, below)) == nd[ix.SMIN] and max(map(len, below)) == nd[ix.SMAX]
        if nd[ix.LEFT] < 0:
            k = nd[ix.RSTART]
            for i in range(nd[ix.LO], nd[ix.HI]):
                n_plus, n_minus, size, absolute = meta[i]
                plus, minus = set(r_ent[k : k + n_plus]), set(r_ent[k + n_plus : k + n_plus + n_minus])
                k += n_plus + n_minus
                base = set() if absolute else rep
                assert (base | plus) - minus == set(states[perm[i]]) and minus <= base
                assert size == len(states[perm[i]])
    assert sorted(perm) == list(range(len(states)))


@pytest.mark.parametrize("seed", range(3))
def test_numba_twins(seed):
    packed, sizes, states, n_channels = _tree_inputs(seed)
    words = packed.view(np.uint64)
    for leaf in (1, 8):
        t_np = ix.build_tree(packed, sizes, n_channels, leaf, 2)
        t_nb = nb.build_tree(words, sizes, n_channels, leaf, 2, np.empty(0, np.uint16))
        for a, b in zip(t_np, t_nb):
            np.testing.assert_array_equal(a, b)
        roots = np.array([0])
        req = ix.required_overlap(np.arange(n_channels + 1), 0.93)
        for q in queries_for(np.random.default_rng(seed), states, n_channels):
            if not len(q):
                continue
            qd = np.zeros(n_channels, np.uint8)
            qd[q] = 1
            mask = np.zeros(len(states), bool)
            ix.query_forest(roots, *t_np, qd, len(q), req, mask)
            bits = np.zeros(-(-len(states) // 64), np.uint64)
            nb.query_forest(roots, *t_nb, qd, len(q), req, bits)
            every = np.full_like(bits, ~np.uint64(0))
            np.testing.assert_array_equal(nb.bits_to_rows(bits, every), np.flatnonzero(mask))
            qp = np.zeros(packed.shape[1], np.uint8)
            qp[: (n_channels + 7) // 8] = pack(q, n_channels)
            mask[:] = False
            ix.scan_rows(packed, sizes, 3, len(states), qp, len(q), req, mask)
            bits[:] = 0
            nb.scan_rows(words, sizes, 3, len(states), qp.view(np.uint64), len(q), req, bits)
            np.testing.assert_array_equal(nb.bits_to_rows(bits, every), np.flatnonzero(mask))


# -- the synthetic arm states ---------------------------------------------------------------


def test_arm_like_states_shape():
    layout = arm_layout()
    a, b = ArmLikeStates(seed=5).states(300), ArmLikeStates(seed=5).states(300)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))  # seeded
    assert layout.size == 4141
    for s in a:
        assert s.dtype == np.uint16 and np.all(np.diff(s.astype(int)) > 0) and s[-1] < layout.size
        groups = layout.describe(s)
        assert all(len(groups[f"joint{i}"]) == 1 for i in range(1, 8))
        assert 200 < len(groups["vision"]) < 900
    assert 450 < np.mean([len(s) for s in a]) < 650
