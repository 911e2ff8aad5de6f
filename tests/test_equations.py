"""Eq. 1 (similarity) and Eq. 2 (curriculum) against hand-computed values."""

import numpy as np
import pytest

from slearn.shared.channels import pack
from slearn.shared.curriculum import Curriculum, CurriculumConfig, step
from slearn.shared.similarity import match_mask_packed, matches, overlap_matches, required_overlap, similarity


def s(*xs):
    return np.array(xs, dtype=np.uint16)


def test_eq1_hand_computed():
    assert similarity(s(1, 2, 3, 4), s(3, 4, 5)) == pytest.approx(2 / 3)  # N_s=2, min(4,3)=3
    assert similarity(s(1, 2), s(1, 2, 3, 4, 5)) == 1.0  # a subset is fully similar
    assert similarity(s(1, 2), s(3, 4)) == 0.0
    assert similarity(s(*range(100)), s(*range(7, 107))) == pytest.approx(0.93)


def test_eq1_empty_state_matches_nothing():
    assert similarity(s(), s(1)) == 0.0 and similarity(s(), s()) == 0.0
    assert not matches(s(), s()) and not matches(s(), s(1, 2))


def test_threshold_is_decided_in_integers():
    # 0.93 * 100 = 93.00000000000001 in floats: 93 shared of 100 must still match.
    assert required_overlap(100, 0.93) == 93
    assert matches(s(*range(100)), s(*range(7, 107)), 0.93)
    assert not matches(s(*range(100)), s(*range(8, 108)), 0.93)
    assert list(required_overlap(np.array([0, 1, 14, 15, 100]), 0.93)) == [0, 1, 14, 14, 93]


def test_brute_force_packed_agrees_with_sparse():
    rng = np.random.default_rng(3)
    n = 500
    q = np.sort(rng.choice(n, 60, replace=False))
    states = [np.sort(rng.choice(n, k, replace=False)) for k in rng.integers(0, 120, 300)]
    states += [q[: k] for k in range(0, 60, 5)] + [np.union1d(q, rng.choice(n, 9))]
    rows = np.array([pack(x, n) for x in states])
    counts = np.array([len(x) for x in states])
    mask = match_mask_packed(rows, counts, pack(q, n), 0.93, chunk=37)
    assert list(mask) == [matches(q, x) for x in states]
    assert mask.sum() > 5


def test_eq2_hand_computed():
    # p_hat = p + alpha * (min(n_s, 2 n_t) - n_t), n_t = 5, alpha = 0.0025
    assert step(10.0, 0) == pytest.approx(10.0 - 0.0125)
    assert step(10.0, 5) == 10.0
    assert step(10.0, 8) == pytest.approx(10.0 + 0.0075)
    assert step(10.0, 40) == pytest.approx(10.0 + 0.0125)  # capped at 2 n_t
    assert step(0.0, 0) == 0.0 and step(100.0, 40) == 100.0  # clamped to [0, 100]


def test_curriculum_counts_the_last_100_moves():
    c = Curriculum(CurriculumConfig(p_start=50.0))
    for _ in range(100):
        c.update(True)
    assert c.n_s == 100 and c.success_rate == 1.0
    for _ in range(60):
        c.update(False)
    assert c.n_s == 40
    p = c.p
    c.update(False)  # n_s = 39 >= 10: still the capped increase
    assert c.p == pytest.approx(p + 0.0125)
    for _ in range(100):
        c.update(False)
    assert c.n_s == 0


@pytest.mark.parametrize("size", [100, 7, 1])
def test_a_whole_episode_is_eq2_move_by_move(size):
    """Bit for bit, also for episodes longer than the window and windows of one move."""
    rng = np.random.default_rng(3)
    whole, by_move, p, window, total = Curriculum(CurriculumConfig(p_start=20.0, window=size)), [], 20.0, [], 0
    for _ in range(400):
        moves, reached = int(rng.choice([rng.integers(0, 11), rng.integers(90, 130)], p=[0.9, 0.1])), bool(rng.random() < 0.4)
        whole.update_episode(moves, reached)
        total += moves
        for i in range(moves):
            window = (window + [reached and i == moves - 1])[-size:]
            p = step(p, sum(window))
        by_move.append((whole.p, p, whole.n_s, sum(window), list(whole._window) == window))
    assert all(a == b and n == m and same for a, b, n, m, same in by_move)
    assert whole.moves == total and len({a for a, *_ in by_move}) > 50  # p moved, clamps included


def test_one_eq1_decision_for_scalars_and_arrays():
    shared = np.array([0, 0, 1, 13, 14, 93, 92])
    m = np.array([0, 1, 1, 15, 15, 100, 100])
    want = [False, False, True, False, True, True, False]
    assert list(overlap_matches(shared, m, 0.93)) == want
    assert [bool(overlap_matches(int(a), int(b), 0.93)) for a, b in zip(shared, m)] == want
    assert list(overlap_matches(shared, m, required=required_overlap(m, 0.93))) == want
