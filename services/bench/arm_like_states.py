"""Synthetic states shaped like the arm world's (Table I), for the benchmarks and the index's tests.

Real states come from the PyBullet World (section II.C); this generator only has to look
like them to the similarity index, so that the index's speed measured on it is the speed it
will have in a run. What matters to it:

- 4141 channels in the layout of :func:`slearn.shared.channels.arm_layout`: a 50x50 plan view of
  the table, seven joint groups with exactly one active channel each, a goal flag;
- a few hundred active pixels, most of them the arm's base and shoulder, which never move;
  the links are thinner blobs whose positions follow the joint values, plus the block;
- states drawn along episodes as the paper runs them (section III): a start pose picked
  uniformly in ``[0, p]`` of the way from the grasp-ready pose to the far start, the block
  placed with a spread tied to p, then random moves (each joint one of 33 step magnitudes)
  until the reset after 10 moves. So many stored states lie near each other.

With the defaults a state has about 550 active channels and a fresh state matches roughly
a fifth to a quarter of the stored states at sigma >= 0.93, like the 23% a first prototype
of this system measured on its arm's states.
``ArmLikeConfig.step`` is the knob: larger steps spread the states out and lower the number
of candidates per query; smaller ones crowd them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from slearn.shared.channels import arm_layout

GRID = 50  # the plan view is GRID x GRID pixels, channel = y * GRID + x
JOINTS = (600, 300, 200, 200, 200, 100, 40)

# Joint limits (rad) and the two poses between which the curriculum moves the start.
_LO = np.array([-2.9, -1.7, -2.9, -3.0, -2.9, -0.1, -2.9])
_HI = np.array([2.9, 1.7, 2.9, -0.1, 2.9, 3.7, 2.9])
_READY = np.array([0.0, 0.45, 0.0, -1.9, 0.0, 1.9, 0.8])  # p = 0: hand above the block
_FAR = np.array([-1.2, -0.4, 0.6, -2.6, -0.5, 1.2, -0.4])  # p = 100: Fig. 3a, first panel
_BASE_XY = (GRID / 2.0, 9.0)
_BLOCK_XY = (GRID / 2.0, 33.0)
_CHUNK = 8192


@dataclass(frozen=True)
class ArmLikeConfig:
    """Knobs of the synthetic arm world; the defaults mimic the prototype's statistics."""

    step: float = 0.08
    """Largest joint step of one move (rad); a move draws one of 33 magnitudes in [-step, step]."""
    episode_moves: int = 10
    """Moves before a reset (the paper's 10)."""
    progress: float = 30.0
    """Curriculum p in [0, 100]: how far from grasp-ready a start may be, and block spread."""
    base_radius: float = 12.3
    """Radius (px) of the base and shoulder blob, always in view."""
    link_radius: float = 2.4
    """Half-width (px) of the moving links."""
    noise: float = 0.5
    """Mean number of vision pixels flipped by sensor noise per state."""


class ArmLikeStates:
    """A seeded stream of arm-like states (sorted unique ``uint16`` channel indices).

    Two streams with different seeds are independent draws from the same distribution:
    use one to fill a library and another for fresh queries.
    """

    def __init__(self, seed: int = 0, config: ArmLikeConfig | None = None):
        self.config = config or ArmLikeConfig()
        self.layout = arm_layout()
        self.rng = np.random.default_rng(seed)
        self._moves = np.linspace(-self.config.step, self.config.step, 33)
        self._joint_offsets = np.array([self.layout.offset(f"joint{i + 1}") for i in range(7)])
        self._joint_sizes = np.array(JOINTS)
        self._goal = self.layout.offset("goal")

    def poses(self, n_episodes: int) -> tuple[np.ndarray, np.ndarray]:
        """Joint poses (n, 7) and block positions (n, 2) of whole episodes, in time order."""
        c, rng = self.config, self.rng
        p = c.progress / 100.0
        u = rng.uniform(0.0, p, (n_episodes, 1))
        jitter = rng.uniform(-1, 1, (n_episodes, 7)) * (math.pi / 4000) * p
        pose = np.clip(_READY + u * (_FAR - _READY) + jitter, _LO, _HI)
        block = np.array(_BLOCK_XY) + rng.uniform(-10, 10, (n_episodes, 2)) * p
        out = [pose]
        for _ in range(c.episode_moves):
            target = pose + self._moves[rng.integers(0, 33, (n_episodes, 7))]
            pose = np.where((target >= _LO) & (target <= _HI), target, pose)  # refused past a limit
            out.append(pose)
        poses = np.stack(out, axis=1).reshape(-1, 7)
        return poses, np.repeat(block, c.episode_moves + 1, axis=0)

    def generate(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """n states as CSR ``(indptr, indices)``: state i is ``indices[indptr[i]:indptr[i+1]]``."""
        per = self.config.episode_moves + 1
        poses, blocks = self.poses(-(-n // per))
        poses, blocks = poses[:n], blocks[:n]
        flips = self.rng.poisson(self.config.noise, n)
        flip_px = self.rng.integers(0, GRID * GRID, int(flips.sum()))
        u = (poses - _LO) / (_HI - _LO)
        bins = np.minimum((u * self._joint_sizes).astype(np.int64), self._joint_sizes - 1)
        joints = bins + self._joint_offsets
        flip_end = np.cumsum(flips)
        ptrs, parts = [np.zeros(1, np.int64)], []
        for lo in range(0, n, _CHUNK):  # chunks bound the scratch buffer, not the result
            hi = min(lo + _CHUNK, n)
            start = flip_end[lo - 1] if lo else 0
            indptr, indices = _sense(
                poses[lo:hi], blocks[lo:hi], joints[lo:hi], flip_end[lo:hi] - start,
                flip_px[start:], self.config.base_radius, self.config.link_radius, self._goal,
            )
            ptrs.append(indptr[1:] + ptrs[-1][-1] if parts else indptr[1:])
            parts.append(indices)
        return np.concatenate(ptrs), np.concatenate(parts) if parts else np.empty(0, np.uint16)

    def states(self, n: int) -> list[np.ndarray]:
        """The next n states of the stream, one array each."""
        indptr, indices = self.generate(n)
        return np.split(indices, indptr[1:-1])


@numba.njit(cache=True)
def _capsule(dense, ax, ay, bx, by, r):
    """Mark the pixels within r of the segment a-b (a link seen from above)."""
    lo_x = max(int(min(ax, bx) - r - 1), 0)
    hi_x = min(int(max(ax, bx) + r + 1), GRID - 1)
    lo_y = max(int(min(ay, by) - r - 1), 0)
    hi_y = min(int(max(ay, by) + r + 1), GRID - 1)
    dx, dy = bx - ax, by - ay
    dd = max(dx * dx + dy * dy, 1e-12)
    for y in range(lo_y, hi_y + 1):
        for x in range(lo_x, hi_x + 1):
            px, py = x + 0.5, y + 0.5
            t = min(max(((px - ax) * dx + (py - ay) * dy) / dd, 0.0), 1.0)
            ex, ey = px - ax - t * dx, py - ay - t * dy
            if ex * ex + ey * ey <= r * r:
                dense[y * GRID + x] = 1


@numba.njit(cache=True)
def _sense(poses, blocks, joints, flip_end, flip_px, base_r, link_r, goal):
    """What the camera and joint encoders report for each pose (plan-view capsules)."""
    n = poses.shape[0]
    indptr = np.zeros(n + 1, np.int64)
    indices = np.empty(n * (GRID * GRID + 8), np.uint16)
    dense = np.zeros(GRID * GRID, np.uint8)
    cx, cy = _BASE_XY
    k = 0
    for i in range(n):
        dense[:] = 0
        for y in range(GRID):
            for x in range(GRID):
                if (x + 0.5 - cx) ** 2 + (y + 0.5 - cy) ** 2 <= base_r * base_r:
                    dense[y * GRID + x] = 1
        q = poses[i]
        a1 = math.pi / 2 + q[0]
        r1 = 16.0 * (0.55 + 0.45 * math.sin(q[1]))
        ex, ey = cx + r1 * math.cos(a1), cy + r1 * math.sin(a1)
        a2 = a1 + 0.5 * q[2]
        r2 = 15.0 * (0.5 + 0.5 * math.sin(-q[3] - 0.3))
        wx, wy = ex + r2 * math.cos(a2), ey + r2 * math.sin(a2)
        a3 = a2 + 0.6 * q[4]
        r3 = 5.0 * (0.7 + 0.3 * math.sin(q[5]))
        hx, hy = wx + r3 * math.cos(a3), wy + r3 * math.sin(a3)
        _capsule(dense, cx, cy, ex, ey, link_r + 0.4)
        _capsule(dense, ex, ey, wx, wy, link_r)
        # The fingers' rotation (joint 7) shows as the hand's apparent width.
        _capsule(dense, wx, wy, hx, hy, link_r + 0.4 * abs(math.cos(q[6])))
        bx, by = int(blocks[i, 0]), int(blocks[i, 1])  # a 3x3-pixel block (5 cm at 2 cm/px)
        for y in range(max(by - 1, 0), min(by + 2, GRID)):
            for x in range(max(bx - 1, 0), min(bx + 2, GRID)):
                dense[y * GRID + x] = 1
        for f in range(flip_end[i - 1] if i > 0 else 0, flip_end[i]):
            dense[flip_px[f]] ^= 1
        for c in range(GRID * GRID):
            if dense[c]:
                indices[k] = c
                k += 1
        for j in range(7):
            indices[k] = joints[i, j]
            k += 1
        if (hx - blocks[i, 0]) ** 2 + (hy - blocks[i, 1]) ** 2 < 1.5**2:
            indices[k] = goal
            k += 1
        indptr[i + 1] = k
    return indptr, indices[:k].copy()
