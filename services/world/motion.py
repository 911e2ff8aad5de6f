"""How the arm world's joints move and meet the table and the block (section II.C).

The paper's arm has no inertia: "the set of seven joint positions provided a complete state
description of the arm", and its physical contact model only keeps a joint from moving
against a contact load, so that "the arm was not capable of driving its gripper into the
table, or of crushing the target block". ``ArmConfig.motion`` picks one of two models:

- :class:`KinematicMotion` (the default, the paper's): a move sets the joint positions
  directly, and collision queries of the new pose against the table, the block and any
  obstruction stop each joint that would drive a link into them;
- :class:`DynamicMotion`: PyBullet's rigid-body physics with position-controlled motors, and
  a guard that stops a joint which the contact forces load against its motion.

Both execute a target the world has already noised and limit-checked, and both report the
finger positions and closing efforts from which the world reads its goal flag.
See ``docs/world.md``.
"""

from __future__ import annotations

import numpy as np

from slearn.services.world import contact as C
from slearn.services.world.vision import quat_matrix

ARM_JOINTS = (0, 1, 3, 4, 5, 6)  # Panda joints 1, 2, 4, 5, 6, 7: the six commanded rotary joints
LOCKED_JOINT = 2  # Panda joint 3, the redundant upper-arm roll, locked at 0
FINGERS = (9, 10)  # one commanded DOF: both finger motors get the same target
KIN_JOINTS = [0, 1, 2, 3, 4, 5, 6, 9, 10]  # every joint a kinematic pose sets, the locked one too
MAX_ROUNDS = 24  # walks per move at most: each stops a joint, finishes, or retries stopped ones


def _eight(q7: np.ndarray) -> np.ndarray:
    """The eight kinematic positions of seven commanded ones: both fingers at the gripper's."""
    out = np.empty(8)
    out[:7] = q7
    out[7] = q7[6]
    return out


class KinematicMotion:
    """The inertia-free arm and the contact model of section II.C.

    The state is eight positions: the six rotary joints and each finger. A move goes in a
    straight line in joint space from where the arm is to the target, checked against the
    table, the block and any obstruction (``contact.py``): at sub-steps where something thin
    (the block, an obstruction) is within reach, so that no link passes through it, and at
    its end. Where the line first takes a link deeper than ``contact_tolerance`` into
    something (or deeper than it was at the start of the move), it is bisected to the last
    contact-free pose; there every joint that would drive a touching link further in (the
    contact normal against the joint's motion, through the arm's kinematics) stops, the
    others go on toward their targets from there, and so on; when they are done, the stopped
    joints try again from where the others took the arm (the contact may be gone). A joint
    may always move away from a contact. Fingers closing on the block stop at contact, and
    then push on it with their full force: the gripper "trying to close, but couldn't" of
    section II.C.1. The block does not move.
    """

    def __init__(self, world):
        import pybullet as pb

        self.world, self.config = world, world.config
        self._pb, self._cid, self.arm = pb, world._bullet._client, world.arm
        self._stale = False  # PyBullet's copy of the pose lags behind
        self.kernels = C.kernels()
        self.q = np.zeros(8)  # the six rotary joints, then each finger (m of travel)
        self.effort = np.zeros(2)  # finger closing force, N (negative: closing), as a motor reports it
        self.blocked = np.zeros(8, dtype=bool)  # the joints the contact model stopped in the last move
        self.chain = world.chain
        pieces = [pc for pc in world.vision.pieces if pc.body == self.arm and pc.link >= 0]  # the base never moves
        self.links = np.array([pc.link for pc in pieces], dtype=np.int64)
        self.vstart = np.r_[0, np.cumsum([len(pc.hull.vertices) for pc in pieces])].astype(np.int64)
        self.pstart = np.r_[0, np.cumsum([len(pc.hull.offsets) for pc in pieces])].astype(np.int64)
        self.verts = np.ascontiguousarray(np.vstack([pc.hull.vertices for pc in pieces]))
        self.planes = np.ascontiguousarray(np.vstack([np.c_[pc.hull.normals, pc.hull.offsets] for pc in pieces]))
        # Bounding sphere and box of each hull, about the box's centre (the kernels' prefilter).
        half = [0.5 * (pc.hull.vertices.max(0) - pc.hull.vertices.min(0)) for pc in pieces]
        centres = [pc.hull.vertices.min(0) + h for h, pc in zip(half, pieces)]
        self.spheres = np.array([np.r_[c, np.linalg.norm(pc.hull.vertices - c, axis=1).max(), h]
                                 for c, h, pc in zip(centres, half, pieces)])
        self.levers = np.concatenate([self._levers(), [1.0, 1.0]])  # a finger moves its points 1 m per m
        self._com = np.empty((len(self.chain[0]), 3, 4))
        self._frame = np.empty_like(self._com)
        self.boxes, self.bodies = np.zeros((0, 15)), []
        self._shapes: dict[int, tuple] = {}
        self.thin = np.zeros(0, dtype=np.bool_)
        self._ref = np.zeros((len(pieces), 0))
        self._piece_rows = self._piece_links = np.zeros(0, dtype=np.int64)
        self._piece_rot, self._piece_pos = np.zeros((0, 3, 3)), np.zeros((0, 3))

    # -- geometry ----------------------------------------------------------------------

    def _levers(self) -> np.ndarray:
        """Per rotary joint, the farthest any point of the links it moves can be from it (m).

        The distance between two successive joint origins is fixed, so the length of the chain
        from a joint plus the reach of a link's hulls from its own origin bounds that distance
        in every configuration; a step of dq rad moves no point more than dq times it."""
        n = len(self.chain[0])
        com, frame = np.empty((n, 3, 4)), np.empty((n, 3, 4))
        self.kernels["frames_at"](np.r_[np.zeros(6), self.world.upper[6], self.world.upper[6]], *self.chain, com, frame)
        origin = frame[:, :, 3]
        reach = np.zeros(n)
        for k, link in enumerate(self.links):
            pts = self.verts[self.vstart[k]:self.vstart[k + 1]] @ com[link, :, :3].T + com[link, :, 3]
            reach[link] = max(reach[link], np.linalg.norm(pts - origin[link], axis=1).max())
        parent = self.chain[0][:, 0]

        def chain(joint, link):
            total = 0.0
            while link != joint:
                total += float(np.linalg.norm(origin[link] - origin[parent[link]]))
                link = parent[link]
            return total

        def descends(link, joint):
            while link > joint:
                link = parent[link]
            return link == joint

        return np.array([max(chain(j, k) + reach[k] for k in range(n) if descends(k, j)) for j in ARM_JOINTS])

    def _set_boxes(self) -> None:
        """The boxes the arm may touch, where they are now: the table, the block, an obstruction."""
        w, c = self.world, self.world._bullet
        bodies = [w.table, w.block] + ([w._obstruction_body] if w._obstruction_body is not None else [])
        boxes = []
        for body in bodies:
            if body not in self._shapes:  # a body's shape never changes; an obstruction is a new body
                shape = c.getCollisionShapeData(body, -1)[0]
                self._shapes[body] = (quat_matrix(shape[6]), np.asarray(shape[5]), np.asarray(shape[3]) / 2)
            local_rot, local_pos, half = self._shapes[body]
            pos, orn = c.getBasePositionAndOrientation(body)
            rot = quat_matrix(orn)
            boxes.append(np.concatenate([(rot @ local_rot).ravel(), rot @ local_pos + pos, half]))
        self.boxes, self.bodies = np.array(boxes), bodies
        self.thin = np.array([body != w.table for body in bodies], dtype=np.bool_)

    def depths(self, q8: np.ndarray | None = None) -> np.ndarray:
        """Depth (m) of each arm hull in each box at ``q8`` (default: the pose now); negative when apart."""
        out = np.empty((len(self.links), len(self.boxes)))
        self.kernels["depths"](self.q if q8 is None else q8, *self.chain, self.links, self.vstart, self.pstart,
                               self.verts, self.planes, self.spheres, self.boxes, out)
        return out

    def _geometry(self):
        return (*self.chain, self.links, self.vstart, self.pstart, self.verts, self.planes, self.spheres, self.boxes)

    def _pose(self, q8: np.ndarray) -> None:
        """Where every link is at ``q8``; PyBullet's copy follows when something reads it."""
        self.kernels["frames_at"](q8, *self.chain, self._com, self._frame)
        self._stale = True
        self._update_pieces()

    def _map_pieces(self) -> None:
        """Where the plan view's pieces take their frames from: the arm's links (moving), or
        the arm's base and the other bodies (still until the next reset or fault)."""
        w, c = self.world, self.world._bullet
        pieces = w.vision.pieces
        self._piece_rot = np.empty((len(pieces), 3, 3))
        self._piece_pos = np.empty((len(pieces), 3))
        rows, links = [], []
        for k, pc in enumerate(pieces):
            if pc.body == self.arm and pc.link >= 0:
                rows.append(k)
                links.append(pc.link)
            elif pc.body == self.arm:
                self._piece_rot[k], self._piece_pos[k] = self.chain[2][:, :3], self.chain[2][:, 3]
            else:
                pos, orn = c.getBasePositionAndOrientation(pc.body)
                self._piece_rot[k], self._piece_pos[k] = quat_matrix(orn), pos
        self._piece_rows, self._piece_links = np.array(rows, dtype=np.int64), np.array(links, dtype=np.int64)
        self._update_pieces()

    def _update_pieces(self) -> None:
        self._piece_rot[self._piece_rows] = self._com[self._piece_links, :, :3]
        self._piece_pos[self._piece_rows] = self._com[self._piece_links, :, 3]

    def piece_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """Rotation (P, 3, 3) and position (P, 3) of the frame of each of the plan view's pieces."""
        return self._piece_rot, self._piece_pos

    def link_origins(self) -> np.ndarray:
        """Where each link's joint (URDF) frame is now, (L, 3): the stick drawing's points."""
        return self._frame[:, :, 3]

    def sync(self) -> None:
        """Bring PyBullet's copy of the pose up to date, for the tools that read it (pictures,
        IK, tests): done at every move, it cost about 35 us, a fifth of the contact model's."""
        if self._stale:
            v = [float(x) for x in self.q]
            self._pb.resetJointStatesMultiDof(
                self.arm, KIN_JOINTS, [[v[0]], [v[1]], [0.0], [v[2]], [v[3]], [v[4]], [v[5]], [v[6]], [v[7]]],
                physicsClientId=self._cid)
            self._stale = False

    # -- the motion interface ------------------------------------------------------------

    def obstacles_changed(self) -> None:
        """The block or an obstruction was moved, came or went: what the arm touches now is
        the new reference."""
        self._set_boxes()
        self._map_pieces()
        self._ref = self.depths()

    def place(self, q7: np.ndarray) -> None:
        """Put the arm at ``q7`` (a reset): both fingers at the gripper's travel."""
        self.q = _eight(q7)
        self._pose(self.q)
        self.obstacles_changed()
        self.effort[:] = 0.0
        self.blocked[:] = False

    def base(self) -> np.ndarray:
        """Where a step starts from: where the joints are (nothing lags behind a target)."""
        return self.joint_states()[0]

    def go(self, target7: np.ndarray) -> None:
        """Move toward ``target7`` (noised and limit-checked), stopped by the contact model."""
        cfg = self.config
        target = _eight(target7)
        q, blocked, ref = np.empty(8), np.empty(8, dtype=np.bool_), np.empty_like(self._ref)
        self.world.counts["checks"] += self.kernels["move"](
            self.q, target, *self._geometry(), self.thin, self._ref, self.levers, cfg.contact_tolerance,
            cfg.contact_resolution, cfg.sweep_step, cfg.contact_rate, MAX_ROUNDS, self._com, self._frame,
            q, blocked, ref)
        self._stale = True
        closing = target[6:] < self.q[6:]
        self.q, self.blocked, self._ref = q, blocked, ref
        self.effort = np.where(blocked[6:] & closing, -cfg.grip_force, 0.0)
        self._update_pieces()

    def joint_states(self):
        """Positions (7,: the gripper as the mean finger travel), speeds (8,, all zero) and
        finger closing forces (2,), as :meth:`DynamicMotion.joint_states`."""
        q7 = self.q[:7].copy()
        q7[6] = 0.5 * (self.q[6] + self.q[7])
        return q7, np.zeros(8), self.effort.copy()

    def fingers(self) -> tuple[np.ndarray, np.ndarray]:
        """Each finger's travel (m) and motor force (N, negative when closing)."""
        return self.q[6:].copy(), self.effort.copy()

    def fingers_on(self, body: int) -> bool:
        """Whether both fingers touch ``body`` (the block or an obstruction) now."""
        depth = self.depths()[:, self.bodies.index(body)]
        reach = 2 * self.config.contact_resolution
        return all((depth[self.links == f] > -reach).any() for f in FINGERS)


class DynamicMotion:
    """The arm moved by PyBullet's physics: position-controlled motors, 240 Hz steps.

    Joints are position-controlled (the Panda's force limits); a move runs physics steps
    until every joint is still and tracks its target, or ``max_physics_steps``. The contact
    rule of section II.C ("if the forces or torques at any given joint exceeded a threshold in
    the direction of that joint's movement, they prevented the joint from moving against that
    load") is a guard on top: a moving joint stops where it is when the contact forces on the
    arm, mapped through its Jacobian, load it against its motion by more than
    ``guard_torque`` of its motor's force limit.
    """

    def __init__(self, world):
        self.world = world
        self.config = cfg = world.config
        c = world._bullet
        self._pb, self._client, self.arm = world._pb, c, world.arm
        self._forces = list(world.joint_forces[:6]) + [cfg.grip_force]
        self._target = np.zeros(7)
        # BulletClient looks each method up through __getattr__ on every call; the hot ones
        # are bound once (a measurable share of a move otherwise).
        self._step_sim, self._joint_states = c.stepSimulation, c.getJointStates
        self._contacts, self._motor = c.getContactPoints, c.setJointMotorControl2
        self._n_links = c.getNumJoints(self.arm)

    def place(self, q7: np.ndarray) -> None:
        self.world._set_q(q7)
        self._target = q7.copy()
        self._drive(self._target)

    def obstacles_changed(self) -> None:
        """PyBullet's contacts see an obstruction as soon as it is there."""

    def sync(self) -> None:
        """PyBullet holds the pose itself."""

    def piece_frames(self) -> None:
        """The plan view reads the link frames from PyBullet."""

    def link_origins(self) -> np.ndarray:
        """Where each link's joint (URDF) frame is now, (L, 3), from PyBullet."""
        states = self._client.getLinkStates(self.arm, list(range(self._n_links)), computeForwardKinematics=1)
        return np.array([st[4] for st in states])

    def base(self) -> np.ndarray:
        """Step from the last target while the joint tracks it, from where it is when something
        holds it (the table, the block): no hidden wind-up builds behind a blocked joint."""
        q = self.joint_states()[0]
        tol = np.r_[[0.01] * 6, 0.001]
        return np.where(np.abs(q - self._target) < tol, self._target, q)

    def _drive(self, target: np.ndarray) -> None:
        pb, cfg, motor = self._pb, self.config, self._motor
        for j, t, f in zip(ARM_JOINTS, target[:6], self._forces):
            motor(self.arm, j, pb.POSITION_CONTROL, targetPosition=float(t), force=f,
                  positionGain=cfg.position_gain, maxVelocity=cfg.max_joint_velocity)
        motor(self.arm, LOCKED_JOINT, pb.POSITION_CONTROL, targetPosition=0.0, force=87.0, positionGain=cfg.position_gain)
        for j in FINGERS:
            motor(self.arm, j, pb.POSITION_CONTROL, targetPosition=float(target[6]), force=cfg.grip_force,
                  positionGain=cfg.position_gain, maxVelocity=0.2)

    def joint_states(self):
        """Positions (7,: the gripper as the mean finger travel), speeds (8,: both fingers)
        and finger motor forces (2,) of the commanded DOFs."""
        st = self._joint_states(self.arm, ARM_JOINTS + FINGERS)
        q = np.array([s[0] for s in st[:6]] + [0.5 * (st[6][0] + st[7][0])])
        return q, np.array([abs(s[1]) for s in st]), np.array([st[6][3], st[7][3]])

    def fingers(self) -> tuple[np.ndarray, np.ndarray]:
        st = self._joint_states(self.arm, FINGERS)
        return np.array([s[0] for s in st]), np.array([s[3] for s in st])

    def fingers_on(self, body: int) -> bool:
        """Whether both fingers touch ``body`` (within PyBullet's 1 mm contact margin) now."""
        c = self.world._bullet
        return all(c.getClosestPoints(self.arm, body, 0.001, linkIndexA=f) for f in FINGERS)

    def go(self, target: np.ndarray) -> None:
        cfg = self.config
        q, _, _ = self.joint_states()
        self._target = target.copy()
        self._drive(target)
        direction = np.sign(target[:6] - q[:6])
        limit = cfg.guard_torque * np.asarray(self._forces[:6])
        steps, still = 0, 0
        watched = ARM_JOINTS + FINGERS
        tracked = [*self._target[:6], self._target[6], self._target[6]]  # a list: fast to zip
        while steps < cfg.max_physics_steps:
            self._step_sim()
            steps += 1
            if direction.any():
                load = self._contact_torques()
                stop = (direction * load < -limit) if load is not None else None
                if stop is not None and stop.any():
                    q_now, _, _ = self.joint_states()
                    self._target[:6][stop] = q_now[:6][stop]
                    direction[stop] = 0.0
                    self._drive(self._target)
                    tracked = [*self._target[:6], self._target[6], self._target[6]]
            if steps % 2 == 0:
                st = self._joint_states(self.arm, watched)
                # Still for two checks running: a joint at the turning point of an overshoot
                # is still for an instant only.
                still = still + 1 if max(abs(x[1]) for x in st) < cfg.settle_velocity else 0
                if still >= 2 and (still >= 4 or max(abs(x[0] - t) for x, t in zip(st, tracked)) < 0.005):
                    break
        self.world.counts["physics_steps"] += steps

    def _contact_torques(self) -> np.ndarray | None:
        """Joint torques (6,) that the contact forces on the arm exert, or None without contact."""
        c = self._client
        by_link: dict[int, list] = {}
        for p in self._contacts(self.arm):
            if p[9] > 0 and p[3] >= 0:
                # The normal on B points from B to A, the arm: the push on the arm is along it.
                by_link.setdefault(p[3], []).append((np.asarray(p[5]), p[9] * np.asarray(p[7])))
        if not by_link:
            return None
        st = c.getJointStates(self.arm, list(range(7)) + list(FINGERS))
        q_full = [s[0] for s in st]
        tau = np.zeros(9)
        for link, pushes in by_link.items():
            com = np.asarray(c.getLinkState(self.arm, link)[0])
            force = sum(f for _, f in pushes)
            moment = sum(np.cross(x - com, f) for x, f in pushes)
            lin, ang = c.calculateJacobian(self.arm, link, [0, 0, 0], q_full, [0.0] * 9, [0.0] * 9)
            tau += np.asarray(lin).T @ force + np.asarray(ang).T @ moment
        return tau[[0, 1, 3, 4, 5, 6]]


MOTIONS = {"kinematic": KinematicMotion, "dynamic": DynamicMotion}
