"""Kinematics of the arm (section II.C): where the links are for given joint positions.

In the paper's simulation "each link of the robot was treated as a rigid body, and its
position relative to the other links was described completely by the kinematic constraints
and position of each joint". These kernels (compiled by Numba) compute that chain from the
joint frames PyBullet reports, without a PyBullet call:

- :func:`link_frames`: forward kinematics (a test checks it against ``getLinkStates``);
- :func:`ik`: the joints that put the hand at a point, pointing down (damped least squares).

The contact model that uses them is ``contact.py``.
"""
from __future__ import annotations

import functools
import math

import numpy as np

REVOLUTE, PRISMATIC = 0, 1  # PyBullet's joint types; any other is fixed
COMMANDED = np.array([0, 1, 3, 4, 5, 6, 9, 10])  # the joints of the eight kinematic positions
LOCKED = 2


def chain_arrays(client, body: int):
    """The joint frames of ``body`` as the kernels read them.

    ``ints`` (L, 2): parent link, joint type; ``floats`` (L, 27): joint axis (3), joint origin
    in the parent's centre-of-mass frame (3), its rotation (9), the link's centre-of-mass
    offset from its joint frame (3) and rotation (9). ``base`` (3, 4): the base's centre-of-mass
    frame. (PyBullet's ``getJointInfo`` gives the parent frame's orientation inverted.)"""
    from slearn.services.world.vision import quat_matrix

    n = client.getNumJoints(body)
    ints = np.zeros((n, 2), dtype=np.int64)
    floats = np.zeros((n, 27))
    for i in range(n):
        info = client.getJointInfo(body, i)
        dyn = client.getDynamicsInfo(body, i)
        ints[i] = info[16], info[2]
        floats[i, 0:3] = info[13]
        floats[i, 3:6] = info[14]
        floats[i, 6:15] = quat_matrix(info[15]).T.ravel()
        floats[i, 15:18] = dyn[3]
        floats[i, 18:27] = quat_matrix(dyn[4]).ravel()
    pos, orn = client.getBasePositionAndOrientation(body)
    base = np.c_[quat_matrix(orn), pos]
    return ints, floats, base


def link_frames(q, ints, floats, base, com, frame):
    """Centre-of-mass frames ``com`` (L, 3, 4) and joint (URDF link) frames ``frame`` (L, 3, 4)
    of every link for joint values ``q`` (L,), parents before children."""
    jr = np.empty((3, 3))
    jt = np.empty(3)
    for i in range(ints.shape[0]):
        parent = ints[i, 0]
        f = floats[i]
        # joint frame = parent's centre-of-mass frame . joint origin
        for a in range(3):
            if parent < 0:
                p0, p1, p2, p3 = base[a, 0], base[a, 1], base[a, 2], base[a, 3]
            else:
                p0, p1, p2, p3 = com[parent, a, 0], com[parent, a, 1], com[parent, a, 2], com[parent, a, 3]
            for b in range(3):
                jr[a, b] = p0 * f[6 + b] + p1 * f[9 + b] + p2 * f[12 + b]
            jt[a] = p0 * f[3] + p1 * f[4] + p2 * f[5] + p3
        ax, ay, az = f[0], f[1], f[2]
        if ints[i, 1] == REVOLUTE:
            c, s = math.cos(q[i]), math.sin(q[i])
            t = 1.0 - c
            m00, m01, m02 = c + ax * ax * t, ax * ay * t - az * s, ax * az * t + ay * s
            m10, m11, m12 = ay * ax * t + az * s, c + ay * ay * t, ay * az * t - ax * s
            m20, m21, m22 = az * ax * t - ay * s, az * ay * t + ax * s, c + az * az * t
            for a in range(3):
                r0, r1, r2 = jr[a, 0], jr[a, 1], jr[a, 2]
                frame[i, a, 0] = r0 * m00 + r1 * m10 + r2 * m20
                frame[i, a, 1] = r0 * m01 + r1 * m11 + r2 * m21
                frame[i, a, 2] = r0 * m02 + r1 * m12 + r2 * m22
                frame[i, a, 3] = jt[a]
        else:
            d = q[i] if ints[i, 1] == PRISMATIC else 0.0
            for a in range(3):
                for b in range(3):
                    frame[i, a, b] = jr[a, b]
                frame[i, a, 3] = jt[a] + (jr[a, 0] * ax + jr[a, 1] * ay + jr[a, 2] * az) * d
        for a in range(3):
            r0, r1, r2 = frame[i, a, 0], frame[i, a, 1], frame[i, a, 2]
            for b in range(3):
                com[i, a, b] = r0 * f[18 + b] + r1 * f[21 + b] + r2 * f[24 + b]
            com[i, a, 3] = r0 * f[15] + r1 * f[16] + r2 * f[17] + frame[i, a, 3]


def _joint_values(q8, out):
    for k in range(8):
        out[COMMANDED[k]] = q8[k]
    out[LOCKED] = 0.0


def frames_at(q8, ints, floats, base, com, frame):
    """:func:`link_frames` at the eight kinematic positions ``q8``."""
    q = np.zeros(ints.shape[0])
    _joint_values(q8, q)
    link_frames(q, ints, floats, base, com, frame)


def _solve(a, b):
    """``a`` (n, n) x = ``b`` (n,) by Gaussian elimination with partial pivoting (in place)."""
    n = b.shape[0]
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        for k in range(n):
            a[c, k], a[p, k] = a[p, k], a[c, k]
        b[c], b[p] = b[p], b[c]
        for r in range(c + 1, n):
            f = a[r, c] / a[c, c]
            for k in range(c, n):
                a[r, k] -= f * a[c, k]
            b[r] -= f * b[c]
    for c in range(n - 1, -1, -1):
        for k in range(c + 1, n):
            b[c] -= a[c, k] * b[k]
        b[c] /= a[c, c]
    return b


def ik(target, q7, lower, upper, tcp, iters, ints, floats, base):
    """The six rotary joints (the gripper kept) from ``q7`` that put link ``tcp``'s frame at
    ``target`` (3,) with the hand pointing straight down (frame z along -z, x along +x):
    damped least squares, steps clipped to the joint limits ``lower``, ``upper`` (6,)."""
    n = ints.shape[0]
    q = q7.copy()
    full = np.zeros(n)
    com = np.empty((n, 3, 4))
    frame = np.empty((n, 3, 4))
    down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # Euler (pi, 0, 0)
    err = np.empty(6)
    jac = np.empty((6, 6))
    for _ in range(iters):
        _joint_values(np.array([q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[6]]), full)
        link_frames(full, ints, floats, base, com, frame)
        for a in range(3):
            err[a] = target[a] - frame[tcp, a, 3]
            err[3 + a] = 0.0
        for k in range(3):  # half the sum of cross products of the frame's axes with those wanted
            r0, r1, r2 = frame[tcp, 0, k], frame[tcp, 1, k], frame[tcp, 2, k]
            d0, d1, d2 = down[0, k], down[1, k], down[2, k]
            err[3] += 0.5 * (r1 * d2 - r2 * d1)
            err[4] += 0.5 * (r2 * d0 - r0 * d2)
            err[5] += 0.5 * (r0 * d1 - r1 * d0)
        if (math.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2) < 1e-5
                and math.sqrt(err[3] ** 2 + err[4] ** 2 + err[5] ** 2) < 1e-5):
            break
        for c in range(6):
            joint = COMMANDED[c]
            f = floats[joint]
            ax = frame[joint, 0, 0] * f[0] + frame[joint, 0, 1] * f[1] + frame[joint, 0, 2] * f[2]
            ay = frame[joint, 1, 0] * f[0] + frame[joint, 1, 1] * f[1] + frame[joint, 1, 2] * f[2]
            az = frame[joint, 2, 0] * f[0] + frame[joint, 2, 1] * f[1] + frame[joint, 2, 2] * f[2]
            rx = frame[tcp, 0, 3] - frame[joint, 0, 3]
            ry = frame[tcp, 1, 3] - frame[joint, 1, 3]
            rz = frame[tcp, 2, 3] - frame[joint, 2, 3]
            jac[0, c], jac[1, c], jac[2, c] = ay * rz - az * ry, az * rx - ax * rz, ax * ry - ay * rx
            jac[3, c], jac[4, c], jac[5, c] = ax, ay, az
        gram = np.empty((6, 6))
        for r in range(6):
            for c in range(6):
                acc = 1e-4 if r == c else 0.0
                for k in range(6):
                    acc += jac[r, k] * jac[c, k]
                gram[r, c] = acc
        y = _solve(gram, err.copy())
        for c in range(6):
            step = 0.0
            for r in range(6):
                step += jac[r, c] * y[r]
            q[c] = min(max(q[c] + step, lower[c]), upper[c])
    return q


@functools.lru_cache(maxsize=1)
def kernels():
    """The kernels compiled (on first use; cached on disk beside this file)."""
    import numba

    g = globals()
    for name in ("link_frames", "_joint_values", "frames_at", "_solve", "ik"):  # callees first
        g[name] = numba.njit(cache=True, nogil=True)(g[name])
    return {name: g[name] for name in ("link_frames", "_joint_values", "frames_at", "ik")}
