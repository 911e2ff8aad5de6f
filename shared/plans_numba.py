"""Plan selection without the candidate set: a walk of the similarity index that keeps the best.

:func:`slearn.shared.plans.select_plan` (the readable version) takes every candidate row and
sorts them by the selection key. The key of a candidate row is, in this order:

1. whether a matching failure record predicts it to fail (predicted rows come last);
2. a *static* part that does not depend on the query, ``(primary, secondary)``: for
   ``"length"`` (moves to the goal, -weight), for ``"weight"`` (-weight, moves to the goal);
3. -similarity (Eq. 1's sigma, ``N_s / min(N_A, N_B)`` in float64);
4. the row id (the reference's stable sort keeps row order within ties).

The walk here visits the same cluster trees as ``index_numba.query_forest``, best first (a
heap ordered by a node's static bound, then its bound on sigma), and carries the best key
found so far. Each tree node also holds a lower bound of the static part over
its rows (kept by :class:`slearn.shared.plans.SelectionKeys`); a subtree whose bound is
worse than the best static part so far, or equal to it while its bound on sigma
(``(s + B) / min(SMIN, |q|)``) is below the best sigma, cannot hold the winner and is
skipped, whether or not its rows match. Only rows that could still win are counted, and
only candidates that beat the best are checked for history and predicted failure. Every
comparison is one the reference makes (same floats, same integers), so the result is the
same row, ties included. ``tests/test_select_plan.py`` checks it against the reference.
"""

from __future__ import annotations

import numba
import numpy as np

from slearn.shared.index import ABS, DEND, DMID, DSTART, HI, LEFT, LO, NMINUS, NPLUS, RIGHT, RSTART, SIZE, SMIN, A, B
from slearn.shared.index import SMAX
from slearn.shared.index_numba import _and_count

RULE_CODE = {"length": 0, "weight": 1}
# best_i: [found, predicted to fail, row]; best_f: [primary, secondary, sigma]
FOUND, PREDICTED, ROW = range(3)
PRIMARY, SECONDARY, SIGMA = range(3)


@numba.njit(cache=True, inline="always")
def _lex_less(p, s, bp, bs):
    return p < bp or (p == bp and s < bs)


@numba.njit(cache=True, inline="always")
def _beats(p, s, sim, r, best_f, best_row):
    """Whether (p, s, -sim, r) sorts before the best's, both not predicted to fail."""
    if p != best_f[PRIMARY]:
        return p < best_f[PRIMARY]
    if s != best_f[SECONDARY]:
        return s < best_f[SECONDARY]
    if sim != best_f[SIGMA]:
        return sim > best_f[SIGMA]
    return r < best_row


@numba.njit(cache=True, inline="always")
def _live(live, r):
    return (live[r >> 6] >> np.uint64(r & 63)) & np.uint64(1)


@numba.njit(cache=True, inline="always")
def static_key(tg, w, rule):
    """The static part of a row's key; (inf, inf) for a row that is no candidate (no goal
    ahead, or a removed sequence's: its weight is NaN, which no bound may hold)."""
    if tg < 1 or w != w:
        return np.inf, np.inf
    if rule == 0:
        return np.float64(tg), -w
    return -w, np.float64(tg)


@numba.njit(cache=True)
def _offer(r, p, s, shared, m, ctx, nq, req, best_i, best_f):
    """A matching row with static key (p, s): keep it if its whole key beats the best's."""
    words, qw, live, row_pos, sizes, pred_head, pred_next, prev_w, prev_n, req_h = ctx
    sim = shared / max(m, 1)
    if best_i[FOUND] and best_i[PREDICTED] == 0 and not _beats(p, s, sim, r, best_f, best_i[ROW]):
        return
    for back in range(1, prev_n.shape[0] + 1):  # history: earlier states match earlier rows
        if row_pos[r] < back:
            return
        pr = r - back
        mb = min(sizes[pr], prev_n[back - 1])
        if mb <= 0 or _and_count(words[pr], prev_w[back - 1]) < req_h[mb]:
            return
    predicted = 0
    f = pred_head[r]
    while f >= 0:
        mf = min(sizes[f], nq)
        if _live(live, f) and mf > 0 and _and_count(words[f], qw) >= req[mf]:
            predicted = 1
            break
        f = pred_next[f]
    if best_i[FOUND]:
        if predicted > best_i[PREDICTED]:
            return
        if predicted == best_i[PREDICTED] and not _beats(p, s, sim, r, best_f, best_i[ROW]):
            return
    best_i[FOUND], best_i[PREDICTED], best_i[ROW] = 1, predicted, r
    best_f[PRIMARY], best_f[SECONDARY], best_f[SIGMA] = p, s, sim


@numba.njit(cache=True, inline="always")
def _hopeless(bp, bs, sim_bound, best_i, best_f):
    """Whether rows with static key >= (bp, bs) and sigma <= sim_bound cannot beat the best."""
    if not best_i[FOUND] or best_i[PREDICTED]:
        return bp == np.inf
    if _lex_less(best_f[PRIMARY], best_f[SECONDARY], bp, bs):
        return True
    return bp == best_f[PRIMARY] and bs == best_f[SECONDARY] and sim_bound < best_f[SIGMA]


@numba.njit(cache=True, inline="always")
def _delta(nodes, d_ent, qd, v, s):
    for k in range(nodes[v, DSTART], nodes[v, DMID]):
        s += qd[d_ent[k]]
    for k in range(nodes[v, DMID], nodes[v, DEND]):
        s -= qd[d_ent[k]]
    return s


@numba.njit(cache=True, inline="always")
def _key_less(keys, i, j):
    for c in range(3):
        if keys[i, c] != keys[j, c]:
            return keys[i, c] < keys[j, c]
    return False


@numba.njit(cache=True, inline="always")
def _swap(keys, vals, i, j):
    for c in range(3):
        keys[i, c], keys[j, c] = keys[j, c], keys[i, c]
        vals[i, c], vals[j, c] = vals[j, c], vals[i, c]


@numba.njit(cache=True)
def _push(keys, vals, size, k0, k1, k2, v, s, acc):
    """Add an entry to the binary heap (keys, vals) of size entries; the new size."""
    i = size
    keys[i, 0], keys[i, 1], keys[i, 2] = k0, k1, k2
    vals[i, 0], vals[i, 1], vals[i, 2] = v, s, acc
    while i > 0 and _key_less(keys, i, (i - 1) >> 1):
        _swap(keys, vals, i, (i - 1) >> 1)
        i = (i - 1) >> 1
    return size + 1


@numba.njit(cache=True)
def _pop(keys, vals, size):
    """Drop the heap's least entry (read it at 0 before); the new size."""
    size -= 1
    _swap(keys, vals, 0, size)
    i = 0
    while True:
        c = 2 * i + 1
        if c >= size:
            break
        if c + 1 < size and _key_less(keys, c + 1, c):
            c += 1
        if not _key_less(keys, c, i):
            break
        _swap(keys, vals, i, c)
        i = c
    return size


@numba.njit(cache=True, nogil=True)
def best_in_forest(tables, root_words, nb_p, nb_s, pos_p, pos_s, qd, nq, req, ctx, best_i, best_f):
    """Walk one forest, updating the best (best_i, best_f) in place.

    ``root_words`` are the trees' root representatives packed (one popcount each, not a
    few hundred look-ups); ``nb_p, nb_s`` bound the static key of every row below each
    node from below; ``pos_p, pos_s`` are the static keys of the rows at each leaf position.
    """
    roots, nodes, d_ent, perm, meta, r_ent = tables
    qw, live = ctx[1], ctx[2]
    n = nodes.shape[0] + 1
    keys, vals = np.empty((n, 3), np.float64), np.empty((n, 3), np.int64)
    size = 0
    for t in range(roots.shape[0]):
        # A root's s is final; a child's is its parent's until its delta is counted (below).
        s0 = _and_count(root_words[t], qw)
        v = roots[t]
        size = _push(keys, vals, size, nb_p[v], nb_s[v], -(s0 + nodes[v, B]) / max(min(nodes[v, SMIN], nq), 1),
                     v, -1 - s0, 0)
    while size > 0:
        v, s, acc = vals[0, 0], vals[0, 1], vals[0, 2] != 0
        size = _pop(keys, vals, size)
        if _hopeless(nb_p[v], nb_s[v], np.inf, best_i, best_f):
            continue  # before counting anything
        s = -1 - s if s < 0 else _delta(nodes, d_ent, qd, v, s)
        ub = (s + nodes[v, B]) / max(min(nodes[v, SMIN], nq), 1)
        if _hopeless(nb_p[v], nb_s[v], ub, best_i, best_f):
            continue
        if not acc:
            if s - nodes[v, A] >= req[min(nq, nodes[v, SMAX])]:
                acc = True  # every row below matches
            elif s + nodes[v, B] < req[min(nq, nodes[v, SMIN])]:
                continue
        left = nodes[v, LEFT]
        if left >= 0:
            # Best first: the node whose bounds promise most is walked next, whatever its tree.
            right = nodes[v, RIGHT]
            size = _push(keys, vals, size, nb_p[left], nb_s[left], -ub, left, s, acc)
            size = _push(keys, vals, size, nb_p[right], nb_s[right], -ub, right, s, acc)
            continue
        a = nodes[v, RSTART]
        for i in range(nodes[v, LO], nodes[v, HI]):
            n_plus, n_minus = np.int64(meta[i, NPLUS]), np.int64(meta[i, NMINUS])
            m_end = a + n_plus
            b = m_end + n_minus
            lo, a = a, b
            p, ps = pos_p[i], pos_s[i]
            if p == np.inf:
                continue
            tie = False
            if best_i[FOUND] and not best_i[PREDICTED]:  # the static key first: no division
                if _lex_less(best_f[PRIMARY], best_f[SECONDARY], p, ps):
                    continue
                tie = p == best_f[PRIMARY] and ps == best_f[SECONDARY]
            m = min(nq, np.int64(meta[i, SIZE]))
            base = 0 if meta[i, ABS] else s
            if m <= 0 or base + n_plus < req[m] or (tie and (base + n_plus) / m < best_f[SIGMA]):
                continue
            r = perm[i]
            if not _live(live, r):
                continue
            sx = base
            if not meta[i, ABS]:
                for k in range(m_end, b):
                    sx -= qd[r_ent[k]]
            for k in range(lo, m_end):
                sx += qd[r_ent[k]]
            if sx >= req[m]:
                _offer(r, p, ps, sx, m, ctx, nq, req, best_i, best_f)


@numba.njit(cache=True, nogil=True)
def best_in_rows(lo, hi, rule, to_goal, row_seq, seq_weight, qw, nq, req, ctx, best_i, best_f):
    """Rows lo..hi-1 one by one (the index's unindexed tail), updating the best in place."""
    words, live, sizes = ctx[0], ctx[2], ctx[4]
    for r in range(lo, hi):
        if to_goal[r] < 1 or not _live(live, r):
            continue
        p, s = static_key(to_goal[r], seq_weight[row_seq[r]], rule)
        m = min(nq, sizes[r])
        if m <= 0 or _hopeless(p, s, 1.0, best_i, best_f):
            continue
        shared = _and_count(words[r], qw)
        if shared >= req[m]:
            _offer(r, p, s, shared, m, ctx, nq, req, best_i, best_f)


# -- keeping the static keys and their bounds ---------------------------------------------


@numba.njit(cache=True)
def tree_keys(nodes, first, perm, pos_p, pos_s, nb_p, nb_s, parent, pos_leaf):
    """Bounds, parents and leaf of each position for nodes first.. (whole trees, children after parents)."""
    for v in range(first, nodes.shape[0]):
        parent[v] = -1
    for v in range(nodes.shape[0] - 1, first - 1, -1):
        left, right = nodes[v, LEFT], nodes[v, RIGHT]
        if left < 0:
            bp, bs = np.inf, np.inf
            for i in range(nodes[v, LO], nodes[v, HI]):
                pos_leaf[i] = v
                if _lex_less(pos_p[i], pos_s[i], bp, bs):
                    bp, bs = pos_p[i], pos_s[i]
        else:
            parent[left] = parent[right] = v
            bp, bs = nb_p[left], nb_s[left]
            if _lex_less(nb_p[right], nb_s[right], bp, bs):
                bp, bs = nb_p[right], nb_s[right]
        nb_p[v], nb_s[v] = bp, bs


@numba.njit(cache=True)
def root_words(nodes, d_ent, roots, out):
    """Pack each root's representative (its delta from nothing: channels it adds) into out."""
    buf = out.view(np.uint8)
    for t in range(roots.shape[0]):
        v = roots[t]
        for k in range(nodes[v, DSTART], nodes[v, DMID]):
            c = np.int64(d_ent[k])
            buf[t, c >> 3] |= np.uint8(0x80 >> (c & 7))


@numba.njit(cache=True)
def rekey_positions(positions, new_p, new_s, pos_p, pos_s, nb_p, nb_s, parent, pos_leaf):
    """Set the static keys of some positions and lower the bounds above them where needed.

    A key that got worse leaves the bounds as they are: still lower bounds, only looser.
    """
    for j in range(positions.shape[0]):
        i = positions[j]
        p, s = new_p[j], new_s[j]
        pos_p[i], pos_s[i] = p, s
        v = pos_leaf[i]
        while v >= 0 and _lex_less(p, s, nb_p[v], nb_s[v]):
            nb_p[v], nb_s[v] = p, s
            v = parent[v]
