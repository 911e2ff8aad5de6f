"""A fast test World with no physics: a planar two-link arm with a gripper over a table.

The same task as the paper's arm in miniature, behind the same World interface: reach a
block and close the gripper on it. Its sensors are quantized binary channels like Table I
(a coarse plan view of the table, one-of-n joint channels, a goal flag); its commands are
one of ``n_magnitudes`` position steps per actuator (two joints and the gripper); starts
follow the curriculum progress p (section II.C.2): p = 0 puts the open hand on the block,
p = 100 at the far end of the start path, the start drawn uniformly from [0, p], block
x, y variation up to ``block_variation`` and joint jitter up to pi/4000 rad, both x p/100.

The goal flag is the paper's: the gripper tries to close (a closing step that would take
the fingers past the block's width) while the block holds its fingers apart. A move costs
microseconds, so the learning tests and quick experiments run thousands of moves a second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slearn.shared.channels import ChannelLayout
from slearn.shared.world import DEFAULT_MAX_MOVES, World


@dataclass
class PlanarConfig:
    """The planar world's knobs; the defaults keep it small and quick to learn."""

    grid: int = 20
    """The plan view is grid x grid pixels over the unit-square table."""
    joint_bins: tuple[int, int] = (60, 40)
    gripper_bins: int = 10
    n_magnitudes: int = 9
    """Step magnitudes per actuator, symmetric, the middle one 0."""
    joint_step: float = 0.06
    """Radians per magnitude unit: the largest step is (n_magnitudes // 2) * joint_step."""
    gripper_step: float = 0.25
    """Aperture per magnitude unit (the aperture runs from 0, closed, to 1, open)."""
    links: tuple[float, float] = (0.45, 0.40)
    base: tuple[float, float] = (0.5, 0.05)
    block: tuple[float, float] = (0.5, 0.6)
    block_half: float = 0.04
    block_width: float = 0.4
    """Aperture at which the block holds the fingers apart."""
    grasp_tolerance: float = 0.06
    """How near the hand must be to the block's centre to hold it."""
    far_offset: tuple[float, float] = (1.0, -1.3)
    """Joint offsets of the p = 100 start from the grasp-ready pose."""
    block_variation: float = 0.2
    """Largest block x, y displacement at p = 100 (the paper's 20 cm on a 1 m table)."""
    joint_jitter: float = math.pi / 4000
    command_noise: float = 0.1
    """Std of the noise on each executed step, in magnitude units."""
    max_moves: int = DEFAULT_MAX_MOVES


class PlanarArmWorld(World):
    """The fast test World (Gymnasium API), a stand-in for the arm in learning tests."""

    name = "planar"

    def __init__(self, config: PlanarConfig | None = None, seed: int | None = None):
        self.config = c = config or PlanarConfig()
        self.layout = ChannelLayout(
            [("vision", c.grid * c.grid), ("joint1", c.joint_bins[0]), ("joint2", c.joint_bins[1]),
             ("gripper", c.gripper_bins), ("goal", 1)]
        )
        self.n_actuators = 3
        self.n_magnitudes = c.n_magnitudes
        self.max_moves = c.max_moves
        self.limits = np.array([[0.0, math.pi], [-2.6, 2.6], [0.0, 1.0]])
        units = np.arange(c.n_magnitudes) - c.n_magnitudes // 2
        self.magnitudes = np.outer([c.joint_step, c.joint_step, c.gripper_step], units)
        self._declare_spaces()
        self._rng = np.random.default_rng(seed)
        self.ready = self._ik(np.array(c.block))
        self.q = np.array([*self.ready, 1.0])
        self.block = np.array(c.block, dtype=float)
        self.goal = False
        self.moves = 0

    def _ik(self, target: np.ndarray) -> np.ndarray:
        """Joint angles that put the hand on ``target`` (elbow on the left)."""
        l1, l2 = self.config.links
        d = target - np.array(self.config.base)
        r2 = float(d @ d)
        c2 = np.clip((r2 - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1.0, 1.0)
        q2 = -math.acos(c2)
        q1 = math.atan2(d[1], d[0]) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
        return np.array([q1, q2])

    def hand(self, q: np.ndarray | None = None) -> np.ndarray:
        q = self.q if q is None else q
        l1, l2 = self.config.links
        elbow = np.array(self.config.base) + l1 * np.array([math.cos(q[0]), math.sin(q[0])])
        return elbow + l2 * np.array([math.cos(q[0] + q[1]), math.sin(q[0] + q[1])])

    # -- Gymnasium API ------------------------------------------------------------------

    def reset(self, *, seed=None, options=None):
        p, frac = self.draw_start(seed, options)
        c = self.config
        scale = p / 100.0
        joints = self.ready + frac * np.array(c.far_offset)
        joints += self._rng.uniform(-1, 1, 2) * c.joint_jitter * scale
        self.q = np.array([*np.clip(joints, self.limits[:2, 0], self.limits[:2, 1]), 1.0])
        self.block = np.array(c.block) + self._rng.uniform(-1, 1, 2) * c.block_variation * scale
        self.goal = False
        self.moves = 0
        return self._observe(), {"goal": False, "progress": p, "start_fraction": frac}

    def step(self, action):
        cmd = self.validate_command(action)
        c = self.config
        units = (cmd - self.n_magnitudes // 2).astype(float)
        units += self._rng.normal(0.0, c.command_noise, 3) * (units != 0)
        steps = units * self.magnitudes[:, -1] / (self.n_magnitudes // 2)
        target = self.q + steps
        clipped = np.clip(target, self.limits[:, 0], self.limits[:, 1])
        limited = np.flatnonzero(clipped != target).tolist()
        self.q[:2] = clipped[:2]
        at_block = np.linalg.norm(self.hand() - self.block) <= c.grasp_tolerance
        closing = steps[2] < 0
        if at_block and self.q[2] >= c.block_width and closing and target[2] < c.block_width:
            self.q[2] = c.block_width  # the block holds the fingers apart: effort high, gap open
            self.goal = True
        else:
            self.q[2] = clipped[2]
            self.goal = False
        self.moves += 1
        obs = self._observe()
        truncated = not self.goal and self.moves >= self.max_moves
        info = {"goal": self.goal, "limited": limited, "careless": False}
        return obs, float(self.goal), self.goal, truncated, info

    # -- sensors ------------------------------------------------------------------------

    def _observe(self) -> np.ndarray:
        c, L = self.config, self.layout
        g = c.grid
        dense = np.zeros(L.size, dtype=np.int8)
        base = np.array(c.base)
        elbow = base + c.links[0] * np.array([math.cos(self.q[0]), math.sin(self.q[0])])
        hand = self.hand()
        pts = [base + t * (elbow - base) for t in np.linspace(0, 1, 12)]
        pts += [elbow + t * (hand - elbow) for t in np.linspace(0, 1, 12)]
        normal = np.array([-math.sin(self.q[0] + self.q[1]), math.cos(self.q[0] + self.q[1])])
        pts += [hand + s * normal * (0.02 + 0.06 * self.q[2]) for s in (-1, 1)]
        bx, by = self.block
        h = c.block_half
        pts += [np.array([x, y]) for x in np.linspace(bx - h, bx + h, 3) for y in np.linspace(by - h, by + h, 3)]
        pix = np.clip((np.array(pts) * g).astype(int), 0, g - 1)
        dense[pix[:, 1] * g + pix[:, 0]] = 1
        for name, value, (lo, hi) in zip(("joint1", "joint2", "gripper"), self.q, self.limits):
            grp = L[name]
            k = min(int((value - lo) / (hi - lo) * grp.size), grp.size - 1)
            dense[grp.offset + k] = 1
        dense[L.offset("goal")] = int(self.goal)
        return dense
