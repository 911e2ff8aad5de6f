"""Similarity between two states, the paper's Eq. 1.

    sigma = N_s / min(N_A, N_B)

N_s is the number of active channels the states share, N_A and N_B their numbers of
active channels. Two states *match* when sigma >= the threshold (0.93 in the paper).

Defined edge case: a state with no active channel carries no information, so its
similarity to anything (an empty state included) is 0 and it matches nothing.

To keep every implementation (this one, the index, the brute-force scan) exactly in
agreement, a match is decided in integers: ``N_s >= required_overlap(min(N_A, N_B), t)``,
where ``required_overlap`` is the least integer k with k / m >= t. Floating-point
``ceil(t * m)`` is off by one for values like 0.93 * 100 = 93.00000000000001.
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_THRESHOLD = 0.93
_EPS = 1e-9


def required_overlap(m: int | np.ndarray, threshold: float = DEFAULT_THRESHOLD):
    """Least number of shared channels for a match when the smaller state has m channels."""
    if isinstance(m, np.ndarray):
        return np.ceil(threshold * m.astype(np.float64) - _EPS).astype(np.int64)
    return int(math.ceil(threshold * m - _EPS))


def overlap_matches(shared, m, threshold: float = DEFAULT_THRESHOLD, required=None):
    """Eq. 1's decision from N_s (``shared``) and m = min(N_A, N_B): ``m > 0 and N_s >= required_overlap(m, t)``.

    Works elementwise on arrays as on scalars. ``required`` is ``required_overlap(m, threshold)``
    where the caller already has it (the index keeps it as a table over m).
    """
    if required is None:
        required = required_overlap(m, threshold)
    return (m > 0) & (shared >= required)


def shared_count(a: np.ndarray, b: np.ndarray) -> int:
    """N_s of two sparse (sorted, unique) states."""
    return int(np.intersect1d(a, b, assume_unique=True).size)


def similarity(a: np.ndarray, b: np.ndarray) -> float:
    """Eq. 1 on two sparse states."""
    m = min(len(a), len(b))
    if m == 0:
        return 0.0
    return shared_count(a, b) / m


def matches(a: np.ndarray, b: np.ndarray, threshold: float = DEFAULT_THRESHOLD) -> bool:
    return bool(overlap_matches(shared_count(a, b), min(len(a), len(b)), threshold))


def popcount_rows(rows: np.ndarray) -> np.ndarray:
    """Active channels per packed row (shape (n, n_bytes) uint8)."""
    return np.bitwise_count(rows).sum(axis=1, dtype=np.int64)


def match_mask_packed(
    rows: np.ndarray,
    row_counts: np.ndarray,
    query: np.ndarray,
    threshold: float = DEFAULT_THRESHOLD,
    chunk: int = 16384,
) -> np.ndarray:
    """Brute force Eq. 1 of one packed query against every packed row: a bool mask.

    ``row_counts`` are the rows' popcounts (kept beside the rows, as any store would).
    """
    q_count = int(np.bitwise_count(query).sum())
    out = np.zeros(len(rows), dtype=bool)
    if q_count == 0:
        return out
    for lo in range(0, len(rows), chunk):
        block = rows[lo : lo + chunk]
        shared = np.bitwise_count(block & query).sum(axis=1, dtype=np.int64)
        m = np.minimum(row_counts[lo : lo + chunk], q_count)
        out[lo : lo + chunk] = overlap_matches(shared, m, threshold)
    return out
