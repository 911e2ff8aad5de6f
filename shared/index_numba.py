"""Hot kernels of the similarity index for Eq. 1, compiled with numba.

The readable versions, and the reasoning, are in :mod:`slearn.shared.index`; each kernel here
computes exactly what its twin there computes, with loops, and ``tests/test_index.py``
checks them against each other and against the brute-force scan (BECCA's ``model.py`` /
``model_numba.py`` split). Packed rows are viewed as ``uint64`` words, so an overlap costs
``ceil(n_channels / 64)`` hardware ``popcnt``; result sets are bit masks of row ids.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from slearn.shared.index import (
    ABS, DEND, DMID, DSTART, HI, LEFT, LO, MAJORITY_SAMPLE, NMINUS, NPLUS, RIGHT, RSTART, SIZE, SMAX, SMIN, A, B,
)


@intrinsic
def _popcount(typingctx, x):
    """The CPU's popcnt on a uint64 (numba has no builtin for it)."""

    def codegen(context, builder, signature, args):
        return builder.ctpop(args[0])

    return types.uint64(types.uint64), codegen


@intrinsic
def _trailing_zeros(typingctx, x):
    """The CPU's tzcnt on a nonzero uint64."""

    def codegen(context, builder, signature, args):
        return builder.cttz(args[0], ir.Constant(ir.IntType(1), 0))

    return types.uint64(types.uint64), codegen


@numba.njit(cache=True, inline="always")
def _and_count(a, b):
    s = 0
    for w in range(a.shape[0]):
        s += _popcount(a[w] & b[w])
    return s


@numba.njit(cache=True, inline="always")
def _xor_count(a, b):
    s = 0
    for w in range(a.shape[0]):
        s += _popcount(a[w] ^ b[w])
    return s


@numba.njit(cache=True, inline="always")
def _set(bits, r):
    bits[r >> 6] |= np.uint64(1) << np.uint64(r & 63)


@numba.njit(cache=True, nogil=True)
def scan_rows(words, sizes, lo, hi, q_words, nq, req, out):
    """Brute force over rows lo..hi-1 (the unindexed tail): set each match's bit in out."""
    for r in range(lo, hi):
        m = min(nq, sizes[r])
        if m > 0 and _and_count(words[r], q_words) >= req[m]:
            _set(out, r)


@numba.njit(cache=True)
def pack_states(sizes, channels, n_channels, out):
    """Pack states (sizes, concatenated channels) into rows of out; False if one is malformed."""
    k = 0
    for i in range(sizes.shape[0]):
        prev = -1
        for _ in range(sizes[i]):
            c = channels[k]
            k += 1
            if c <= prev or c >= n_channels:  # also catches c < 0
                return False
            out[i, c >> 3] |= np.uint8(0x80 >> (c & 7))
            prev = c
    return True


@numba.njit(cache=True)
def pack_query(state, n_channels, packed, dense):
    """One state into its packed bits (``pack_states`` of one row) and its dense 0/1 bytes
    (a query's two forms); False if malformed."""
    if not pack_states(np.full(1, state.shape[0], np.int64), state, n_channels, packed.reshape(1, packed.shape[0])):
        return False
    for k in range(state.shape[0]):
        dense[state[k]] = 1
    return True


@numba.njit(cache=True, nogil=True)
def unpack_states(rows, n_channels, out):
    """The inverse of pack_states: each packed row's channels, in order, into out; the sizes."""
    sizes = np.zeros(rows.shape[0], np.int64)
    k = 0
    for i in range(rows.shape[0]):
        for b in range(rows.shape[1]):
            v = rows[i, b]
            if v:
                for j in range(8):
                    if v & (0x80 >> j) and 8 * b + j < n_channels:
                        out[k] = 8 * b + j
                        k += 1
        sizes[i] = k
    return sizes


@numba.njit(cache=True, nogil=True)
def overlaps(words, rows, q_words):
    """N_s of the query with each given row."""
    out = np.empty(rows.shape[0], np.int64)
    for i in range(rows.shape[0]):
        out[i] = _and_count(words[rows[i]], q_words)
    return out


@numba.njit(cache=True, nogil=True)
def bits_to_rows(bits, live):
    """Sorted row ids whose bit is set in both masks."""
    n = 0
    for w in range(bits.shape[0]):
        n += _popcount(bits[w] & live[w])
    out = np.empty(n, np.int64)
    k = 0
    for w in range(bits.shape[0]):
        x = bits[w] & live[w]
        while x:
            out[k] = w * 64 + np.int64(_trailing_zeros(x))
            k += 1
            x &= x - np.uint64(1)
    return out


# -- building one tree ------------------------------------------------------------------


@numba.njit(cache=True)
def _majority(out, words, rows, counts):
    """Pack into out the channels active in more than half of the voters; their number."""
    counts[:] = 0
    voters = rows[:: max(1, rows.shape[0] // MAJORITY_SAMPLE)]
    for r in voters:
        for w in range(words.shape[1]):
            x = words[r, w]
            while x:
                p = np.int64(_trailing_zeros(x))
                counts[w * 64 + (p & ~7) + 7 - (p & 7)] += 1  # numpy.packbits bit order
                x &= x - np.uint64(1)
    out[:] = 0
    buf = out.view(np.uint8)
    n, size = voters.shape[0], 0
    for c in range(counts.shape[0]):
        if 2 * counts[c] > n:
            buf[c >> 3] |= np.uint8(0x80 >> (c & 7))
            size += 1
    return size


@numba.njit(cache=True)
def _split(words, perm, lo, hi, counts, n_iter):
    """Two-means in Hamming space over perm[lo:hi], reordered in place; the split point."""
    rows = perm[lo:hi]
    n, nw = rows.shape[0], words.shape[1]
    c0 = np.empty(nw, np.uint64)
    c1 = np.empty(nw, np.uint64)
    best, far = -1, rows[0]
    for r in rows:
        d = _xor_count(words[r], words[rows[0]])
        if d > best:
            best, far = d, r
    c1[:] = words[far]
    best, far = -1, rows[0]
    for r in rows:
        d = _xor_count(words[r], c1)
        if d > best:
            best, far = d, r
    c0[:] = words[far]
    side = np.empty(n, np.bool_)
    n1 = 0
    for it in range(n_iter + 1):
        n1 = 0
        for i in range(n):
            side[i] = _xor_count(words[rows[i]], c1) < _xor_count(words[rows[i]], c0)
            n1 += side[i]
        if n1 == 0 or n1 == n or it == n_iter:
            break
        _majority(c0, words, rows[~side], counts)
        _majority(c1, words, rows[side], counts)
    if n1 == 0 or n1 == n:
        return lo
    left, right = rows[~side].copy(), rows[side].copy()
    rows[: left.shape[0]] = left
    rows[left.shape[0] :] = right
    return lo + left.shape[0]


@numba.njit(cache=True)
def _diff(a_words, b_words, out, k):
    """Append the channels in a and not in b to out[k:], ascending; the new k."""
    buf_a, buf_b = a_words.view(np.uint8), b_words.view(np.uint8)
    for j in range(buf_a.shape[0]):
        x = np.int64(buf_a[j]) & ~np.int64(buf_b[j]) & 0xFF
        if x:
            for bit in range(8):
                if x & (0x80 >> bit):
                    out[k] = j * 8 + bit
                    k += 1
    return k


@numba.njit(cache=True, nogil=True)
def build_tree(words, sizes, n_channels, leaf_size, n_iter, ent_proto):
    """The cluster tree over rows 0..S-1 of words; same tables as shared.index.build_tree."""
    S, nw = words.shape
    perm = np.arange(S).astype(np.int64)
    max_nodes = 2 * S
    nodes = np.zeros((max_nodes, 12), np.int64)
    nodes[:, LEFT] = -1
    nodes[:, RIGHT] = -1
    meta = np.zeros((S, 4), ent_proto.dtype)
    d_ent = np.empty(4 * n_channels + 16, ent_proto.dtype)
    r_ent = np.empty(sizes.sum() + n_channels + 16, ent_proto.dtype)
    rep = np.zeros(nw, np.uint64)
    prep = np.zeros((64, nw), np.uint64)  # the parent's representative of each stack entry
    counts = np.zeros(n_channels, np.int64)
    zero = np.zeros(nw, np.uint64)
    stack = np.empty((max_nodes, 4), np.int64)  # (lo, hi, parent, is the right child)
    stack[0, 0], stack[0, 1], stack[0, 2], stack[0, 3] = 0, S, -1, 0
    sp, n_nodes, dk, rk = 1, 0, 0, 0
    while sp > 0:
        sp -= 1
        lo, hi, par, is_right = stack[sp, 0], stack[sp, 1], stack[sp, 2], stack[sp, 3]
        v = n_nodes
        n_nodes += 1
        if par >= 0:
            nodes[par, RIGHT if is_right else LEFT] = v
        rows = perm[lo:hi]
        rep_size = _majority(rep, words, rows, counts)
        a_max, b_max, s_lo, s_hi = 0, 0, n_channels + 1, 0
        for r in rows:
            inter = _and_count(words[r], rep)
            a_max = max(a_max, rep_size - inter)
            b_max = max(b_max, sizes[r] - inter)
            s_lo = min(s_lo, sizes[r])
            s_hi = max(s_hi, sizes[r])
        nodes[v, LO], nodes[v, HI], nodes[v, A], nodes[v, B] = lo, hi, a_max, b_max
        nodes[v, SMIN], nodes[v, SMAX] = s_lo, s_hi
        parent_rep = prep[sp] if par >= 0 else zero
        if dk + 2 * n_channels > d_ent.shape[0]:
            grown = np.empty(2 * (dk + 2 * n_channels), ent_proto.dtype)
            grown[:dk] = d_ent[:dk]
            d_ent = grown
        nodes[v, DSTART] = dk
        dk = _diff(rep, parent_rep, d_ent, dk)
        nodes[v, DMID] = dk
        dk = _diff(parent_rep, rep, d_ent, dk)
        nodes[v, DEND] = dk
        nodes[v, RSTART] = rk
        mid = lo
        if hi - lo > leaf_size and a_max + b_max > 0:
            mid = _split(words, perm, lo, hi, counts, n_iter)
        if mid == lo or mid == hi:  # a leaf: its rows, coded against its representative
            for i in range(lo, hi):
                r = perm[i]
                k = _diff(words[r], rep, r_ent, rk)
                k2 = _diff(rep, words[r], r_ent, k)
                if k2 - rk >= sizes[r]:  # the row is shorter than its difference
                    k = _diff(words[r], zero, r_ent, rk)
                    k2 = k
                    meta[i, ABS] = 1
                meta[i, NPLUS], meta[i, NMINUS], meta[i, SIZE] = k - rk, k2 - k, sizes[r]
                rk = k2
        else:
            if sp + 2 > prep.shape[0]:
                grown_p = np.zeros((2 * prep.shape[0], nw), np.uint64)
                grown_p[: prep.shape[0]] = prep
                prep = grown_p
            prep[sp] = rep
            prep[sp + 1] = rep
            stack[sp, 0], stack[sp, 1], stack[sp, 2], stack[sp, 3] = mid, hi, v, 1
            stack[sp + 1, 0], stack[sp + 1, 1], stack[sp + 1, 2], stack[sp + 1, 3] = lo, mid, v, 0
            sp += 2
    return nodes[:n_nodes].copy(), d_ent[:dk].copy(), perm, meta, r_ent[:rk].copy()


# -- querying a forest ------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def query_forest(roots, nodes, d_ent, perm, meta, r_ent, qd, nq, req, out):
    """Walk the trees from their roots, accepting or rejecting whole subtrees by bounds.

    A node's exact overlap s is its parent's plus the hits of its delta; every row x
    below it has ``s - A <= N_s(q, x) <= s + B``, and req is non-decreasing, so the
    subtree matches wholly when ``s - A >= req[min(nq, SMAX)]`` and not at all when
    ``s + B < req[min(nq, SMIN)]``. Undecided leaves decide their rows one by one.
    """
    st_v = np.empty(nodes.shape[0] + 1, np.int64)
    st_s = np.empty(nodes.shape[0] + 1, np.int64)
    sp = 0
    for t in range(roots.shape[0]):
        st_v[sp], st_s[sp] = roots[t], 0
        sp += 1
    while sp > 0:
        sp -= 1
        v, s = st_v[sp], st_s[sp]
        for k in range(nodes[v, DSTART], nodes[v, DMID]):
            s += qd[d_ent[k]]
        for k in range(nodes[v, DMID], nodes[v, DEND]):
            s -= qd[d_ent[k]]
        if s - nodes[v, A] >= req[min(nq, nodes[v, SMAX])]:
            for i in range(nodes[v, LO], nodes[v, HI]):
                _set(out, perm[i])
            continue
        if s + nodes[v, B] < req[min(nq, nodes[v, SMIN])]:
            continue
        if nodes[v, LEFT] >= 0:
            st_v[sp], st_s[sp] = nodes[v, RIGHT], s
            st_v[sp + 1], st_s[sp + 1] = nodes[v, LEFT], s
            sp += 2
            continue
        a = nodes[v, RSTART]
        for i in range(nodes[v, LO], nodes[v, HI]):
            n_plus, n_minus = np.int64(meta[i, NPLUS]), np.int64(meta[i, NMINUS])
            need = req[min(nq, np.int64(meta[i, SIZE]))]
            m = a + n_plus
            b = m + n_minus
            if meta[i, ABS]:
                sx = 0
                for k in range(a, m):
                    sx += qd[r_ent[k]]
            elif s - n_minus >= need:  # the row's own bounds first: free
                sx = need
            elif s + n_plus < need:
                sx = -1
            else:
                # Then its dropped channels, then its added ones, until the answer is known.
                sx = s
                for k in range(m, b):
                    sx -= qd[r_ent[k]]
                k = a
                while sx < need and sx + (m - k) >= need:
                    sx += qd[r_ent[k]]
                    k += 1
            if sx >= need:
                _set(out, perm[i])
            a = b
