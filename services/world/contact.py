"""The kinematic arm's contact model (section II.C): what the links touch, and a whole move.

The paper's contact model checks the volume of each rigid link against what it may meet
and keeps a joint from moving against the load. Here a link's volume is the convex hulls of
its PyBullet collision shapes (the same hulls the plan view draws, ``vision.py``), and what
it may meet are boxes: the table, the block and an obstruction. Kernels compiled by Numba
answer the kinematic motion's questions (``motion.KinematicMotion``) without a PyBullet call:

- :func:`pair_depth`: how deep a hull is in a box, by the separating-axis test over the box's
  three axes and the hull's facet normals: the least overlap of their projections, so
  negative when they are apart. Edge-against-edge axes are left out, so two bodies that
  only such an axis separates count as touching: the contact is conservative, by at most
  a few millimetres at edges (a test checks it against PyBullet's ``getClosestPoints``);
- :func:`walk`: a straight joint-space move, checked at sub-steps where a thin box is within
  reach and bisected to its last contact-free point; :func:`pushing`: which joints drive a
  touching link further in; :func:`move`: a whole move, in rounds of both.

A pose is free when every (hull, box) pair is at most ``max(tol, ref)`` deep, ``ref`` being
the pair's depth at the start of the move: a link may rest up to ``tol`` deep, and one that
starts deeper (an obstruction put onto the arm) may not go deeper.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from slearn.services.world import kinematics as K
from slearn.services.world.kinematics import COMMANDED, PRISMATIC, _joint_values, link_frames

MAX_POINTS = 16  # contact points per touching pair that the push test looks at


def _in_box(pose, box, m, u):
    """The map from a piece's frame ``pose`` (3, 4) to the frame of ``box`` (15,: rotation (9),
    centre (3), half extents (3)), into ``m`` (3, 3) and ``u`` (3,): ``x_box = m @ x + u``."""
    for a in range(3):
        b0, b1, b2 = box[a], box[3 + a], box[6 + a]
        for b in range(3):
            m[a, b] = b0 * pose[0, b] + b1 * pose[1, b] + b2 * pose[2, b]
        u[a] = b0 * (pose[0, 3] - box[9]) + b1 * (pose[1, 3] - box[10]) + b2 * (pose[2, 3] - box[11])


def sphere_gap(pose, sphere, box):
    """Distance from a piece's bounding sphere to ``box`` (0 when they overlap)."""
    cx = pose[0, 0] * sphere[0] + pose[0, 1] * sphere[1] + pose[0, 2] * sphere[2] + pose[0, 3] - box[9]
    cy = pose[1, 0] * sphere[0] + pose[1, 1] * sphere[1] + pose[1, 2] * sphere[2] + pose[1, 3] - box[10]
    cz = pose[2, 0] * sphere[0] + pose[2, 1] * sphere[1] + pose[2, 2] * sphere[2] + pose[2, 3] - box[11]
    gap = 0.0
    for a in range(3):
        e = abs(box[a] * cx + box[3 + a] * cy + box[6 + a] * cz) - box[12 + a]
        if e > 0:
            gap += e * e
    return max(math.sqrt(gap) - sphere[3], 0.0)


def pair_depth(pose, verts, planes, bound, box, stop, m, u):
    """How deep the hull (``verts``, ``planes`` in its frame ``pose``) is in ``box``: the least
    overlap over the separating axes tested, negative when apart. ``bound`` (7,) is the
    hull's bounding sphere (centre, radius) and half extents of its bounding box about that
    centre, which settle most pairs cheaply. Returns early, with a value at most ``stop``, as
    soon as the answer is known to be at most ``stop``; ``m`` (3, 3), ``u`` (3,) are scratch."""
    gap = sphere_gap(pose, bound, box)
    if gap > 0.0:
        return -gap
    _in_box(pose, box, m, u)
    # The bounding box about the sphere's centre: its projection on each box axis.
    depth = np.inf
    for a in range(3):
        c = m[a, 0] * bound[0] + m[a, 1] * bound[1] + m[a, 2] * bound[2] + u[a]
        r = abs(m[a, 0]) * bound[4] + abs(m[a, 1]) * bound[5] + abs(m[a, 2]) * bound[6]
        depth = min(depth, box[12 + a] - (c - r), (c + r) + box[12 + a])
    if depth <= stop:
        return depth
    m00, m01, m02 = m[0, 0], m[0, 1], m[0, 2]
    m10, m11, m12 = m[1, 0], m[1, 1], m[1, 2]
    m20, m21, m22 = m[2, 0], m[2, 1], m[2, 2]
    lo0 = lo1 = lo2 = np.inf
    hi0 = hi1 = hi2 = -np.inf
    for v in range(verts.shape[0]):
        x, y, z = verts[v, 0], verts[v, 1], verts[v, 2]
        p0 = m00 * x + m01 * y + m02 * z
        p1 = m10 * x + m11 * y + m12 * z
        p2 = m20 * x + m21 * y + m22 * z
        lo0, hi0 = min(lo0, p0), max(hi0, p0)
        lo1, hi1 = min(lo1, p1), max(hi1, p1)
        lo2, hi2 = min(lo2, p2), max(hi2, p2)
    h0, h1, h2 = box[12], box[13], box[14]
    depth = min(h0 - (lo0 + u[0]), hi0 + u[0] + h0, h1 - (lo1 + u[1]), hi1 + u[1] + h1,
                h2 - (lo2 + u[2]), hi2 + u[2] + h2)
    if depth <= stop:
        return depth
    for i in range(planes.shape[0]):
        nx, ny, nz = planes[i, 0], planes[i, 1], planes[i, 2]
        n0 = m00 * nx + m01 * ny + m02 * nz
        n1 = m10 * nx + m11 * ny + m12 * nz
        n2 = m20 * nx + m21 * ny + m22 * nz
        reach = planes[i, 3] + n0 * u[0] + n1 * u[1] + n2 * u[2] + abs(n0) * h0 + abs(n1) * h1 + abs(n2) * h2
        depth = min(depth, reach)
        if depth <= stop:
            return depth
    return depth


def _scratch(q8, n):
    """The kernels' working arrays: the joint values (n,) of pose ``q8``, room for the link
    frames (n, 3, 4) twice, and for a map into a box (3, 3), (3,)."""
    q = np.zeros(n)
    _joint_values(q8, q)
    return q, np.empty((n, 3, 4)), np.empty((n, 3, 4)), np.empty((3, 3)), np.empty(3)


def depths(q8, ints, floats, base, links, vstart, pstart, verts, planes, spheres, boxes, out):
    """Depth (P, B) of every piece in every box at pose ``q8``."""
    q, com, frame, m, u = _scratch(q8, ints.shape[0])
    link_frames(q, ints, floats, base, com, frame)
    for k in range(links.shape[0]):
        for b in range(boxes.shape[0]):
            out[k, b] = pair_depth(com[links[k]], verts[vstart[k]:vstart[k + 1]], planes[pstart[k]:pstart[k + 1]],
                                   spheres[k], boxes[b], -np.inf, m, u)


def _free(q, com, frame, ints, floats, base, links, vstart, pstart, verts, planes, spheres, boxes, thin, ref, tol,
          m, u):
    """Is the pose of joint values ``q`` free (every pair at most ``max(tol, ref)`` deep)? And
    a lower bound of the distance from the arm to the ``thin`` boxes (0 where it cannot tell)."""
    link_frames(q, ints, floats, base, com, frame)
    clear = np.inf
    for k in range(links.shape[0]):
        for b in range(boxes.shape[0]):
            stop = max(tol, ref[k, b]) + 1e-9
            depth = pair_depth(com[links[k]], verts[vstart[k]:vstart[k + 1]], planes[pstart[k]:pstart[k + 1]],
                               spheres[k], boxes[b], stop, m, u)
            if depth > stop:
                return False, 0.0
            if thin[b]:
                clear = min(clear, max(-depth, 0.0))  # a separating axis: the bodies are at least this apart
    return True, clear


def _free_at(s, start, goal, q, com, frame, ints, floats, base, links, vstart, pstart, verts, planes, spheres,
             boxes, thin, ref, tol, m, u):
    """:func:`_free` at the point ``s`` of the way from ``start`` to ``goal`` (joint values into ``q``)."""
    for k in range(8):
        q[COMMANDED[k]] = start[k] + s * (goal[k] - start[k])
    return _free(q, com, frame, ints, floats, base, links, vstart, pstart, verts, planes, spheres, boxes, thin, ref, tol,
                 m, u)


def _reach(start, goal, com, frame, floats, links, spheres, levers):
    """How far (m) any point of the arm can move on the straight line from ``start`` (whose
    link frames are ``com``, ``frame``) to ``goal``: per rotary joint, its step times the
    farthest any point it moves can get from its axis on the way: as far as now (bounding
    spheres) plus what the joints after it can add, and never beyond its ``levers``."""
    total = abs(goal[6] - start[6]) + abs(goal[7] - start[7])  # a finger moves its points 1 m per m
    for j in range(5, -1, -1):
        step = abs(goal[j] - start[j])
        if step == 0.0:
            continue
        joint = COMMANDED[j]
        f = floats[joint]
        ax = frame[joint, 0, 0] * f[0] + frame[joint, 0, 1] * f[1] + frame[joint, 0, 2] * f[2]
        ay = frame[joint, 1, 0] * f[0] + frame[joint, 1, 1] * f[1] + frame[joint, 1, 2] * f[2]
        az = frame[joint, 2, 0] * f[0] + frame[joint, 2, 1] * f[1] + frame[joint, 2, 2] * f[2]
        far = 0.0
        for k in range(links.shape[0]):
            if links[k] < joint:
                continue
            pose, sp = com[links[k]], spheres[k]
            dx = pose[0, 0] * sp[0] + pose[0, 1] * sp[1] + pose[0, 2] * sp[2] + pose[0, 3] - frame[joint, 0, 3]
            dy = pose[1, 0] * sp[0] + pose[1, 1] * sp[1] + pose[1, 2] * sp[2] + pose[1, 3] - frame[joint, 1, 3]
            dz = pose[2, 0] * sp[0] + pose[2, 1] * sp[1] + pose[2, 2] * sp[2] + pose[2, 3] - frame[joint, 2, 3]
            along = dx * ax + dy * ay + dz * az
            off = math.sqrt(max(dx * dx + dy * dy + dz * dz - along * along, 0.0))
            far = max(far, off + sp[3])
        # The joints after this one move its links by at most ``total`` so far (summed from the tip).
        total += step * min(levers[j], far + total)
    return total


def walk(start, goal, ints, floats, base, links, vstart, pstart, verts, planes, spheres, boxes, thin, ref,
         levers, tol, resolution, sweep_step):
    """Go from ``start`` toward ``goal`` (eight positions) in a straight line in joint space.

    Returns the fraction of the way to the last contact-free point (1.0: the goal), whether
    the line met something, and how many poses it checked. ``levers`` bound how far (m) a
    unit of each joint moves any point in any pose, and :func:`_reach` bounds how far any
    point can go along the line. It is checked in steps of at most the distance to the
    ``thin`` boxes (no point can reach them within that: conservative advancement) or
    ``sweep_step``, whichever is longer, so that no link passes through a thin box between two
    checks; without thin boxes in reach, at its end only."""
    q, com, frame, m, u = _scratch(start, ints.shape[0])
    if np.all(goal == start):
        return 1.0, False, 0
    link_frames(q, ints, floats, base, com, frame)
    reach = _reach(start, goal, com, frame, floats, links, spheres, levers)
    sweeping = sweep_step > 0.0 and reach > sweep_step
    clear = np.inf
    checks = 0
    if sweeping:
        _, clear = _free(q, com, frame, ints, floats, base, links, vstart, pstart, verts, planes, spheres, boxes,
                         thin, ref, np.inf, m, u)
    lo = 0.0
    while True:
        checks += 1
        hi = 1.0 if not sweeping else min(1.0, lo + max(clear, sweep_step) / reach)
        ok, clear = _free_at(hi, start, goal, q, com, frame, ints, floats, base, links, vstart, pstart, verts, planes,
                             spheres, boxes, thin, ref, tol, m, u)
        if ok:
            lo = hi
            if hi >= 1.0:
                return 1.0, False, checks
            continue
        while (hi - lo) * reach > resolution:
            checks += 1
            mid = 0.5 * (lo + hi)
            ok, _ = _free_at(mid, start, goal, q, com, frame, ints, floats, base, links, vstart, pstart, verts, planes,
                             spheres, boxes, thin, ref, tol, m, u)
            if ok:
                lo = mid
            else:
                hi = mid
        return lo, True, checks


def _contact(pose, verts, planes, box, margin, normal, points):
    """The separating axis of least overlap between a hull and a box, as the contact normal
    (world, from the box to the hull), and the points (world) of the deeper body within
    ``margin`` of its deepest; returns how many points."""
    m = np.empty((3, 3))
    u = np.empty(3)
    _in_box(pose, box, m, u)
    nv = verts.shape[0]
    xb = np.empty((nv, 3))
    for v in range(nv):
        for a in range(3):
            xb[v, a] = m[a, 0] * verts[v, 0] + m[a, 1] * verts[v, 1] + m[a, 2] * verts[v, 2] + u[a]
    best, axis, sign = np.inf, -1, 1.0
    for a in range(3):
        lo, hi = xb[:, a].min(), xb[:, a].max()
        if box[12 + a] - lo < best:
            best, axis, sign = box[12 + a] - lo, a, 1.0
        if hi + box[12 + a] < best:
            best, axis, sign = hi + box[12 + a], a, -1.0
    nb = np.empty(3)
    for i in range(planes.shape[0]):
        reach = planes[i, 3]
        for a in range(3):
            n = m[a, 0] * planes[i, 0] + m[a, 1] * planes[i, 1] + m[a, 2] * planes[i, 2]
            reach += n * u[a] + abs(n) * box[12 + a]
        if reach < best:
            best, axis, sign = reach, 3 + i, -1.0
    count = 0
    if axis < 3:
        # The hull is pushed out along +-box axis: its points deepest along it touch.
        for a in range(3):
            normal[a] = sign * box[3 * a + axis]
        key = np.empty(nv)
        for v in range(nv):
            key[v] = -sign * xb[v, axis]
        deepest = key.max()
        for v in range(nv):
            if key[v] >= deepest - margin and count < MAX_POINTS:
                for a in range(3):
                    points[count, a] = (box[9 + a] + box[3 * a] * xb[v, 0] + box[3 * a + 1] * xb[v, 1]
                                        + box[3 * a + 2] * xb[v, 2])
                count += 1
    else:
        # A box corner is in the hull, under one of its facets: the box's corners deepest
        # along that facet's normal touch; the hull is pushed back against the normal.
        i = axis - 3
        for a in range(3):
            nb[a] = m[a, 0] * planes[i, 0] + m[a, 1] * planes[i, 1] + m[a, 2] * planes[i, 2]
        for a in range(3):
            normal[a] = -(box[3 * a] * nb[0] + box[3 * a + 1] * nb[1] + box[3 * a + 2] * nb[2])
        corners = np.empty((8, 3))
        key = np.empty(8)
        for c in range(8):
            for a in range(3):
                corners[c, a] = box[12 + a] * (1.0 if (c >> a) & 1 else -1.0)
            key[c] = corners[c, 0] * nb[0] + corners[c, 1] * nb[1] + corners[c, 2] * nb[2]
        deepest = key.min()
        for c in range(8):
            if key[c] <= deepest + margin:
                for a in range(3):
                    points[count, a] = (box[9 + a] + box[3 * a] * corners[c, 0] + box[3 * a + 1] * corners[c, 1]
                                        + box[3 * a + 2] * corners[c, 2])
                count += 1
    return count


def pushing(q8, direction, active, ints, floats, base, links, vstart, pstart, verts, planes, spheres, boxes,
            touch, margin, rate, out):
    """Which of the eight ``active`` joints, each moving along ``direction``, drive a link
    into a box it touches (deeper than ``touch``) at pose ``q8``: the contact normal against
    the velocity that the joint gives a contact point, by more than ``rate`` m per unit."""
    q, com, frame, m, u = _scratch(q8, ints.shape[0])
    link_frames(q, ints, floats, base, com, frame)
    normal = np.empty(3)
    points = np.empty((MAX_POINTS, 3))
    for k in range(links.shape[0]):
        link = links[k]
        pv, pp = verts[vstart[k]:vstart[k + 1]], planes[pstart[k]:pstart[k + 1]]
        for b in range(boxes.shape[0]):
            if pair_depth(com[link], pv, pp, spheres[k], boxes[b], touch, m, u) <= touch:
                continue
            count = _contact(com[link], pv, pp, boxes[b], margin, normal, points)
            for j in range(8):
                joint = COMMANDED[j]
                if not active[j] or direction[j] == 0.0:
                    continue
                f = floats[joint]
                axis = np.empty(3)
                for a in range(3):
                    axis[a] = frame[joint, a, 0] * f[0] + frame[joint, a, 1] * f[1] + frame[joint, a, 2] * f[2]
                if ints[joint, 1] == PRISMATIC:
                    if link != joint:
                        continue
                elif link < joint:  # a rotary joint moves its own link and every one after it
                    continue
                for c in range(count):
                    if ints[joint, 1] == PRISMATIC:
                        vx, vy, vz = axis[0], axis[1], axis[2]
                    else:
                        rx = points[c, 0] - frame[joint, 0, 3]
                        ry = points[c, 1] - frame[joint, 1, 3]
                        rz = points[c, 2] - frame[joint, 2, 3]
                        vx = axis[1] * rz - axis[2] * ry
                        vy = axis[2] * rx - axis[0] * rz
                        vz = axis[0] * ry - axis[1] * rx
                    if direction[j] * (normal[0] * vx + normal[1] * vy + normal[2] * vz) < -rate:
                        out[j] = True
                        break


def move(start, target, ints, floats, base, links, vstart, pstart, verts, planes, spheres, boxes, thin, ref,
         levers, tol, resolution, sweep_step, rate, max_rounds, com, frame, out_q, out_blocked, out_ref):
    """One move of the kinematic arm from ``start`` toward ``target`` (eight positions each).

    Rounds of :func:`walk`: all moving joints go in a straight line to the first contact;
    there the joints that :func:`pushing` finds driving a link in stop, the others go on, and
    so on; when the others are done, stopped joints that the arm moved since try again. Writes
    the pose reached (``out_q``), the joints stopped there (``out_blocked``), the link frames
    there (``com``, ``frame``) and the depths that are the next move's references
    (``out_ref``); returns how many poses it checked."""
    direction = np.sign(target - start)
    active = direction != 0.0
    blocked = np.zeros(8, dtype=np.bool_)
    moved = np.zeros(8, dtype=np.bool_)  # stopped joints that the arm has moved since
    stop = np.zeros(8, dtype=np.bool_)
    q = start.copy()
    goal = np.empty(8)
    touch = tol - 2 * resolution
    walks = 0
    for _ in range(max_rounds):
        if not active.any():
            retry = blocked & moved
            if not retry.any():
                break
            # The others moved on since these stopped: what held them may be gone.
            active = retry
            blocked &= ~retry
            moved &= ~retry
        for k in range(8):
            goal[k] = target[k] if active[k] else q[k]
        s, hit, checks = walk(q, goal, ints, floats, base, links, vstart, pstart, verts, planes, spheres, boxes, thin,
                              ref, levers, tol, resolution, sweep_step)
        walks += checks
        if s > 0.0:
            for k in range(8):
                q[k] = goal[k] if s >= 1.0 else q[k] + s * (goal[k] - q[k])
            moved |= blocked
        if not hit:
            active[:] = False
            continue
        stop[:] = False
        pushing(q, direction, active, ints, floats, base, links, vstart, pstart, verts, planes, spheres, boxes,
                touch, 2 * resolution, rate, stop)
        if not stop.any():
            # Jammed: together the joints drive a link in, no one of them alone does. The
            # rotary joints stop there. A finger is held only where its own closing drives
            # into what it touches (found above), never by a jam: it moves nothing but
            # itself. Held by a jam, it would read as held open by the block: an arm pressed
            # on the table, or fingertips closing along it, would report a grasp.
            for k in range(8):
                stop[k] = active[k] and ints[COMMANDED[k], 1] != PRISMATIC
            if not stop.any():
                active[:] = False  # only the fingers move and they cannot go on: they stay, not held
                continue
        blocked |= stop
        active &= ~stop
    out_q[:] = q
    out_blocked[:] = blocked
    full, _, _, m, u = _scratch(q, ints.shape[0])
    link_frames(full, ints, floats, base, com, frame)
    for k in range(links.shape[0]):
        for b in range(boxes.shape[0]):
            # Known only up to ``tol`` where it is no deeper: all the next move compares.
            out_ref[k, b] = pair_depth(com[links[k]], verts[vstart[k]:vstart[k + 1]], planes[pstart[k]:pstart[k + 1]],
                                       spheres[k], boxes[b], tol, m, u)
    return walks


@functools.lru_cache(maxsize=1)
def kernels():
    """The kernels compiled (on first use; cached on disk beside this file), with the
    kinematics' ones they call."""
    import numba

    g = globals()
    compiled = K.kernels()
    g["link_frames"], g["_joint_values"] = compiled["link_frames"], compiled["_joint_values"]
    for name in ("_in_box", "sphere_gap", "pair_depth", "_scratch", "depths", "_free", "_free_at", "_reach", "walk",
                 "_contact", "pushing", "move"):  # callees first
        g[name] = numba.njit(cache=True, nogil=True)(g[name])
    return {**compiled, **{name: g[name] for name in ("pair_depth", "depths", "walk", "pushing", "move")}}
