"""The arm world of the paper's simulation (section II.C): a 7-DOF arm that may grasp a block.

A Franka Panda (``franka_panda/panda.urdf`` from pybullet_data) on a table, with its
redundant third joint locked, so that six rotary joints and one parallel-finger gripper DOF
remain, as on the paper's PowerCube arm. It executes commands and reports 4141 binary
sensor channels (Table I); it knows nothing about learning. How a move is executed (the
paper's inertia-free arm and contact model, or PyBullet's physics) is ``motion.py``'s.
See ``docs/world.md``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from slearn.services.world import faults as F
from slearn.services.world import kinematics as K
from slearn.services.world import vision as V
from slearn.services.world.motion import ARM_JOINTS, FINGERS, LOCKED_JOINT, MOTIONS
from slearn.shared.channels import arm_layout
from slearn.shared.world import World

TCP_LINK = 11  # panda_grasptarget: between the fingertips
ARM_BASE = (0.0, 0.0, 0.0)  # where the arm's base stands (its URDF origin)
STICK_CHAIN = (0, 2, 3, 4, 6, 7)
"""Links whose joint frames the stick drawing joins after the base: shoulder (joints 1, 2 share
an origin), elbow, forearm, wrist (joints 5, 6 share one), flange; 7 is where the hand sits."""
N_CMD = 7


@dataclass
class ArmConfig:
    """Every knob of the arm world; defaults are the paper's numbers where it gives them."""

    motion: str = "kinematic"
    """How a move is executed: "kinematic" (the paper's: no inertia, joint positions set
    directly, a contact model of collision queries stops joints; 1,801 moves/s against 125 in one bench run)
    or "dynamic" (PyBullet's physics with position-controlled motors and a contact-torque
    guard; `[world] motion = "dynamic"` selects it)."""
    n_magnitudes: int = 33
    """Step magnitudes per joint (section II.C): a symmetric set, index 16 is no step."""
    max_step: tuple[float, ...] = (0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.02)
    """Largest step per joint (rad for the six rotary joints, m of travel per finger for the gripper)."""
    min_step_ratio: float = 1 / 64
    """Smallest non-zero step as a fraction of the largest; the magnitudes between are geometric."""
    command_noise: float = 0.1
    """Std of the multiplicative noise on every executed joint step (0.1 = 10 % of the step)."""
    careless_rate: float = 0.05
    """Chance that a command is held and executed together with the next one ("carelessness"),
    as execution noise. It sets how often random commands from p = 0 grasp (about 5 % of
    episodes; 0.8 % with it off), so how soon learning starts. The plan-level carelessness
    that shortens stored sequences is the Planner's (``PlannerConfig.careless``)."""
    max_moves: int = 10
    """Moves without the goal before the task is truncated (section II.C.1)."""
    joint_jitter: float = math.pi / 4000
    """Largest start-pose joint jitter at p = 100, rad (section II.C.2); scaled by p / 100."""
    block_jitter: float = 0.20
    """Largest block x and y offset at p = 100, m (section II.C.2); scaled by p / 100."""
    block_xy: tuple[float, float] = (0.5, 0.0)
    """Nominal block position on the table, m, robot base at the origin."""
    block_size: tuple[float, float, float] = (0.03, 0.03, 0.08)
    """The salt-shaker-sized block, m."""
    block_mass: float = 0.3
    """Block mass, kg."""
    grasp_height: float = 0.05
    """Height of the fingertips above the table in the grasp-ready pose, m: the palm then
    clears the 8 cm block by about a centimetre, and 3 cm of finger pad reach the block."""
    ready_opening: float = 0.03
    """Finger travel (each finger, m) in the start poses: a 6 cm gap around a 3 cm block."""
    lift_height: float = 0.15
    """The start path first lifts the hand this far straight up from the grasp-ready pose, m."""
    far_pose: tuple[float, ...] = (-1.3, -0.3, -1.6, 0.0, 1.6, 0.785)
    """The six rotary joints at the maximum initial distance (p = 100), rad: raised, turned 75 deg right
    (for the nominal block; see ``far_frame``)."""
    far_frame: str = "table"
    """Where the far pose is fixed: "table" (``far_pose`` for every block, so its distance from the
    block varies with the block's offset) or "block" (``far_pose`` moved with the block: plus the
    joint offset of this block's lifted pose from the nominal block's, so that the start path's
    last leg is the same joint-space move for every block; the paper measures the start by its
    "distance from the target"). docs/world.md, "Task resets"."""
    grip_force: float = 20.0
    """Finger motor force limit, N (the Panda's)."""
    goal_effort: float = 0.5
    """Goal: both finger motors push closed with at least this fraction of ``grip_force``..."""
    goal_min_gap: float = 0.01
    """...while the two fingers are still at least this far apart, m: the paper's "significant
    distance between the two fingers" (a 3 cm block holds them 30 mm apart, wherever it lies
    between them)..."""
    goal_min_opening: float = 0.0
    """...and each finger at least this far open, m. 0: the paper's test, the distance between
    the fingers alone. 0.005 was this project's first reading, stricter than the paper's: with
    the block fixed and each finger stopping at its own contact, it asked the hand to be
    centred on the block within 1 cm across the fingers (docs/world.md, "The goal flag")."""
    table_friction: float = 0.1
    """Table friction coefficient (combined by product with the block's and the fingers' 1.0)."""
    contact_tolerance: float = 0.001
    """Kinematic motion: how deep (m) a link may go into the table, the block or an obstruction
    before the contact model stops the joints driving it there."""
    contact_resolution: float = 0.0005
    """Kinematic motion: a stopped joint is within this (m, at any point of the arm) of its
    first contact; the bisection of a blocked step ends there."""
    sweep_step: float = 0.03
    """Kinematic motion: where the block or an obstruction is within reach of a move, the move
    is checked at least every this far (m, at any point of the arm), so that no link jumps
    through them: less than the thinnest of them (the 3 cm block) plus the thinnest link (a
    2 cm finger). 0 checks the end pose only."""
    contact_rate: float = 0.001
    """Kinematic motion: a joint drives into a contact when its motion closes the gap there by
    more than this (m per rad, or per m of finger travel); a joint moving nearly along the
    contact goes on."""
    guard_torque: float = 0.25
    """Dynamic motion: a moving joint stops where it is when contacts load it against its motion by more than
    this fraction of its motor's force limit (section II.C: "if the forces or torques at any
    given joint exceeded a threshold in the direction of that joint's movement, they
    prevented the joint from moving against that load"): the gripper cannot be driven into
    the table nor crush the block, and a joint may always move away from the load."""
    time_step: float = 1 / 240
    """Dynamic motion: physics time step, s."""
    max_physics_steps: int = 120
    """Dynamic motion: a move ends after this many physics steps even if the joints have not settled."""
    settle_velocity: float = 0.05
    """Dynamic motion: a move ends when every joint moves slower than this (rad/s or m/s)."""
    position_gain: float = 0.3
    """Dynamic motion: position-control gain of the joint motors (stiff, fast settling)."""
    max_joint_velocity: float = 3.0
    """Dynamic motion: joint speed limit during a move, rad/s (links nearly inertia-free, as in the paper)."""
    joint_code_width: int | tuple[int, ...] = 21
    """Active channels per joint position: a band of that many neighbours (the paper gives only
    the channel counts; 1 is one channel per position). One number for every joint, or seven,
    one per joint from the base out. 21 makes the joints about a third of the active
    channels, so Eq. 1 weighs the arm's pose (docs/world.md; docs/results.md, section 1e)."""
    arm_drawing: str = "hull"
    """How the plan view draws the arm: "hull" (the Panda's collision hulls, seen from above),
    "stick" (its links as lines between the joints, as the paper's display drew its arm:
    the block stays in view under the hand) or "none" (a camera that sees the block and no
    arm: the joints alone tell the arm's pose)."""
    stick_radius: float = 0.5
    """Stick drawing: a pixel is arm when its centre is within this many pixels of a link's line."""
    block_marker: float = 5.0
    """Plan view: 0 draws the block as the camera sees it (its top, hidden under the hand); r > 0
    draws it as a disc of radius r pixels about its centre, on top of everything, a marker that
    the fixed camera always sees, so that where the block lies weighs in Eq. 1. 5 by default
    since 2026-12-24 (docs/world.md, docs/results.md section 1e)."""
    block_marker_mode: str = "over"
    """How the marker is drawn: "over" everything, or "invert": a negative of what is seen in
    the disc (the table in it on, the arm over it off), so that a hand over the block and a
    hand beside it differ in both directions, which Eq. 1 needs (docs/world.md)."""
    view_center: tuple[float, float] = (0.5, 0.0)
    """Centre of the overhead camera's window on the table, m."""
    view_size: float = 0.8
    """Side of the square window that the 50 x 50 plan view covers, m."""
    faults: tuple = field(default_factory=tuple)
    """Faults in force from the start (none by default); see ``services/world/faults.py``."""


NO_STICKS = np.zeros((0, 2, 3))
"""The arm drawn as no lines: the plan view without the arm (``arm_drawing = "none"``)."""


class _SyncedClient:
    """A PyBullet client whose every call first brings PyBullet's copy of the arm's pose up to
    date (see ``ArmWorld._client``)."""

    def __init__(self, bullet, motion):
        self._bullet, self._motion = bullet, motion

    def __getattr__(self, name):
        self._motion.sync()
        return getattr(self._bullet, name)


class ArmWorld(World):
    """The World of BECCA (section II.A.3) for the paper's arm simulation (section II.C).

    Observations are Table I's 4141 channels; actions ``MultiDiscrete([33] * 7)``, one step
    magnitude per joint. ``reset(options={"progress": p, "faults": [...]})`` draws a start
    from the curriculum path (section II.C.2).
    """

    name = "arm"

    def __init__(self, config: ArmConfig | None = None, seed: int | None = None, render_mode: str | None = None):
        self.config = cfg = config or ArmConfig()
        self.layout = arm_layout()
        self.n_actuators, self.n_magnitudes, self.max_moves = N_CMD, cfg.n_magnitudes, cfg.max_moves
        if cfg.n_magnitudes % 2 != 1:
            raise ValueError("n_magnitudes must be odd, so that the middle one is no step")
        if cfg.motion not in MOTIONS:
            raise ValueError(f"motion must be one of {sorted(MOTIONS)}, got {cfg.motion!r}")
        widths = np.asarray(cfg.joint_code_width)
        if widths.ndim > 1 or widths.size not in (1, N_CMD) or widths.dtype.kind not in "iu" or np.any(widths < 1):
            raise ValueError(f"joint_code_width must be one whole number >= 1 or {N_CMD} of them, "
                             f"got {cfg.joint_code_width!r}")
        self._joint_widths = np.broadcast_to(widths, (N_CMD,)).astype(np.int64)
        if cfg.arm_drawing not in ("hull", "stick", "none"):
            raise ValueError(f"arm_drawing must be 'hull', 'stick' or 'none', got {cfg.arm_drawing!r}")
        if not cfg.block_marker >= 0:
            raise ValueError(f"block_marker must be a radius >= 0 in pixels, got {cfg.block_marker!r}")
        if cfg.block_marker_mode not in ("over", "invert"):
            raise ValueError(f"block_marker_mode must be 'over' or 'invert', got {cfg.block_marker_mode!r}")
        if cfg.far_frame not in ("table", "block"):
            raise ValueError(f"far_frame must be 'table' or 'block', got {cfg.far_frame!r}")
        self._declare_spaces()
        self.render_mode = render_mode
        half = cfg.n_magnitudes // 2
        ladder = cfg.min_step_ratio ** ((half - np.arange(1, half + 1)) / max(half - 1, 1))
        self.magnitudes = np.array([np.r_[-m * ladder[::-1], 0.0, m * ladder] for m in cfg.max_step])
        self.timings = {"physics": 0.0, "vision": 0.0, "encode": 0.0, "reset": 0.0}
        groups = self.layout.groups[1 : 1 + N_CMD]
        self._joint_groups = (np.array([g.offset for g in groups]), np.array([g.size for g in groups]))
        self.counts = {"moves": 0, "resets": 0, "physics_steps": 0, "checks": 0, "goals": 0, "goals_on_block": 0}
        """``goals``: moves that raised the goal flag; ``goals_on_block``: those with both fingers
        on the block. The flag is the gripper's own (held apart, whatever holds it); the second
        count checks that nothing but the block does (a jam once did: docs/world.md)."""
        self._bullet = self._synced = None
        self._obstruction_body = None
        self._build()
        self._faults: tuple = ()
        self._frozen: dict[int, float] = {}
        self._deferred = None
        self.moves = 0
        self._goal = False
        self._seed = seed
        self.set_faults(cfg.faults)

    # -- the scene -------------------------------------------------------------------

    def _build(self) -> None:
        import pybullet as pb  # imported here: importing this module starts no PyBullet
        import pybullet_data
        from pybullet_utils.bullet_client import BulletClient

        cfg = self.config
        self._pb = pb
        self._bullet = c = BulletClient(connection_mode=pb.DIRECT)
        c.setAdditionalSearchPath(pybullet_data.getDataPath())
        c.setGravity(0, 0, -9.81)
        c.setPhysicsEngineParameter(fixedTimeStep=cfg.time_step, numSolverIterations=50, deterministicOverlappingPairs=1)
        self.floor = c.loadURDF("plane.urdf", [0, 0, -0.75])
        half = [0.6, 0.6, 0.025]
        self.table = c.createMultiBody(
            0, c.createCollisionShape(pb.GEOM_BOX, halfExtents=half),
            c.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.75, 0.6, 0.45, 1]), [0.35, 0, -0.025],
        )
        self.arm = c.loadURDF("franka_panda/panda.urdf", list(ARM_BASE), useFixedBase=True)
        bh = np.asarray(cfg.block_size) / 2
        self.block = c.createMultiBody(
            cfg.block_mass, c.createCollisionShape(pb.GEOM_BOX, halfExtents=bh.tolist()),
            c.createVisualShape(pb.GEOM_BOX, halfExtents=bh.tolist(), rgbaColor=[0.85, 0.1, 0.1, 1]),
            [*cfg.block_xy, bh[2]],
        )
        c.changeDynamics(self.block, -1, lateralFriction=1.0)
        # No gear between the fingers: coupled fingers stop together when one of them meets the
        # table, and that would look to the gripper's sensors like a grasp. Free fingers with one
        # target close fully on that side instead; only an object between them holds both.
        # A slippery table (combined friction 0.1) keeps fingertips pressed on it from being
        # held by friction alone.
        c.changeDynamics(self.table, -1, lateralFriction=cfg.table_friction)
        c.changeDynamics(self.arm, LOCKED_JOINT, jointLowerLimit=0.0, jointUpperLimit=0.0)
        for j in FINGERS:  # the URDF's soft finger pads let the fingertips sink 5 mm into the table
            c.changeDynamics(self.arm, j, contactStiffness=1e6, contactDamping=1e3)
        info = [c.getJointInfo(self.arm, j) for j in ARM_JOINTS + FINGERS[:1]]
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])
        self.joint_forces = [i[10] for i in info[:6]]
        self.chain = K.chain_arrays(c, self.arm)
        self.vision = V.PlanView(50, cfg.view_center, cfg.view_size)
        for body, label in ((self.table, V.TABLE), (self.arm, V.ARM), (self.block, V.BLOCK)):
            self.vision.add_body(c, body, label)
        self._ready_cache: dict = {}
        self._clean_state = c.saveState()
        self.motion = MOTIONS[cfg.motion](self)

    @property
    def _client(self):
        """The PyBullet client for tools (pictures, tests): every call through it first brings
        PyBullet's copy of the arm's pose up to date (the kinematic motion keeps its own and
        updates that copy only when something reads it). The world's own hot paths use the
        bare client, ``_bullet``."""
        if self._bullet is None:
            return None
        if self._synced is None:
            self._synced = _SyncedClient(self._bullet, self.motion)
        return self._synced

    def close(self) -> None:
        if self._bullet is not None:
            self._bullet.disconnect()
            self._bullet = self._synced = None

    # -- kinematics: the grasp-ready pose and the start path ------------------------------

    def _set_q(self, q7: np.ndarray) -> None:
        for j, v in zip(ARM_JOINTS, q7[:6]):
            self._client.resetJointState(self.arm, j, float(v))
        self._client.resetJointState(self.arm, LOCKED_JOINT, 0.0)
        for j in FINGERS:
            self._client.resetJointState(self.arm, j, float(q7[6]))

    def ik(self, pos, q7: np.ndarray | None = None, iters: int = 100) -> np.ndarray:
        """The seven commanded DOFs (gripper kept) that put the point between the fingertips at
        ``pos`` with the hand pointing straight down, fingers closing along y.

        Damped least squares on the six unlocked joints, from ``q7`` (default: where the arm
        is), on the arm's own kinematics (``kinematics.ik``): PyBullet's IK cannot keep
        joint 3 exactly locked. The simulation is not touched."""
        seed = self.joint_states()[0] if q7 is None else np.asarray(q7, dtype=np.float64)
        return K.kernels()["ik"](np.asarray(pos, dtype=np.float64), seed.astype(np.float64), self.lower[:6],
                                 self.upper[:6], TCP_LINK, iters, *self.chain)

    def start_path(self, block_xy) -> list[np.ndarray]:
        """Waypoints of the start path: grasp-ready, lifted, far (p = 0 ... 100)."""
        key = tuple(np.round(block_xy, 6))
        if key not in self._ready_cache:
            cfg = self.config
            seed_q = np.array([0.0, 0.45, -2.35, 0.0, 2.8, 0.785, cfg.ready_opening])
            tcp = np.array([block_xy[0], block_xy[1], cfg.grasp_height])
            ready = self.ik(tcp, seed_q)
            lifted = self.ik(tcp + [0, 0, cfg.lift_height], ready)
            far = np.r_[cfg.far_pose, cfg.ready_opening]
            if cfg.far_frame == "block" and key != tuple(np.round(cfg.block_xy, 6)):
                nominal_lifted = self.start_path(np.asarray(cfg.block_xy))[1]
                far[:6] = np.clip(far[:6] + lifted[:6] - nominal_lifted[:6], self.lower[:6], self.upper[:6])
            if len(self._ready_cache) > 256:
                self._ready_cache.clear()
            self._ready_cache[key] = [ready, lifted, far]
        return self._ready_cache[key]

    @staticmethod
    def segment_lengths(path: list[np.ndarray]) -> np.ndarray:
        """The joint-space length of each leg of ``path`` (the rotary joints')."""
        return np.array([np.linalg.norm(b[:6] - a[:6]) for a, b in zip(path, path[1:])])

    @classmethod
    def along(cls, path: list[np.ndarray], fraction: float) -> np.ndarray:
        """The point ``fraction`` of the way along ``path`` by joint-space length."""
        seg = cls.segment_lengths(path)
        s = fraction * seg.sum()
        for a, b, length in zip(path, path[1:], seg):
            if s <= length or b is path[-1]:
                return a + (b - a) * (min(s / length, 1.0) if length > 0 else 0.0)
            s -= length
        return path[-1]

    def _restore_clean_state(self) -> None:
        """Back to the solver state saved at build time, so that a seed gives the same episode
        in a fresh world and in a used one. ``restoreState`` alone leaves old contact
        manifolds behind (their warm-start impulses then change the next moves), so the
        other bodies are first moved far apart and one collision pass drops every contact.
        The saved state has no obstruction; ``set_faults`` puts it back after. The kinematic
        motion keeps no solver state: it only needs the obstruction gone."""
        c = self._client
        if self._obstruction_body is not None:
            self.vision.remove_body(self._obstruction_body)
            c.removeBody(self._obstruction_body)
            self._obstruction_body = None
        if self.config.motion != "dynamic":
            return
        for k, body in enumerate((self.floor, self.table, self.block)):
            c.resetBasePositionAndOrientation(body, [100.0 * (k + 1), 0, 0], [0, 0, 0, 1])
        c.performCollisionDetection()
        c.restoreState(self._clean_state)

    # -- the Gymnasium contract -------------------------------------------------------

    def reset(self, *, seed=None, options=None):
        t0 = time.perf_counter()
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None  # the constructor's seed seeds the first reset
        super().reset(seed=seed)
        options = dict(options or {})
        progress = float(options.get("progress", 0.0))
        if not 0.0 <= progress <= 100.0:
            raise ValueError(f"progress must be in [0, 100], got {progress}")
        cfg, rng = self.config, self.np_random
        scale = progress / 100.0
        block_xy = np.asarray(cfg.block_xy) + rng.uniform(-1, 1, 2) * cfg.block_jitter * scale
        fraction = float(rng.uniform(0.0, scale)) if scale > 0 else 0.0
        jitter = rng.uniform(-1, 1, 6) * cfg.joint_jitter * scale
        path = self.start_path(block_xy)
        faults = F.parse(options["faults"]) if "faults" in options else self._faults
        self._restore_clean_state()
        q = self.along(path, fraction)
        q[:6] += jitter
        for fault in faults:
            if isinstance(fault, F.FrozenJoint) and fault.position is not None:
                q[fault.joint] = fault.position
        self._start(q, block_xy, faults)
        self.start_fraction, self.progress = fraction, progress
        self.timings["reset"] += time.perf_counter() - t0
        self.counts["resets"] += 1
        obs = self._observe()
        return obs, {"goal": self._goal, "progress": progress, "start_fraction": fraction, "moves": 0}

    def _start(self, q7: np.ndarray, block_xy, faults) -> None:
        """A task's start: the block at ``block_xy``, the faults, the arm at ``q7`` (clipped to
        the joint limits)."""
        q7 = np.clip(np.asarray(q7, dtype=np.float64), self.lower, self.upper)
        c = self._client
        c.resetBasePositionAndOrientation(self.block, [*block_xy, self.config.block_size[2] / 2], [0, 0, 0, 1])
        c.resetBaseVelocity(self.block, [0, 0, 0], [0, 0, 0])
        self.set_faults(faults, _keep_frozen=False, q=q7)
        self.motion.place(q7)
        self.moves, self._deferred, self._goal = 0, None, False
        self.block_xy, self.start_q = np.asarray(block_xy, dtype=np.float64), q7.copy()

    def start_at(self, q7, block_xy) -> np.ndarray:
        """Start a task from a given start instead of a drawn one: the arm at ``q7`` (the seven
        commanded DOFs, as ``start_q`` holds a reset's), the block at ``block_xy``, the faults in
        force kept. A diagnostic's tool, to replay an attempt from where it began (``slearn
        experiment frontier --replay``); returns the observation."""
        self._restore_clean_state()
        self._start(q7, block_xy, self._faults)
        return self._observe()

    def step(self, action):
        cmd = self.validate_command(action)
        delta = self.magnitudes[np.arange(N_CMD), cmd]
        info = {"careless": False, "careless_with": None, "limited": []}
        if self._deferred is None and self.np_random.random() < self.config.careless_rate:
            # Carelessness: this command is held and executed with the next one, as one move;
            # the state in between is never seen, so this step reports the state unchanged.
            self._deferred = delta
            info.update(careless=True, careless_with="next")
            obs = self._observe()
            return obs, 0.0, False, False, {**info, "goal": self._goal, "moves": self.moves}
        if self._deferred is not None:
            delta = delta + self._deferred
            self._deferred = None
            info.update(careless=True, careless_with="previous")
        t0 = time.perf_counter()
        info["limited"] = self._move(delta)
        self.timings["physics"] += time.perf_counter() - t0
        self.moves += 1
        self.counts["moves"] += 1
        obs = self._observe()
        terminated = self._goal
        truncated = not terminated and self.moves >= self.max_moves
        return obs, float(terminated), terminated, truncated, {**info, "goal": self._goal, "moves": self.moves}

    def render(self):
        if self.render_mode == "rgb_array":
            return self.camera_image()
        return None

    # -- one move ------------------------------------------------------------------------

    def joint_states(self):
        """Positions (7,: the gripper as the mean finger travel), speeds (8,: both fingers)
        and finger motor forces (2,) of the commanded DOFs."""
        return self.motion.joint_states()

    def _move(self, delta: np.ndarray) -> list[int]:
        """Execute one (noisy, limit-checked) position step; return the joints a limit clipped."""
        cfg = self.config
        delta = delta * (1.0 + cfg.command_noise * self.np_random.standard_normal(N_CMD))
        want = self.motion.base() + delta
        target = np.clip(want, self.lower, self.upper)
        for j, pos in self._frozen.items():
            target[j] = want[j] = pos  # a frozen joint is not moved, so no limit clips it
        limited = [int(j) for j in np.flatnonzero(np.abs(target - want) > 1e-12)]
        self.motion.go(target)
        self._goal = self._grips()
        if self._goal:
            self.counts["goals"] += 1
            self.counts["goals_on_block"] += self.motion.fingers_on(self.block)
        return limited

    def _grips(self) -> bool:
        """The goal of section II.C.1: trying to close with effort, but held apart."""
        cfg = self.config
        opening, force = self.motion.fingers()
        effort = min(-force)  # closing is toward 0, so a closing push is negative
        return bool(effort >= cfg.goal_effort * cfg.grip_force and opening.sum() >= cfg.goal_min_gap
                    and opening.min() >= cfg.goal_min_opening)

    # -- sensors ----------------------------------------------------------------------

    def plan_view(self) -> np.ndarray:
        """The overhead camera's labels (50, 50) now (``vision.py``)."""
        frames = self.motion.piece_frames()
        drawing = self.config.arm_drawing
        sticks = self.sticks() if drawing == "stick" else NO_STICKS if drawing == "none" else None
        radius = self.config.stick_radius
        if frames is None:
            labels = self.vision.capture(self._bullet, sticks, radius)
        else:
            labels = self.vision.capture_at(*frames, sticks=sticks, radius=radius)
        if self.config.block_marker > 0:
            centre = self._bullet.getBasePositionAndOrientation(self.block)[0]
            invert = tuple(self._visible) if self.config.block_marker_mode == "invert" else ()
            self.vision.draw_marker(labels, centre, self.config.block_marker, invert)
        return labels

    def sticks(self) -> np.ndarray:
        """The arm as line segments (S, 2, 3): base, shoulder, elbow, wrist and flange joints
        in a chain, the flange to the middle of the fingers, a bar across the fingers' roots
        and each finger down to its tip (beside the point between the fingertips)."""
        o = self.motion.link_origins()
        chain = np.vstack([ARM_BASE, o[list(STICK_CHAIN)]])
        left, right, target = o[FINGERS[0]], o[FINGERS[1]], o[TCP_LINK]
        middle = 0.5 * (left + right)
        return np.stack([
            *np.stack([chain[:-1], chain[1:]], axis=1),
            (chain[-1], middle), (left, right), (left, left + target - middle), (right, right + target - middle),
        ])

    def _observe(self) -> np.ndarray:
        t0 = time.perf_counter()
        labels = self.plan_view()
        t1 = time.perf_counter()
        obs = np.zeros(self.layout.size, dtype=np.int8)
        obs[:2500] = self._visible_lut[labels].ravel()
        q, _, _ = self.joint_states()
        offsets, sizes = self._joint_groups
        frac = (q - self.lower) / (self.upper - self.lower)
        # Bins are centred on the multiples of the bin width from the lower limit, so that the middle of a
        # joint's range (0 rad for the symmetric ones, where the start poses hold joints 1 and 5) is the
        # middle of a bin, not an edge that a rounding error would flip.
        bins = np.minimum(np.maximum(np.floor(frac * sizes + 0.5).astype(np.int64), 0), sizes - 1)
        if np.all(self._joint_widths == 1):
            obs[offsets + bins] = 1
        else:
            for off, size, b, width in zip(offsets, sizes, bins, self._joint_widths):
                obs[off + max(b - (width - 1) // 2, 0) : off + min(b + width // 2 + 1, size)] = 1
        obs[self.layout.offset("goal")] = int(self._goal)
        for fault in self._faults:
            if isinstance(fault, F.SensorFailure):
                sl = self.layout.slice(fault.group)
                if fault.mode == "off":
                    obs[sl] = 0
                elif fault.mode == "on":
                    obs[sl] = 1
                else:
                    obs[sl] ^= (self.np_random.random(sl.stop - sl.start) < fault.rate).astype(np.int8)
        self.timings["vision"] += t1 - t0
        self.timings["encode"] += time.perf_counter() - t1
        return obs

    # -- faults -----------------------------------------------------------------------

    def set_faults(self, faults, _keep_frozen: bool = True, q: np.ndarray | None = None) -> None:
        """Put ``faults`` in force now (replacing those in force); ``[]`` clears them all.
        (``q``: the pose a reset is about to put the arm in, where a frozen joint stays.)"""
        parsed = F.parse(faults)
        for fault in parsed:
            if isinstance(fault, F.SensorFailure) and fault.group not in self.layout:
                raise ValueError(f"no sensor group {fault.group!r}")
        c = self._client
        if q is None:
            q, _, _ = self.joint_states()
        frozen = {}
        for fault in parsed:
            if isinstance(fault, F.FrozenJoint):
                keep = _keep_frozen and fault.joint in self._frozen and fault.position is None
                frozen[fault.joint] = self._frozen[fault.joint] if keep else (
                    q[fault.joint] if fault.position is None else fault.position)
        self._frozen = frozen
        cam = next((f for f in parsed if isinstance(f, F.CameraMisalignment)), F.CameraMisalignment())
        self.vision.set_misalignment((cam.shift_x, cam.shift_y), cam.rotation)
        obs_fault = next((f for f in parsed if isinstance(f, F.Obstruction)), None)
        old = next((f for f in self._faults if isinstance(f, F.Obstruction)), None)
        if obs_fault != old or (obs_fault is not None and self._obstruction_body is None):
            if self._obstruction_body is not None:
                self.vision.remove_body(self._obstruction_body)
                c.removeBody(self._obstruction_body)
                self._obstruction_body = None
            if obs_fault is not None:
                pb = self._pb
                shape = c.createCollisionShape(pb.GEOM_BOX, halfExtents=list(obs_fault.half_extents))
                vis = c.createVisualShape(pb.GEOM_BOX, halfExtents=list(obs_fault.half_extents), rgbaColor=[0.3, 0.3, 0.8, 1])
                self._obstruction_body = c.createMultiBody(0, shape, vis, list(obs_fault.position))
                self.vision.add_body(c, self._obstruction_body, V.OBSTRUCTION)
            self.motion.obstacles_changed()
        self._visible = [V.ARM, V.BLOCK] + ([V.OBSTRUCTION] if obs_fault is not None and obs_fault.visible else [])
        self._visible_lut = np.zeros(max(V.LABEL_NAMES) + 1, dtype=np.int8)
        self._visible_lut[self._visible] = 1
        self._faults = parsed

    @property
    def faults(self) -> list[dict]:
        return [F.to_dict(f) for f in self._faults]

    # -- pictures and ground truth for tools and tests (never sent to a learner) -----------------

    def tcp_position(self) -> np.ndarray:
        """Where the point between the fingertips is, m."""
        return np.asarray(self._client.getLinkState(self.arm, TCP_LINK, computeForwardKinematics=1)[4])

    def put_block(self, position, orientation=(0, 0, 0, 1)) -> None:
        """Move the block (a tool for tests and demonstrations; a reset puts it back)."""
        self._bullet.resetBasePositionAndOrientation(self.block, list(position), list(orientation))
        self._bullet.resetBaseVelocity(self.block, [0, 0, 0], [0, 0, 0])
        self.motion.obstacles_changed()

    def block_pose(self):
        pos, orn = self._client.getBasePositionAndOrientation(self.block)
        return np.asarray(pos), np.asarray(orn)

    def camera_image(self, width: int = 480, height: int = 360, yaw: float = 50.0, pitch: float = -30.0):
        """A perspective RGB frame of the scene, as in the paper's Fig. 3."""
        c = self._client
        view = c.computeViewMatrixFromYawPitchRoll([0.35, 0.0, 0.15], 1.5, yaw, pitch, 0, 2)
        proj = c.computeProjectionMatrixFOV(45, width / height, 0.05, 5.0)
        img = c.getCameraImage(width, height, view, proj, renderer=self._pb.ER_TINY_RENDERER)
        return np.reshape(img[2], (height, width, 4))[:, :, :3].astype(np.uint8)
