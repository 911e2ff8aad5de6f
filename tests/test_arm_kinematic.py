"""The kinematic arm (section II.C): its kinematics and contact geometry against PyBullet's, its
contact model, and the two motions (``ArmConfig.motion``) against each other."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from slearn.services.world import faults as F  # noqa: E402
from slearn.services.world.arm import TCP_LINK, ArmConfig, ArmWorld  # noqa: E402
from slearn.services.world.vision import quat_matrix  # noqa: E402

QUIET = dict(careless_rate=0.0, command_noise=0.0)
KINEMATIC = dict(motion="kinematic", **QUIET)
ASIDE = [0.5, 0.45, 0.04]  # a place for the block out of the hand's way


@pytest.fixture(scope="module")
def pair():
    worlds = {m: ArmWorld(ArmConfig(motion=m, **QUIET), seed=0) for m in ("kinematic", "dynamic")}
    yield worlds
    for w in worlds.values():
        w.close()


@pytest.fixture(scope="module")
def kin(pair):
    return pair["kinematic"]


def command(world, **steps):
    a = world.null_command.copy()
    for name, idx in steps.items():
        a[int(name[1:])] = idx
    return a


def random_pose(world, rng):
    """Eight kinematic positions within the limits, near a curriculum start."""
    q = world.motion.q.copy()
    q[:6] += rng.normal(0, 0.15, 6)
    q[6:] = rng.uniform(0, world.upper[6], 2)
    return np.clip(q, np.r_[world.lower, world.lower[6]], np.r_[world.upper, world.upper[6]])


def set_pose(world, q8):
    world.motion.q = q8
    world.motion._pose(q8)


# -- kinematics and contact geometry against PyBullet ------------------------------------------


def test_forward_kinematics_match_pybullet(kin):
    rng = np.random.default_rng(0)
    kin.reset(seed=0)
    c = kin._client
    n = c.getNumJoints(kin.arm)
    for _ in range(10):
        set_pose(kin, random_pose(kin, rng))
        com, frame = kin.motion._com, kin.motion._frame
        for i, st in enumerate(c.getLinkStates(kin.arm, list(range(n)), computeForwardKinematics=1)):
            assert np.allclose(com[i, :, 3], st[0], atol=1e-6) and np.allclose(com[i, :, :3], quat_matrix(st[1]), atol=1e-6)
            assert np.allclose(frame[i, :, 3], st[4], atol=1e-6) and np.allclose(frame[i, :, :3], quat_matrix(st[5]), atol=1e-6)
        assert np.allclose(kin.tcp_position(), frame[TCP_LINK, :, 3], atol=1e-6)  # PyBullet's copy follows


def test_contact_depths_agree_with_pybullet(kin):
    # Separating axes over box and facet normals: never less deep than PyBullet's closest
    # points say (beyond its 1 mm margin), and apart where PyBullet sees a gap.
    rng = np.random.default_rng(1)
    m, c = kin.motion, kin._client
    seen = {"deep": 0, "apart": 0}
    for t in range(60):
        kin.reset(seed=t, options={"progress": float(rng.uniform(0, 100))})
        set_pose(kin, random_pose(kin, rng))
        depth = m.depths()
        for b, body in enumerate((kin.table, kin.block)):
            for p in c.getClosestPoints(kin.arm, body, 0.02):
                if p[3] < 0:
                    continue
                mine = depth[list(m.links).index(p[3]), b]
                assert mine + p[8] > -0.0015
                if p[8] < -0.003:
                    assert mine > kin.config.contact_tolerance
                    seen["deep"] += 1
                if p[8] > 0.004:
                    assert mine < 0
                    seen["apart"] += 1
    assert seen["deep"] > 5 and seen["apart"] > 5


def test_ik_puts_the_hand_down_at_the_point(kin):
    kin.reset(seed=0)
    target = np.array([0.45, 0.1, 0.12])
    q = kin.ik(target, np.array([0.0, 0.45, -2.35, 0.0, 2.8, 0.785, 0.03]))
    kin._set_q(q)
    st = kin._client.getLinkState(kin.arm, TCP_LINK, computeForwardKinematics=1)
    assert np.allclose(st[4], target, atol=2e-5)
    assert np.allclose(quat_matrix(st[5]) @ [0, 0, 1], [0, 0, -1], atol=1e-4)  # pointing down
    kin.reset(seed=0)


def test_plan_view_from_own_kinematics_equals_pybullets(kin):
    rng = np.random.default_rng(2)
    kin.reset(seed=3, options={"progress": 60})
    for _ in range(8):
        kin.step(rng.integers(0, 33, 7))
        frames = kin.motion.piece_frames()  # the camera's picture, before the block's marker is drawn
        assert np.array_equal(kin.vision.capture_at(*frames), kin.vision.capture(kin._client))  # link frames read from PyBullet


# -- the contact model ------------------------------------------------------------------------


def test_no_link_passes_through_the_block():
    # The base turns the open fingers sideways into the block: the sweep stops them at it;
    # checked at the end pose only, they would jump through.
    for sweep, through in ((0.03, False), (0.0, True)):
        w = ArmWorld(ArmConfig(sweep_step=sweep, **KINEMATIC), seed=0)
        try:
            w.reset(seed=2)
            q0 = w.joint_states()[0]
            w.step(command(w, j0=32))
            turned = w.joint_states()[0][0] - q0[0]
            assert (turned > 0.3) == through and turned > 0.0
            assert w.motion.depths().max() <= w.config.contact_tolerance + 1e-6
        finally:
            w.close()


def test_goals_are_fingers_held_apart_by_the_block(kin):
    rng = np.random.default_rng(4)
    world = ArmWorld(ArmConfig(motion="kinematic"), seed=4)  # noise and carelessness on, as the learner sees it
    try:
        goals = 0
        fingers = [k for k, link in enumerate(world.motion.links) if link in (9, 10)]
        for _ in range(150):
            world.reset(options={"progress": 0})
            for _ in range(10):
                _, _, terminated, truncated, _ = world.step(rng.integers(0, 33, 7))
                if terminated:
                    goals += 1
                    depth = world.motion.depths()[fingers, 1]  # each finger in the block box
                    assert np.all(depth > -0.001)  # both touch it
                    assert abs(world.motion.q[6:].sum() - world.config.block_size[1]) < 0.003  # the block between
                if terminated or truncated:
                    break
        assert goals >= 2
        assert world.counts["goals"] == world.counts["goals_on_block"] == goals
    finally:
        world.close()


def test_an_arm_pressed_on_the_table_does_not_grasp(kin):
    # Forearm pressed down on the table while the gripper closes, far from the block: the
    # joints jam there together (no one of them alone drives the forearm in), and the fingers,
    # which touch nothing, close on. When a jam stopped them too, this was a "grasp": a learner
    # found it and reached p = 100 with the block half a metre away (docs/results.md, 1e).
    kin.reset(seed=0, options={"progress": 0})
    kin.put_block([0.517, -0.134, 0.04])
    kin.motion.place(np.array([-1.17, 0.768, -2.225, -0.1, 1.189, 0.815, 0.04]))
    _, _, terminated, _, info = kin.step(np.array([28, 29, 11, 0, 13, 9, 0]))
    forearm = [k for k, link in enumerate(kin.motion.links) if link == 5]
    assert kin.motion.depths()[forearm, 0].max() > -0.001  # it is on the table
    assert kin.motion.blocked[:6].any()  # and held there
    assert not info["goal"] and not terminated
    assert kin.counts["goals"] == kin.counts["goals_on_block"]
    assert not kin.motion.blocked[6:].any()  # the fingers closed their whole step
    assert kin.joint_states()[0][6] == pytest.approx(0.04 + kin.magnitudes[6, 0])


def test_one_finger_against_the_block_does_not_grasp(kin):
    # The hand comes down on the block's side: one finger touches it and the joints jam. A
    # jam holds no finger, so this is no goal. When a jam stopped both fingers, it was one,
    # with one finger in the air (found by random commands).
    kin.reset(seed=0, options={"progress": 0})
    kin.put_block([0.5183840607959435, 0.022123538215771392, 0.04])
    kin.motion.place(np.array([0.028305585765211923, 0.4274696207335446, -2.3022391400845263,
                               -0.00826095694918502, 2.5485070447349423, 0.7265725704511331, 0.035]))
    _, _, terminated, _, info = kin.step(np.array([1, 23, 25, 13, 16, 26, 0]))
    assert kin.motion.blocked[:6].any()  # jammed
    assert not kin.motion.blocked[6:].all() and not info["goal"] and not terminated


def test_fingertips_closing_along_the_table_do_not_grasp(kin):
    # Both fingertips on the table, 17 cm from the block, the gripper closing a little: one
    # finger is held where its closing drives into the table, the other slides on. When a jam
    # held both, that was a goal (found by random commands).
    kin.reset(seed=0, options={"progress": 0})
    kin.put_block([0.4795770605907694, 0.017615213060083876, 0.04])
    kin.motion.place(np.array([0.61261012974907, 0.4777481701821463, -2.424819615099784, -0.01883979648158795,
                               2.9406402824431064, 0.815930375706587, 0.04]))
    _, _, terminated, _, info = kin.step(np.array([9, 26, 1, 14, 12, 6, 12]))
    fingers = [k for k, link in enumerate(kin.motion.links) if link in (9, 10)]
    assert kin.motion.depths()[fingers, 0].max() > 0.0  # on the table
    assert not kin.motion.blocked[6:].all() and not info["goal"] and not terminated
    assert kin.counts["goals"] == kin.counts["goals_on_block"]


def test_a_block_off_centre_between_the_fingers_is_grasped_as_the_paper_reads_the_goal(kin):
    # The block 12 mm to one side of the hand's centre line: each finger stops where it touches
    # it, one 27 mm open, the other 3 mm, held 30 mm apart. The paper's test reads the distance
    # between the fingers, so that is a grasp; each finger 5 mm open (the first reading) is not.
    for each, grasped in ((0.0, True), (0.005, False)):
        kin.config.goal_min_opening = each
        try:
            kin.reset(seed=0, options={"progress": 0})
            kin.put_block([0.5, 0.012, 0.04])
            kin.step(command(kin, j6=0))  # close by 20 mm: the far finger is still 7 mm short
            _, _, terminated, _, info = kin.step(command(kin, j6=0))
        finally:
            kin.config.goal_min_opening = ArmConfig.goal_min_opening
        opening = kin.joint_states()[0][6] * 2  # the gripper's sensor: the fingers' mean
        assert kin.motion.fingers_on(kin.block) and abs(opening - 0.03) < 0.003
        assert min(kin.motion.q[6:]) < 0.005 and info["goal"] == terminated == grasped


def test_an_arm_started_inside_an_obstruction_can_move_out(kin):
    lid = F.Obstruction(position=(0.35, 0.0, 0.35), half_extents=(0.1, 0.1, 0.02))  # through the forearm
    kin.reset(seed=5, options={"faults": [lid]})
    start = kin.motion.depths()[:, 2].max()
    assert start > 0.01
    kin.step(command(kin, j1=0))  # shoulder back: out and up
    assert kin.motion.depths()[:, 2].max() <= start + 1e-6
    kin.reset(options={"faults": []})


def test_an_unknown_motion_is_refused():
    with pytest.raises(ValueError):
        ArmWorld(ArmConfig(motion="teleport"))


# -- the two motions against each other ----------------------------------------------------------


def test_both_motions_grasp_from_the_grasp_ready_pose(pair):
    openings = []
    for world in pair.values():
        world.reset(seed=2, options={"progress": 0})
        _, reward, terminated, _, info = world.step(command(world, j6=0))  # close
        assert info["goal"] and terminated and reward == 1.0
        assert world.motion.fingers_on(world.block) and not world.motion.fingers_on(world.table)
        openings.append(world.joint_states()[0][6])
        world.reset(seed=2)
        world.step(command(world, j6=10))  # a small closing step reaches nothing
        assert not world.step(world.null_command)[4]["goal"]
    assert all(o > 0.01 for o in openings) and abs(openings[0] - openings[1]) < 0.004


def test_both_motions_stop_the_hand_at_the_table(pair):
    ends = []
    for world in pair.values():
        world.reset(seed=3)
        world.put_block(ASIDE)
        for _ in range(3):  # shoulder forward and wrist down, hard: the fingertips meet the table
            world.step(command(world, j1=32, j4=32))
        assert world.tcp_position()[2] > -0.003
        ends.append(world.joint_states()[0])
    assert ends[0][1] < world.magnitudes[1, 32] * 3 + 0.4  # the shoulder was stopped short
    assert np.abs(ends[0] - ends[1]).max() < 0.02


def test_both_motions_agree_where_nothing_is_touched(pair):
    rng = np.random.default_rng(1)
    commands = rng.integers(8, 25, (8, 7))
    commands[:, 6] = 16
    paths = []
    for world in pair.values():
        world.reset(seed=5, options={"progress": 100})
        world.put_block(ASIDE)
        paths.append(np.array([world.step(a)[0] is not None and world.joint_states()[0] for a in commands]))
    assert np.abs(paths[0] - paths[1]).max() < 0.005
