"""The plan view's fast rasteriser (compiled by Numba): :meth:`vision.PlanView.rasterise`'s
result, by less work per pixel.

``vision.py`` holds the readable version: every piece's facet planes clipped along the
vertical line through every pixel centre under it, and a z-buffer. This one finds which
pixels a piece covers from its silhouette, seen from above, and runs the plane test only at
the few pixel centres within ``DELTA`` of a silhouette's edge and where pieces of different
labels cover a pixel at overlapping heights; a test checks that the two agree pixel for pixel.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from slearn.services.world.vision import EPS_NZ

DELTA = 1e-3  # pixels: a pixel centre nearer than this to a silhouette's edge gets the plane test
Z_MARGIN = 1e-9  # m: a body wins a pixel outright only when it is this much above every other


def _silhouette(px, py, keep, m, hull):
    """Convex hull (counter-clockwise) of the points (``px``, ``py``) indexed by ``keep[:m]``:
    its vertices' indices into ``hull``; returns how many. The monotone chain, over the
    points sorted by x, then y (in place, by insertion: there are few)."""
    for j in range(1, m):
        i = keep[j]
        while j > 0 and (px[keep[j - 1]] > px[i] or (px[keep[j - 1]] == px[i] and py[keep[j - 1]] > py[i])):
            keep[j] = keep[j - 1]
            j -= 1
        keep[j] = i
    count = 0
    for j in range(m):  # lower chain
        i = keep[j]
        while count >= 2 and ((px[hull[count - 1]] - px[hull[count - 2]]) * (py[i] - py[hull[count - 2]])
                              - (py[hull[count - 1]] - py[hull[count - 2]]) * (px[i] - px[hull[count - 2]])) <= 0:
            count -= 1
        hull[count] = i
        count += 1
    lower = count + 1
    for j in range(m - 2, -1, -1):  # upper chain
        i = keep[j]
        while count >= lower and ((px[hull[count - 1]] - px[hull[count - 2]]) * (py[i] - py[hull[count - 2]])
                                  - (py[hull[count - 1]] - py[hull[count - 2]]) * (px[i] - px[hull[count - 2]])) <= 0:
            count -= 1
        hull[count] = i
        count += 1
    return max(count - 1, 0)  # the last point is the first again


def _line_hit(wp, x, y):
    """The plane test of :meth:`PlanView.rasterise` at one pixel centre: does the vertical line
    through (x, y) meet the body of world planes ``wp``, and the body's top there."""
    z_top, z_bot = np.inf, -np.inf
    for i in range(wp.shape[0]):
        rest = wp[i, 3] - wp[i, 0] * x - wp[i, 1] * y
        nz = wp[i, 2]
        if nz > EPS_NZ:
            z_top = min(z_top, rest / nz)
        elif nz < -EPS_NZ:
            z_bot = max(z_bot, rest / nz)
        elif rest < -1e-9:
            return False, z_top
        if z_bot > z_top:
            return False, z_top
    return True, z_top


def _raster(planes, pstart, verts, vstart, labels, edges, estart, rots, pos, pixel_x, pixel_y, frame, out):
    """The fast version of :meth:`PlanView.rasterise` (compiled by Numba), with the same result.

    Which pixels a piece covers follows from its silhouette, the 2-D convex hull of its
    vertices seen from above (only the ends of edges between a facet that faces up and one
    that does not can be on it): a pixel centre inside it by more than ``DELTA`` pixels is
    covered, one outside it by more is not, and the few in between get the plane test. Which
    covering piece is on top matters only between labels: a pixel whose covering pieces of
    one label all lie (by their vertices' heights) above those of any other label gets that
    label outright; the others get the per-pixel z-buffer of the plane test, pieces in order.
    """
    n = out.shape[0]
    n_pieces = labels.shape[0]
    words = (n_pieces + 63) // 64
    ox, oy, ux, uy, rx, ry, size = frame[0], frame[1], frame[2], frame[3], frame[4], frame[5], frame[6]
    scale = n / size
    cover = np.zeros((n, n, words), dtype=np.uint64)
    z_lo = np.empty(n_pieces)
    z_hi = np.empty(n_pieces)
    world = np.empty((planes.shape[0], 4))
    have_world = np.zeros(n_pieces, dtype=np.bool_)
    most = 0
    for k in range(n_pieces):
        most = max(most, vstart[k + 1] - vstart[k])
    px = np.empty(most)
    py = np.empty(most)
    hull = np.empty(2 * most + 1, dtype=np.int64)
    keep = np.empty(most, dtype=np.int64)
    rim = np.zeros(most, dtype=np.bool_)
    facing = np.empty(planes.shape[0], dtype=np.int64)
    sides = np.empty((2 * most + 1, 3))
    for k in range(n_pieces):
        r = rots[k]
        t = pos[k]
        nv = vstart[k + 1] - vstart[k]
        lo_z, hi_z = np.inf, -np.inf
        for v in range(nv):
            a = verts[vstart[k] + v]
            wx = r[0, 0] * a[0] + r[0, 1] * a[1] + r[0, 2] * a[2] + t[0] - ox
            wy = r[1, 0] * a[0] + r[1, 1] * a[1] + r[1, 2] * a[2] + t[1] - oy
            wz = r[2, 0] * a[0] + r[2, 1] * a[1] + r[2, 2] * a[2] + t[2]
            px[v] = (wx * rx + wy * ry + size / 2) * scale - 0.5  # column, in pixels
            py[v] = (size / 2 - (wx * ux + wy * uy)) * scale - 0.5  # row, in pixels
            lo_z, hi_z = min(lo_z, wz), max(hi_z, wz)
        z_lo[k], z_hi[k] = lo_z, hi_z
        r0 = max(int(np.ceil(py[:nv].min() - DELTA)), 0)
        r1 = min(int(np.floor(py[:nv].max() + DELTA)), n - 1)
        c0 = max(int(np.ceil(px[:nv].min() - DELTA)), 0)
        c1 = min(int(np.floor(px[:nv].max() + DELTA)), n - 1)
        if r0 > r1 or c0 > c1:
            continue  # outside the window
        for i in range(pstart[k], pstart[k + 1]):
            nz = r[2, 0] * planes[i, 0] + r[2, 1] * planes[i, 1] + r[2, 2] * planes[i, 2]
            facing[i] = 1 if nz > 1e-12 else (-1 if nz < -1e-12 else 0)
        for e in range(estart[k], estart[k + 1]):
            fa, fb = facing[pstart[k] + edges[e, 2]], facing[pstart[k] + edges[e, 3]]
            if fa != fb or fa == 0:
                rim[edges[e, 0]] = True
                rim[edges[e, 1]] = True
        m = 0
        for v in range(nv):
            if rim[v]:
                keep[m] = v
                m += 1
                rim[v] = False
        count = _silhouette(px, py, keep, m, hull)
        area = 0.0
        for e in range(count):
            i, j = hull[e], hull[(e + 1) % count]
            area += px[i] * py[j] - px[j] * py[i]
            dx, dy = px[j] - px[i], py[j] - py[i]
            norm = np.sqrt(dx * dx + dy * dy)
            if norm > 0:  # the inward unit normal (counter-clockwise) and its offset
                sides[e, 0], sides[e, 1] = -dy / norm, dx / norm
                sides[e, 2] = sides[e, 0] * px[i] + sides[e, 1] * py[i]
            else:
                sides[e, 0] = sides[e, 1] = sides[e, 2] = 0.0
        flat = count < 3 or area < 1e-9  # seen edge-on: every pixel near it gets the plane test
        word, bit = k // 64, np.uint64(1) << np.uint64(k % 64)
        for row in range(r0, r1 + 1):
            a_in, b_in, a_out, b_out = -np.inf, np.inf, -np.inf, np.inf
            if flat:
                a_in, b_in = np.inf, -np.inf
            else:
                for e in range(count):
                    nc = sides[e, 0]
                    rest = sides[e, 2] - sides[e, 1] * row  # inside: nc * col >= rest
                    if nc > 0:
                        a_in = max(a_in, (rest + DELTA) / nc)
                        a_out = max(a_out, (rest - DELTA) / nc)
                    elif nc < 0:
                        b_in = min(b_in, (rest + DELTA) / nc)
                        b_out = min(b_out, (rest - DELTA) / nc)
                    else:
                        if rest + DELTA > 0:
                            a_in, b_in = np.inf, -np.inf
                        if rest - DELTA > 0:
                            a_out, b_out = np.inf, -np.inf
            lo_out = max(c0, int(np.ceil(a_out))) if a_out > -np.inf else c0
            hi_out = min(c1, int(np.floor(b_out))) if b_out < np.inf else c1
            lo_in = int(np.ceil(a_in)) if a_in > -np.inf else c0
            hi_in = int(np.floor(b_in)) if b_in < np.inf else c1
            for col in range(lo_out, hi_out + 1):
                if lo_in <= col <= hi_in:
                    cover[row, col, word] |= bit
                    continue
                if not have_world[k]:
                    _world_planes(planes, pstart, k, r, t, world)
                    have_world[k] = True
                hit, _ = _line_hit(world[pstart[k]:pstart[k + 1]], pixel_x[row, col], pixel_y[row, col])
                if hit:
                    cover[row, col, word] |= bit
    n_labels = labels.max() + 1
    lab_lo = np.empty(n_labels)
    lab_hi = np.empty(n_labels)
    for row in range(n):
        for col in range(n):
            if words == 1:
                w = cover[row, col, 0]
                if w == 0:
                    out[row, col] = 0
                    continue
                if w & (w - np.uint64(1)) == 0:  # one piece covers it
                    k = 0
                    while w > np.uint64(1):
                        w >>= np.uint64(1)
                        k += 1
                    out[row, col] = labels[k]
                    continue
            lab_lo[:] = -np.inf
            lab_hi[:] = -np.inf
            first = -1
            mixed = False
            for k in range(n_pieces):
                if cover[row, col, k // 64] & (np.uint64(1) << np.uint64(k % 64)):
                    lab = labels[k]
                    lab_lo[lab] = max(lab_lo[lab], z_lo[k])
                    lab_hi[lab] = max(lab_hi[lab], z_hi[k])
                    if first < 0:
                        first = lab
                    elif lab != first:
                        mixed = True
            if first < 0:
                out[row, col] = 0
                continue
            if not mixed:
                out[row, col] = first
                continue
            winner = -1
            for lab in range(n_labels):
                if lab_lo[lab] == -np.inf:
                    continue
                above = True
                for other in range(n_labels):
                    if other != lab and lab_hi[other] > -np.inf and lab_lo[lab] <= lab_hi[other] + Z_MARGIN:
                        above = False
                if above:
                    winner = lab
            if winner >= 0:
                out[row, col] = winner
                continue
            top = -np.inf
            for k in range(n_pieces):
                if cover[row, col, k // 64] & (np.uint64(1) << np.uint64(k % 64)):
                    if not have_world[k]:
                        _world_planes(planes, pstart, k, rots[k], pos[k], world)
                        have_world[k] = True
                    hit, z_top = _line_hit(world[pstart[k]:pstart[k + 1]], pixel_x[row, col], pixel_y[row, col])
                    if hit and z_top > top:
                        top = z_top
                        out[row, col] = labels[k]


def _world_planes(planes, pstart, k, r, t, world):
    """Piece ``k``'s facet planes moved by rotation ``r`` and translation ``t``, into ``world``."""
    for i in range(pstart[k], pstart[k + 1]):
        p = planes[i]
        for a in range(3):
            world[i, a] = r[a, 0] * p[0] + r[a, 1] * p[1] + r[a, 2] * p[2]
        world[i, 3] = p[3] + world[i, 0] * t[0] + world[i, 1] * t[1] + world[i, 2] * t[2]


def _sticks(seg, radius, out, label, keep):
    """Mark ``label`` at every pixel whose centre lies within ``radius`` pixels of a segment of
    ``seg`` (S, 4: row and column of both ends), except where ``out`` holds ``keep``."""
    n_rows, n_cols = out.shape
    for s in range(seg.shape[0]):
        r0, c0, r1, c1 = seg[s, 0], seg[s, 1], seg[s, 2], seg[s, 3]
        dr, dc = r1 - r0, c1 - c0
        length2 = max(dr * dr + dc * dc, 1e-12)
        lo_r, hi_r = max(int(math.floor(min(r0, r1) - radius)), 0), min(int(math.ceil(max(r0, r1) + radius)), n_rows - 1)
        lo_c, hi_c = max(int(math.floor(min(c0, c1) - radius)), 0), min(int(math.ceil(max(c0, c1) + radius)), n_cols - 1)
        for row in range(lo_r, hi_r + 1):
            for col in range(lo_c, hi_c + 1):
                t = min(max(((row - r0) * dr + (col - c0) * dc) / length2, 0.0), 1.0)
                er, ec = row - r0 - t * dr, col - c0 - t * dc
                if er * er + ec * ec <= radius * radius and out[row, col] != keep:
                    out[row, col] = label


@functools.lru_cache(maxsize=1)
def draw_sticks():
    """:func:`_sticks` compiled (on first use; cached on disk beside this file)."""
    import numba

    return numba.njit(cache=True, nogil=True)(_sticks)


@functools.lru_cache(maxsize=1)
def kernel():
    """:func:`_raster` compiled (on first use; cached on disk beside this file)."""
    import numba

    g = globals()
    for name in ("_silhouette", "_line_hit", "_world_planes", "_raster"):  # callees first
        g[name] = numba.njit(cache=True, nogil=True)(g[name])
    return g["_raster"]
