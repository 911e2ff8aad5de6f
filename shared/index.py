"""The similarity index under the sequence library: every stored state that matches (Eq. 1).

The paper's S-Learning Engine compares each new state with every stored one,
``sigma = N_s / min(N_A, N_B) >= 0.93`` (Eq. 1, section II.B). :class:`SimilarityIndex`
returns exactly the rows that this brute-force comparison (:class:`BruteForceIndex`,
``slearn.shared.similarity.match_mask_packed``) returns, without looking at every stored state.

Structure: a forest of *cluster trees* over the packed rows. Each tree node holds a
representative set P (the channels active in most of its rows, by a vote of at most a few
hundred of them: any P keeps the index exact, a close one keeps it fast), the largest numbers of
channels by which a row below it lacks P (``A``) or adds to P (``B``), and the range of the
rows' sizes. A query computes the exact overlap ``s = |q & P|`` of every node it visits
from its parent's (a node stores only its difference from its parent, a few channels),
so that each row x below has ``s - A <= N_s(q, x) <= s + B``. Because
``required_overlap(m)`` never decreases with m, a subtree in which even the worst row
clears the requirement of the largest row is accepted whole; one in which even the best
row misses the requirement of the smallest is skipped whole; only undecided leaves look at
their rows, each coded as its difference from the leaf's P (its bounds first, then the few
channels). All decisions are integer comparisons against the same ``required_overlap``
table that the brute force uses, so the index is exact, not approximate.

Trees are built by splitting rows in two (two-means in Hamming distance with majority-vote
centroids) until a node holds ``leaf_size`` rows. Adding stays cheap: new rows sit in a
tail that is scanned brute force; every ``flush_rows`` rows the tail becomes a small tree,
and once the small trees hold ``segment_rows`` rows they are rebuilt as one large tree.
Removal is a tombstone (a cleared bit in the live mask); rebuilds leave removed rows out.

The hot loops run in :mod:`slearn.shared.index_numba` when numba is importable; the functions
here are their readable numpy twins, used without numba and by the tests.
"""

from __future__ import annotations

import math

import numpy as np

from slearn.shared.growable import Growable
from slearn.shared.similarity import DEFAULT_THRESHOLD, match_mask_packed, overlap_matches, required_overlap

# Columns of the node table and of the per-row table that build_tree returns.
LO, HI, LEFT, RIGHT, A, B, SMIN, SMAX, DSTART, DMID, DEND, RSTART = range(12)
NPLUS, NMINUS, SIZE, ABS = range(4)
MAJORITY_SAMPLE = 256  # a node's representative is voted by about this many of its rows
_CHUNK = 1024  # states packed at a time by add_many: small temporaries, no page faults


class _Forest:
    """Trees over disjoint rows, their tables concatenated so that one walk covers them all."""

    def __init__(self, ent_dtype):
        self.roots = Growable(np.int64)
        self.nodes = Growable(np.int64, (12,))
        self.d_ent = Growable(ent_dtype)
        self.perm = Growable(np.int64)
        self.meta = Growable(ent_dtype, (4,))
        self.r_ent = Growable(ent_dtype)
        self._parts = (self.roots, self.nodes, self.d_ent, self.perm, self.meta, self.r_ent)
        self.generation = 0
        """Counts clears: a reader that keeps something per node knows when to start over."""

    def add(self, tree, row_ids: np.ndarray) -> None:
        """Append one tree whose local row i is the index's row ``row_ids[i]``."""
        nodes, d_ent, perm, meta, r_ent = tree
        nodes = np.array(nodes)
        nodes[:, [LO, HI]] += len(self.perm)
        for col in (LEFT, RIGHT):
            nodes[nodes[:, col] >= 0, col] += len(self.nodes)
        nodes[:, [DSTART, DMID, DEND]] += len(self.d_ent)
        nodes[:, RSTART] += len(self.r_ent)
        self.roots.append(len(self.nodes))
        self.nodes.extend(nodes)
        self.d_ent.extend(d_ent)
        self.perm.extend(row_ids[perm])
        self.meta.extend(meta)
        self.r_ent.extend(r_ent)

    def clear(self) -> None:
        for g in self._parts:
            g.truncate(0)
        self.generation += 1

    def tables(self):
        return tuple(g.view for g in self._parts)

    def nbytes(self) -> int:
        return sum(g.nbytes for g in self._parts)


class _RowStore:
    """Packed rows, their sizes and a live mask: what both indexes keep, and validation."""

    def __init__(self, n_channels: int, threshold: float, pad: int):
        if int(n_channels) < 1:
            raise ValueError(f"n_channels must be positive, got {n_channels}")
        threshold = float(threshold)
        if not math.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold}")
        self.n_channels = int(n_channels)
        self.threshold = threshold
        self.n_bytes = (self.n_channels + 7) // 8
        self._stride = -(-self.n_bytes // pad) * pad
        self._packed = Growable(np.uint8, (self._stride,))
        self._sizes = Growable(np.int64)
        self._live = Growable(np.uint64)  # bit r % 64 of word r // 64: row r not removed
        self._n_live = 0
        self._req_cache: dict[float, np.ndarray] = {}

    # -- the API both share -----------------------------------------------------------

    @property
    def n_rows(self) -> int:
        """Rows ever added; row ids are 0 .. n_rows - 1."""
        return len(self._sizes)

    def __len__(self) -> int:
        return self._n_live

    def packed_rows(self) -> np.ndarray:
        """All rows ever added as packed bits, ``(n_rows, n_bytes)`` uint8.

        A view (no copy), valid until the next add; removed rows are still in it.
        """
        return self._packed.view[:, : self.n_bytes]

    def sizes(self, rows) -> np.ndarray:
        """The active channels of each given row (removed rows included)."""
        return self._sizes.view[np.asarray(rows, dtype=np.int64)]

    def add(self, state: np.ndarray) -> int:
        """Append one state (sorted unique channel indices); its row id. O(|state|) amortized."""
        q = self._check(state)
        row = self._packed.grow_zeroed(1)[0]
        np.bitwise_or.at(row, q >> 3, (0x80 >> (q & 7)).astype(np.uint8))
        return int(self._added(np.array([len(q)]))[0])

    def add_many(self, states) -> np.ndarray:
        """Append states; their new row ids. If any state is malformed, none is added."""
        arrays = [self._check(s, full=False) for s in states]
        first, lengths = len(self._packed), []
        try:
            for lo in range(0, len(arrays), _CHUNK):
                chunk = arrays[lo : lo + _CHUNK]
                sizes = np.fromiter(map(len, chunk), np.int64, len(chunk))
                channels = np.concatenate(chunk).astype(np.int64) if sizes.sum() else np.empty(0, np.int64)
                self._pack_chunk(sizes, channels, self._packed.grow_zeroed(len(chunk)))
                lengths.append(sizes)
        except ValueError:
            self._packed.truncate(first)
            raise
        return self._added(np.concatenate(lengths) if lengths else np.empty(0, np.int64))

    def add_packed(self, rows: np.ndarray) -> np.ndarray:
        """Append states given as packed bits, ``(k, n_bytes)`` uint8 (as :meth:`packed_rows`
        holds them); their new row ids. ValueError, and nothing added, unless every row has
        the index's width and no bit set past the last channel."""
        rows = np.asarray(rows)
        if rows.dtype != np.uint8 or rows.ndim != 2 or rows.shape[1] != self.n_bytes:
            raise ValueError(f"packed states must be (k, {self.n_bytes}) uint8, got {rows.dtype} {rows.shape}")
        tail = (0xFF >> (self.n_channels % 8)) if self.n_channels % 8 else 0
        if len(rows) and np.any(rows[:, -1] & tail):
            raise ValueError("a packed state has bits set past the last channel")
        self._packed.grow_zeroed(len(rows))[:, : self.n_bytes] = rows
        return self._added(np.bitwise_count(rows).sum(axis=1, dtype=np.int64))

    def _pack_chunk(self, sizes: np.ndarray, channels: np.ndarray, block: np.ndarray) -> None:
        """Check states given as sizes and concatenated channels, and pack them into block."""
        if channels.size:
            step = np.diff(channels)
            step[np.cumsum(sizes)[:-1][sizes[1:] > 0] - 1] = 1  # a new state may start lower
            if channels.min() < 0 or channels.max() >= self.n_channels or np.any(step <= 0):
                raise ValueError(f"a state must be strictly increasing channel indices in [0, {self.n_channels})")
        owner = np.repeat(np.arange(len(sizes)), sizes)
        np.bitwise_or.at(block, (owner, channels >> 3), (0x80 >> (channels & 7)).astype(np.uint8))

    def _added(self, lengths: np.ndarray) -> np.ndarray:
        """Book the rows just packed: sizes, live bits, then let the index catch up."""
        first, k = self.n_rows, len(lengths)
        self._sizes.extend(lengths)
        self._live.grow_zeroed(-(-self.n_rows // 64) - len(self._live))
        live, end = self._live.view, first + k
        for word in range(first >> 6, ((end - 1) >> 6) + 1) if k else ():  # the rows are consecutive
            a, b = max(first, word << 6), min(end, (word + 1) << 6)
            live[word] |= np.uint64(((1 << (b - a)) - 1) << (a & 63))
        ids = np.arange(first, end)
        self._n_live += k
        if k:
            self._after_add()
        return ids

    def remove(self, row: int) -> None:
        """Tombstone a row: it is never returned again. Removing it twice is harmless."""
        row = int(row)
        if not 0 <= row < self.n_rows:
            raise IndexError(f"row {row} was never added (n_rows = {self.n_rows})")
        word, bit = self._live.view[row >> 6], np.uint64(1) << np.uint64(row & 63)
        if word & bit:
            self._live.view[row >> 6] = word & ~bit
            self._n_live -= 1

    def overlaps(self, state: np.ndarray, rows) -> np.ndarray:
        """N_s of the state with each given row (removed rows included), for ranking."""
        return self._overlaps(self._pack(self._check(state)), self._rows(rows))

    def overlaps_packed(self, row: np.ndarray, rows) -> np.ndarray:
        """:meth:`overlaps` of a state given as its packed bits (``n_bytes`` uint8, as
        :meth:`packed_rows` holds them): no unpacking, no packing again."""
        q = np.zeros(self._stride, np.uint8)
        q[: self.n_bytes] = row
        return self._overlaps(q, self._rows(rows))

    def _rows(self, rows) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64).ravel()
        if rows.size and (rows.min() < 0 or rows.max() >= self.n_rows):
            raise IndexError("row id outside 0 .. n_rows - 1")
        return rows

    def _overlaps(self, q: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return np.bitwise_count(self._packed.view[rows] & q).sum(axis=1, dtype=np.int64)

    # -- helpers ----------------------------------------------------------------------

    def _after_add(self) -> None:
        pass

    def _check(self, state, full: bool = True) -> np.ndarray:
        """A state as an int64 array; ValueError unless sorted unique indices in range."""
        arr = np.asarray(state)
        if arr.ndim != 1:
            raise ValueError(f"a state is a 1-d array of channel indices, got shape {arr.shape}")
        if arr.size == 0:
            return np.empty(0, np.int64)
        if arr.dtype.kind not in "iu":  # np.issubdtype(.., np.integer), without its microseconds
            raise ValueError(f"channel indices must be integers, got {arr.dtype}")
        if full:
            arr = arr.astype(np.int64)
            if arr[0] < 0 or arr[-1] >= self.n_channels or np.any(arr[1:] <= arr[:-1]):
                raise ValueError(f"a state must be strictly increasing channel indices in [0, {self.n_channels})")
        return arr

    def _pack(self, q: np.ndarray) -> np.ndarray:
        packed = np.zeros(self._stride, np.uint8)
        np.bitwise_or.at(packed, q >> 3, (0x80 >> (q & 7)).astype(np.uint8))
        return packed

    def _req(self, threshold) -> np.ndarray:
        """required_overlap(m, t) for m = 0 .. n_channels, after checking t."""
        t = self.threshold if threshold is None else float(threshold)
        if not t >= self.threshold:  # also refuses NaN
            raise ValueError(f"threshold {t} is below the index's build threshold {self.threshold}")
        req = self._req_cache.get(t)
        if req is None:  # (a get, not a lookup after a test: queries may run in threads)
            if len(self._req_cache) > 16:
                self._req_cache = {}
            req = self._req_cache[t] = required_overlap(np.arange(self.n_channels + 1, dtype=np.int64), t)
        return req

    def _live_mask(self, lo: int = 0, hi: int | None = None) -> np.ndarray:
        """Whether each row lo..hi-1 is live, as bools."""
        hi = self.n_rows if hi is None else hi
        words = self._live.view[lo >> 6 : (hi + 63) >> 6]
        bits = np.unpackbits(words.view(np.uint8), bitorder="little")
        return bits[lo & 63 : (lo & 63) + hi - lo].astype(bool)


class BruteForceIndex(_RowStore):
    """Eq. 1 against every stored state with ``match_mask_packed``: the oracle and the baseline."""

    def __init__(self, n_channels: int, threshold: float = DEFAULT_THRESHOLD):
        super().__init__(n_channels, threshold, pad=1)

    def query(self, state: np.ndarray, threshold: float | None = None) -> np.ndarray:
        """Sorted ids of every live row x with sigma(state, x) >= threshold."""
        self._req(threshold)  # refuses a threshold below the build threshold
        t = self.threshold if threshold is None else float(threshold)
        q = self._pack(self._check(state))
        mask = match_mask_packed(self.packed_rows(), self._sizes.view, q[: self.n_bytes], t)
        return np.flatnonzero(mask & self._live_mask()).astype(np.int64)


class SimilarityIndex(_RowStore):
    """Exact index for Eq. 1 matches: cluster trees with overlap bounds (see the module doc).

    ``leaf_size``, ``flush_rows``, ``segment_rows`` and ``split_iterations`` trade build
    time against query time and never change a result. ``backend`` is ``"numba"``,
    ``"numpy"`` (the readable twins, slow) or ``"auto"`` (numba when importable).
    """

    def __init__(
        self,
        n_channels: int,
        threshold: float = DEFAULT_THRESHOLD,
        *,
        leaf_size: int = 64,
        flush_rows: int = 2048,
        segment_rows: int = 131072,
        split_iterations: int = 1,
        backend: str = "auto",
        background: bool = False,
    ):
        super().__init__(n_channels, threshold, pad=8)  # rows as whole uint64 words
        if not (leaf_size >= 1 and 1 <= flush_rows <= segment_rows):
            raise ValueError("need 1 <= leaf_size and 1 <= flush_rows <= segment_rows")
        self.leaf_size, self.flush_rows, self.segment_rows = int(leaf_size), int(flush_rows), int(segment_rows)
        self.split_iterations = int(split_iterations)
        self._nb = _numba_kernels(backend)
        self._ent_dtype = np.uint16 if self.n_channels < 1 << 16 else np.uint32  # also holds sizes
        self._big, self._small = _Forest(self._ent_dtype), _Forest(self._ent_dtype)
        # Rows [0, small_start) are in big trees, [small_start, tail_start) in small ones,
        # [tail_start, n_rows) in the tail.
        self._small_start = self._tail_start = 0
        self.background = bool(background)
        """Build trees on a thread of their own (numba's builds release the GIL), one at a time:
        the tail stays scanned until the tree is in, so no result changes. A finished tree goes
        in at the next add (views stay valid until the next add, as without it)."""
        self._pending: tuple | None = None  # (future, forest, row ids, merge, end of the rows built)

    @property
    def backend(self) -> str:
        return "numpy" if self._nb is None else "numba"

    def query(self, state: np.ndarray, threshold: float | None = None) -> np.ndarray:
        """Sorted int64 ids of every live row x with sigma(state, x) >= threshold.

        Decided as shared.similarity: ``N_s >= required_overlap(min(|q|, |x|), t)``;
        empty states match nothing; the default threshold is the build threshold and a
        lower one raises ValueError.
        """
        req = self._req(threshold)
        q, qp, qd = self.query_bits(state)
        if q.size == 0 or self.n_rows == 0:
            return np.empty(0, np.int64)
        nq, nb = len(q), self._nb
        words, sizes = self._words(), self._sizes.view
        if nb is None:
            out = np.zeros(self.n_rows, bool)
            scan_rows(self._packed.view, sizes, self._tail_start, self.n_rows, qp, nq, req, out)
            for forest in (self._big, self._small):
                query_forest(*forest.tables(), qd, nq, req, out)
            return np.flatnonzero(out & self._live_mask()).astype(np.int64)
        out = np.zeros(len(self._live), np.uint64)
        nb.scan_rows(words, sizes, self._tail_start, self.n_rows, qp.view(np.uint64), nq, req, out)
        for forest in (self._big, self._small):
            if len(forest.roots):
                nb.query_forest(*forest.tables(), qd, nq, req, out)
        return nb.bits_to_rows(out, self._live.view)

    def query_bits(self, state) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A query state checked, as its packed bits (one row of index bytes) and as dense 0/1
        bytes over the channels: the forms a walk of the trees reads."""
        if self._nb is None:
            q = self._check(state)
            dense = np.zeros(self.n_channels, np.uint8)
            dense[q] = 1
            return q, self._pack(q), dense
        q = self._check(state, full=False)
        packed, dense = np.zeros(self._stride, np.uint8), np.zeros(self.n_channels, np.uint8)
        if not self._nb.pack_query(q, self.n_channels, packed, dense):
            raise ValueError(f"a state must be strictly increasing channel indices in [0, {self.n_channels})")
        return q, packed, dense

    def _pack_chunk(self, sizes, channels, block) -> None:
        if self._nb is None:
            return super()._pack_chunk(sizes, channels, block)
        if not self._nb.pack_states(sizes, channels, self.n_channels, block):
            raise ValueError(f"a state must be strictly increasing channel indices in [0, {self.n_channels})")

    def _overlaps(self, q: np.ndarray, rows: np.ndarray) -> np.ndarray:
        if self._nb is None:
            return super()._overlaps(q, rows)
        return self._nb.overlaps(self._words(), rows, q.view(np.uint64))

    def walk_parts(self):
        """What a walk over every row needs: the forests (big, small), the first tail row,
        and the packed rows as words, their sizes and the live mask. Views, valid until
        the next add; for plan selection's own walk (:mod:`slearn.shared.plans_numba`)."""
        return (self._big, self._small), self._tail_start, self._words(), self._sizes.view, self._live.view

    def info(self) -> dict:
        """Sizes of the parts, for benchmarks and the engine's stats."""
        return {
            "rows": self.n_rows, "live": len(self), "tail_rows": self.n_rows - self._tail_start,
            "big_trees": len(self._big.roots), "small_trees": len(self._small.roots),
            "nodes": len(self._big.nodes) + len(self._small.nodes),
            "bytes": self._packed.nbytes + self._sizes.nbytes + self._live.nbytes
            + self._big.nbytes() + self._small.nbytes(),
        }

    # -- keeping the trees up to date -------------------------------------------------

    def _words(self) -> np.ndarray:
        return self._packed.view.view(np.uint64)

    def _after_add(self) -> None:
        """Turn a long enough tail into trees; each row is built at most twice."""
        self._install_built()
        while self._pending is None and self.n_rows - self._tail_start >= self.flush_rows:
            end = min(self.n_rows, self._small_start + self.segment_rows)
            if end - self._small_start >= self.segment_rows:
                # The small trees and the tail make one big tree (straight away in a bulk load).
                self._build(self._big, self._small_start, end, merge=True)
            else:
                self._build(self._small, self._tail_start, end, merge=False)

    def _build(self, forest: _Forest, lo: int, hi: int, merge: bool) -> None:
        """Build rows [lo, hi) into ``forest`` (with ``merge`` the big one, in place of the small
        trees); in the background the tree goes in at a later add, once it is done."""
        ids = np.arange(lo, hi)
        keep = (self._sizes.view[lo:hi] > 0) & self._live_mask(lo, hi)  # the others never match
        ids = ids[keep]
        words, sizes = self._packed.view[ids], self._sizes.view[ids]  # copies: the builder's own
        if ids.size == 0:
            tree = None
        elif self._nb is None:
            tree = build_tree(words, sizes, self.n_channels, self.leaf_size, self.split_iterations, self._ent_dtype)
        else:
            args = (words.view(np.uint64), sizes, self.n_channels, self.leaf_size, self.split_iterations,
                    np.empty(0, self._ent_dtype))
            if self.background:
                self._pending = (_builder().submit(self._nb.build_tree, *args), forest, ids, merge, hi)
                return
            tree = self._nb.build_tree(*args)
        self._put(tree, forest, ids, merge, hi)

    def _put(self, tree, forest: _Forest, ids: np.ndarray, merge: bool, hi: int) -> None:
        if merge:
            self._small.clear()
            self._small_start = hi
        if tree is not None:
            forest.add(tree, ids)
        self._tail_start = hi

    def _install_built(self) -> None:
        """Put a finished background tree in, and start the next build that the tail calls for
        (at an add only, so that a caller's views of the trees hold until its next add)."""
        if self._pending is None or not self._pending[0].done():
            return
        future, forest, ids, merge, hi = self._pending
        self._pending = None
        self._put(future.result(), forest, ids, merge, hi)
        self._after_add()

    def wait_built(self) -> None:
        """Wait for every background build that the rows so far call for (tests, benchmarks)."""
        while self._pending is not None:
            self._pending[0].result()
            self._install_built()


def background_index(n_channels: int, threshold: float = DEFAULT_THRESHOLD) -> SimilarityIndex:
    """The services' index (the Engine's and each Planner's replica): its trees built on a
    thread beside the one that serves, which a build of the big tree would stall for
    seconds. Its answers are the inline index's."""
    return SimilarityIndex(n_channels, threshold, background=True)


_BUILDER = None


def _builder():
    """The one thread that builds trees in the background, for every index of the process."""
    global _BUILDER
    if _BUILDER is None:
        from concurrent.futures import ThreadPoolExecutor

        _BUILDER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="index-build")
    return _BUILDER


def _numba_kernels(backend: str):
    if backend not in ("auto", "numba", "numpy"):
        raise ValueError(f"backend must be auto, numba or numpy, got {backend!r}")
    if backend == "numpy":
        return None
    try:
        from slearn.shared import index_numba
    except ImportError:
        if backend == "numba":
            raise
        return None
    return index_numba


# -- the readable twins of shared.index_numba --------------------------------------------
# They live here, beside the structure they explain, which is why this file is long.


def _ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """The positions start..end-1 of several slices, concatenated."""
    lengths = ends - starts
    return np.arange(lengths.sum()) + np.repeat(starts - np.cumsum(lengths) + lengths, lengths)


def _hits(qd: np.ndarray, ent: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """For each slice ent[start:end] of channels, how many of them the query has."""
    owner = np.repeat(np.arange(len(starts)), ends - starts)
    hits = qd[ent[_ranges(starts, ends)]]
    return np.bincount(owner, weights=hits, minlength=len(starts)).astype(np.int64)


def _channels(packed: np.ndarray, n_channels: int) -> np.ndarray:
    return np.flatnonzero(np.unpackbits(packed, count=n_channels))


def _majority(packed: np.ndarray, rows: np.ndarray, n_channels: int) -> np.ndarray:
    """Packed set of the channels active in more than half of the voters: evenly spaced
    rows, at least MAJORITY_SAMPLE of them (any set would do for exactness; this one is
    close to the rows, so the bounds are tight)."""
    voters = rows[:: max(1, len(rows) // MAJORITY_SAMPLE)]
    counts = np.zeros(n_channels, np.int64)
    for lo in range(0, len(voters), 4096):  # bounded memory: unpack 4096 rows at a time
        counts += np.unpackbits(packed[voters[lo : lo + 4096]], axis=1, count=n_channels).sum(axis=0, dtype=np.int64)
    rep = np.zeros(packed.shape[1], np.uint8)
    rep[: (n_channels + 7) // 8] = np.packbits(2 * counts > len(voters))
    return rep


def _distance(packed: np.ndarray, rows: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.bitwise_count(packed[rows] ^ c).sum(axis=1, dtype=np.int64)


def _split(packed, rows, n_channels, n_iter):
    """Two-means in Hamming distance, seeded by a far-apart pair: (left, right) or None."""
    c1 = packed[rows[np.argmax(_distance(packed, rows, packed[rows[0]]))]]
    c0 = packed[rows[np.argmax(_distance(packed, rows, c1))]]
    for it in range(n_iter + 1):
        side = _distance(packed, rows, c1) < _distance(packed, rows, c0)
        if not 0 < side.sum() < len(rows):
            return None
        if it < n_iter:
            c0, c1 = _majority(packed, rows[~side], n_channels), _majority(packed, rows[side], n_channels)
    return rows[~side], rows[side]


def build_tree(packed, sizes, n_channels, leaf_size=64, n_iter=1, ent_dtype=np.uint16):
    """The cluster tree over rows 0..S-1 of ``packed`` (S, stride) uint8, none of them empty.

    Returns ``(nodes, d_ent, perm, meta, r_ent)``. ``nodes`` has a row per node (columns
    LO..RSTART), in depth-first order, left child first; a node's difference from its
    parent's P is ``d_ent[DSTART:DMID]`` (channels it adds) and ``[DMID:DEND]`` (channels
    it drops). Leaf positions LO..HI-1 hold rows ``perm[LO:HI]``; row i's difference from
    its leaf's P follows the previous row's in ``r_ent`` from the leaf's RSTART: NPLUS
    added channels, then NMINUS dropped ones (or, flagged ABS, the row's own channels,
    when those are fewer). ``meta`` holds NPLUS, NMINUS, SIZE, ABS per position.
    """
    S = len(packed)
    nodes, d_ent, meta, r_ent, reps = [], [], [], [], []
    perm = np.arange(S)
    stack = [(0, S, -1, False)]
    zero = np.zeros(packed.shape[1], np.uint8)
    n_d = n_r = 0
    while stack:
        lo, hi, par, is_right = stack.pop()
        v = len(nodes)
        if par >= 0:
            nodes[par][RIGHT if is_right else LEFT] = v
        rows = perm[lo:hi]
        rep = _majority(packed, rows, n_channels)
        reps.append(rep)
        inter = np.bitwise_count(packed[rows] & rep).sum(axis=1, dtype=np.int64)
        rep_size = int(np.bitwise_count(rep).sum())
        a_max, b_max = int((rep_size - inter).max()), int((sizes[rows] - inter).max())
        parent = reps[par] if par >= 0 else zero
        adds, drops = _channels(rep & ~parent, n_channels), _channels(parent & ~rep, n_channels)
        d_ent += [adds, drops]
        node = [lo, hi, -1, -1, a_max, b_max, int(sizes[rows].min()), int(sizes[rows].max()),
                n_d, n_d + len(adds), n_d + len(adds) + len(drops), n_r]
        nodes.append(node)
        n_d = node[DEND]
        halves = None
        if hi - lo > leaf_size and a_max + b_max > 0:
            halves = _split(packed, rows, n_channels, n_iter)
        if halves is None:  # a leaf: its rows, coded against its representative
            for r in rows:
                plus, minus = _channels(packed[r] & ~rep, n_channels), _channels(rep & ~packed[r], n_channels)
                absolute = len(plus) + len(minus) >= sizes[r]
                if absolute:  # the row is shorter than its difference
                    plus, minus = _channels(packed[r], n_channels), plus[:0]
                meta.append([len(plus), len(minus), sizes[r], absolute])
                r_ent += [plus, minus]
                n_r += len(plus) + len(minus)
        else:
            perm[lo:hi] = np.concatenate(halves)
            mid = lo + len(halves[0])
            stack += [(mid, hi, v, True), (lo, mid, v, False)]
    cat = lambda parts: np.concatenate(parts).astype(ent_dtype) if parts else np.empty(0, ent_dtype)  # noqa: E731
    meta = np.array(meta, np.int64).reshape(-1, 4).astype(ent_dtype)
    return np.array(nodes, np.int64), cat(d_ent), perm, meta, cat(r_ent)


def query_forest(roots, nodes, d_ent, perm, meta, r_ent, qd, nq, req, out) -> None:
    """Mark in the bool mask ``out`` every row of the trees that matches, level by level.

    For a node with exact overlap s = |q & P| (its parent's s plus the hits of what it
    adds, minus the hits of what it drops), every row x below has
    s - A <= N_s(q, x) <= s + B. Since req is non-decreasing, the subtree matches wholly
    when s - A >= req[min(nq, SMAX)] and not at all when s + B < req[min(nq, SMIN)].
    """
    frontier, s_parent = np.asarray(roots), np.zeros(len(roots), np.int64)
    meta = meta.astype(np.int64)
    while frontier.size:
        nd = nodes[frontier]
        s = s_parent + _hits(qd, d_ent, nd[:, DSTART], nd[:, DMID]) - _hits(qd, d_ent, nd[:, DMID], nd[:, DEND])
        accept = s - nd[:, A] >= req[np.minimum(nq, nd[:, SMAX])]
        reject = s + nd[:, B] < req[np.minimum(nq, nd[:, SMIN])]
        out[perm[_ranges(nd[accept, LO], nd[accept, HI])]] = True
        open_ = ~accept & ~reject
        # Undecided leaves: every row exactly, from its leaf's s and its own difference.
        leaf = open_ & (nd[:, LEFT] < 0)
        counts = nd[leaf, HI] - nd[leaf, LO]
        pos = _ranges(nd[leaf, LO], nd[leaf, HI])
        mt = meta[pos]
        length = mt[:, NPLUS] + mt[:, NMINUS]
        first = np.cumsum(counts) - counts  # where each leaf's rows begin in pos
        within = np.cumsum(length) - length
        start = np.repeat(nd[leaf, RSTART], counts) + within - np.repeat(within[first[counts > 0]], counts[counts > 0])
        base = np.where(mt[:, ABS] == 1, 0, np.repeat(s[leaf], counts))
        plus_end = start + mt[:, NPLUS]
        sx = base + _hits(qd, r_ent, start, plus_end) - _hits(qd, r_ent, plus_end, plus_end + mt[:, NMINUS])
        out[perm[pos[sx >= req[np.minimum(nq, mt[:, SIZE])]]]] = True
        inner = open_ & ~leaf
        frontier = np.concatenate([nd[inner, LEFT], nd[inner, RIGHT]])
        s_parent = np.concatenate([s[inner], s[inner]])


def scan_rows(packed, sizes, lo, hi, q_packed, nq, req, out) -> None:
    """Brute force over rows lo..hi-1 (the unindexed tail), marking matches in out."""
    shared = np.bitwise_count(packed[lo:hi] & q_packed).sum(axis=1, dtype=np.int64)
    m = np.minimum(nq, sizes[lo:hi])
    out[lo:hi] |= overlap_matches(shared, m, required=req[m])
