"""The arm world of section II.C: channels, Gym contract, contact, curriculum, faults.

Most tests run in both motions (``ArmConfig.motion``): the paper's kinematic arm and the
PyBullet-physics one; ``tests/test_arm_kinematic.py`` compares the two."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import types

import numpy as np
import pytest

pytest.importorskip("pybullet")

from slearn.services.world import faults as F  # noqa: E402
from slearn.services.world.arm import ArmConfig, ArmWorld  # noqa: E402
from slearn.services.world.vision import ARM, BLOCK, OBSTRUCTION  # noqa: E402
from slearn.shared.channels import arm_layout  # noqa: E402

QUIET = dict(careless_rate=0.0, command_noise=0.0)
CLOSE = 0  # the largest closing step of the gripper
MOTIONS = ("kinematic", "dynamic")


@pytest.fixture(scope="module", params=MOTIONS)
def world(request):
    w = ArmWorld(ArmConfig(motion=request.param, **QUIET), seed=0)
    yield w
    w.close()


def command(world, **steps):
    """A command with the given magnitude indices per joint index ``j0`` ... ``j6``."""
    a = world.null_command.copy()
    for name, idx in steps.items():
        a[int(name[1:])] = idx
    return a


def penetration(world, a, b):
    """How far body ``a`` is into body ``b`` (negative, m; 0 apart), by PyBullet's closest points."""
    return min([p[8] for p in world._client.getClosestPoints(a, b, 0.0) if a != world.arm or p[3] >= 0],
               default=0.0)  # the arm's fixed base rests on the table


# -- channels and the Gym contract -------------------------------------------------------


def test_channels_are_table_one(world):
    sizes = {g.name: g.size for g in world.layout.groups}
    assert sizes == {"vision": 2500, "joint1": 600, "joint2": 300, "joint3": 200, "joint4": 200,
                     "joint5": 200, "joint6": 100, "joint7": 40, "goal": 1}
    assert world.layout.size == 4141 and world.layout == arm_layout()
    assert world.describe()["layout"] == arm_layout().to_list()
    obs, info = world.reset(seed=1)
    assert obs.shape == (4141,) and obs.dtype == np.int8 and set(np.unique(obs)) <= {0, 1}
    for g in world.layout.groups[1:8]:  # a band of neighbouring channels per joint by default
        active = np.flatnonzero(obs[g.offset : g.stop])
        assert 1 <= len(active) <= 21 and np.all(np.diff(active) == 1)
    assert obs[world.layout.offset("goal")] == 0 and info["goal"] is False
    assert 50 < obs[:2500].sum() < 1000  # the arm and the block, not the table


def test_wider_joint_code_is_an_option():
    w = ArmWorld(ArmConfig(joint_code_width=3), seed=0)
    try:
        obs, _ = w.reset(seed=1)
        for g in w.layout.groups[1:8]:
            active = np.flatnonzero(obs[g.offset : g.stop])
            assert len(active) == 3 and np.all(np.diff(active) == 1)  # neighbours
    finally:
        w.close()


def test_joint_code_widths_can_differ_per_joint_and_bad_ones_are_refused():
    widths = (21, 21, 5, 1, 1, 1, 3)
    w = ArmWorld(ArmConfig(joint_code_width=widths), seed=0)
    try:
        obs, _ = w.reset(seed=1)
        for g, width in zip(w.layout.groups[1:8], widths):
            active = np.flatnonzero(obs[g.offset : g.stop])
            assert len(active) == width and np.all(np.diff(active) == 1)
    finally:
        w.close()
    for bad in (0, (3, 3), (1,) * 6 + (0,), 2.5, True):
        with pytest.raises(ValueError, match="joint_code_width"):
            ArmWorld(ArmConfig(joint_code_width=bad), seed=0)


def test_step_magnitudes_are_symmetric_with_zero_in_the_middle(world):
    m = world.magnitudes
    assert m.shape == (7, 33) and np.all(m[:, 16] == 0)
    assert np.allclose(m[:, 17:], -m[:, 15::-1]) and np.all(np.diff(m, axis=1) > 0)
    assert world.action_space.nvec.tolist() == [33] * 7


@pytest.mark.parametrize("motion", MOTIONS)
def test_gymnasium_env_checker_passes(motion):
    from gymnasium.utils.env_checker import check_env

    w = ArmWorld(ArmConfig(motion=motion), seed=0)
    try:
        check_env(w, skip_render_check=True)
    finally:
        w.close()


def test_bad_commands_raise(world):
    world.reset(seed=0)
    for bad in ([16] * 6, [16] * 8, [33] + [16] * 6, [-1] + [16] * 6, np.full(7, 16.0)):
        with pytest.raises(ValueError):
            world.step(bad)


def test_import_starts_no_pybullet():
    code = "import sys, services.world.arm, services.world.render, services.bench.world; print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_close_disconnects():
    w = ArmWorld()
    w.close()
    assert w._client is None
    w.close()  # twice is harmless


# -- the goal, contact physics, limits ------------------------------------------------------


def test_scripted_close_at_p0_raises_the_goal(world):
    obs, _ = world.reset(seed=2, options={"progress": 0})
    obs, reward, terminated, truncated, info = world.step(command(world, j6=CLOSE))
    assert info["goal"] and terminated and not truncated and reward == 1.0
    assert obs[world.layout.offset("goal")] == 1
    assert world.joint_states()[0][6] > 0.01  # held apart by the 3 cm block


def test_empty_close_does_not_raise_the_goal(world):
    world.reset(seed=2)
    for _ in range(2):  # shoulder back: the hand leaves the block
        world.step(command(world, j1=2))
    for _ in range(3):
        obs, reward, terminated, _, info = world.step(command(world, j6=CLOSE))
        assert not info["goal"] and not terminated and reward == 0.0
    assert world.joint_states()[0][6] < 0.002  # the fingers closed on nothing


def test_pushing_into_the_table_does_not_penetrate_it(world):
    world.reset(seed=3)
    world.put_block([0.5, 0.45, 0.04])  # out of the way
    for _ in range(4):  # shoulder forward, hard: the hand is driven down onto the table
        world.step(command(world, j1=32, j4=32))
        assert penetration(world, world.arm, world.table) > -0.003
        assert world.tcp_position()[2] > -0.003


def test_pressing_on_the_block_does_not_crush_it(world):
    world.reset(seed=3)
    for _ in range(3):  # the palm comes down on the block's top
        world.step(command(world, j1=30, j4=30))
        assert penetration(world, world.arm, world.block) > -0.003
        assert penetration(world, world.block, world.table) > -0.003


def test_a_blocked_joint_may_move_away_from_the_load(world):
    world.reset(seed=3)
    world.step(command(world, j1=32, j4=32))  # pressed onto the block
    z0 = world.tcp_position()[2]
    world.step(command(world, j1=0))  # shoulder back
    assert world.tcp_position()[2] > z0 + 0.05


def test_joint_limits_are_respected(world):
    world.reset(seed=4, options={"progress": 100})
    limited = []
    for _ in range(10):  # the wrist roll, from 0.785 rad by 0.4 rad a move, meets its 2.967 limit
        _, _, _, _, info = world.step(command(world, j5=32))
        limited.append(5 in info["limited"])
        assert world.joint_states()[0][5] <= world.upper[5] + 1e-3
    assert not limited[0] and all(limited[6:])  # the check says when it clipped
    assert world.joint_states()[0][5] == pytest.approx(world.upper[5], abs=2e-3)
    for _ in range(10):  # and all joints at once, both ways
        for a in (np.full(7, 32), np.full(7, 0)):
            world.step(a)
            q = world.joint_states()[0]
            assert np.all(q >= world.lower - 0.01) and np.all(q <= world.upper + 0.01)


@pytest.mark.parametrize("motion", MOTIONS)
def test_random_commands_from_p0_succeed_now_and_then(motion):
    # The learner starts from random exploration (section II): it must find the goal from
    # the grasp-ready pose now and then, but not nearly always (5 to 10 % of episodes).
    w = ArmWorld(ArmConfig(motion=motion), seed=3)
    rng = np.random.default_rng(3)
    try:
        wins = 0
        for _ in range(60):
            w.reset(options={"progress": 0})
            for _ in range(10):
                _, _, terminated, truncated, _ = w.step(rng.integers(0, 33, 7))
                if terminated or truncated:
                    break
            wins += int(terminated)
        assert 1 <= wins <= 15
    finally:
        w.close()


def test_truncated_after_ten_moves(world):
    world.reset(seed=5, options={"progress": 100})
    for k in range(1, 11):
        _, _, terminated, truncated, info = world.step(world.null_command)
        assert info["moves"] == k and not terminated and truncated == (k == 10)


def test_steps_move_joints_by_their_magnitude(world):
    world.reset(seed=6, options={"progress": 100})
    q0 = world.joint_states()[0]
    world.step(command(world, j0=20, j2=12, j5=17))
    dq = world.joint_states()[0] - q0
    want = world.magnitudes[[0, 2, 5], [20, 12, 17]]
    assert dq[[0, 2, 5]] == pytest.approx(want, abs=2e-3)
    assert np.abs(dq[[1, 3, 4]]).max() < 2e-3


# -- noise, carelessness, determinism ---------------------------------------------------------------


@pytest.mark.parametrize("motion", MOTIONS)
def test_careless_commands_are_executed_as_one(motion):
    w = ArmWorld(ArmConfig(motion=motion, careless_rate=1.0, command_noise=0.0), seed=0)
    try:
        w.reset(seed=0, options={"progress": 100})
        w.put_block([0.5, 0.45, 0.04])  # out of the way of the hand
        obs0 = w._observe()  # the block's marker has moved with it
        q0 = w.joint_states()[0]
        obs1, _, _, _, info1 = w.step(command(w, j0=20))
        assert info1["careless"] and info1["careless_with"] == "next" and info1["moves"] == 0
        assert np.array_equal(obs0, obs1) and np.allclose(w.joint_states()[0], q0, atol=1e-6)
        _, _, _, _, info2 = w.step(command(w, j0=21))
        assert info2["careless"] and info2["careless_with"] == "previous" and info2["moves"] == 1
        moved = w.joint_states()[0][0] - q0[0]
        assert moved == pytest.approx(w.magnitudes[0, 20] + w.magnitudes[0, 21], abs=2e-3)
    finally:
        w.close()


@pytest.mark.parametrize("motion", MOTIONS)
def test_command_noise_perturbs_steps(motion):
    w = ArmWorld(ArmConfig(motion=motion, careless_rate=0.0, command_noise=0.1), seed=0)
    try:
        moved = []
        for seed in range(3):
            w.reset(seed=seed, options={"progress": 100})
            w.put_block([0.5, 0.45, 0.04])  # out of the way of the hand
            q0 = w.joint_states()[0][0]
            w.step(command(w, j0=28))
            moved.append(w.joint_states()[0][0] - q0)
        assert np.std(moved) > 1e-3 and np.mean(moved) == pytest.approx(w.magnitudes[0, 28], rel=0.3)
    finally:
        w.close()


def _episode(w, seed, progress, actions):
    obs, info = w.reset(seed=seed, options={"progress": progress})
    out = [obs]
    for a in actions:
        obs, _, terminated, truncated, _ = w.step(a)
        out.append(obs)
        if terminated or truncated:
            break
    return np.array(out), info


@pytest.mark.parametrize("motion", MOTIONS)
def test_same_seed_same_states_in_fresh_and_used_worlds(motion):
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 33, (10, 7))
    a, b = ArmWorld(ArmConfig(motion=motion), seed=0), ArmWorld(ArmConfig(motion=motion), seed=0)
    try:
        first, _ = _episode(a, 11, 60, actions)
        for s in range(2):  # b has a history
            _episode(b, s, 90, rng.integers(0, 33, (10, 7)))
        again, _ = _episode(b, 11, 60, actions)
        assert np.array_equal(first, again)
        assert np.array_equal(a.block_pose()[0], b.block_pose()[0])
        other, _ = _episode(a, 12, 60, actions)
        assert not np.array_equal(first, other)
    finally:
        a.close()
        b.close()


# -- task resets and the curriculum ----------------------------------------------------------------


def test_start_at_p0_is_the_grasp_ready_pose(world):
    starts = []
    for seed in range(3):
        obs, info = world.reset(seed=seed, options={"progress": 0})
        assert info["start_fraction"] == 0.0 and info["progress"] == 0.0
        starts.append(obs)
    assert all(np.array_equal(starts[0], s) for s in starts)
    tcp, block = world.tcp_position(), world.block_pose()[0]
    assert np.linalg.norm(tcp[:2] - block[:2]) < 0.002 and abs(tcp[2] - world.config.grasp_height) < 0.002


def test_start_distribution_follows_progress(world):
    fractions, offsets, jitters = [], [], []
    nominal = np.asarray(world.config.block_xy)
    for seed in range(40):
        _, info = world.reset(seed=100 + seed, options={"progress": 50})
        fractions.append(info["start_fraction"])
        offsets.append(world.block_pose()[0][:2] - nominal)
        path = world.start_path(world.block_xy)
        jitters.append(world.joint_states()[0][:6] - world.along(path, info["start_fraction"])[:6])
    fractions, offsets, jitters = np.array(fractions), np.array(offsets), np.array(jitters)
    assert fractions.min() >= 0 and fractions.max() <= 0.5 and 0.17 < fractions.mean() < 0.33
    assert np.abs(offsets).max() <= 0.1 + 1e-6 and np.abs(offsets).max() > 0.07
    assert np.abs(jitters).max() <= math.pi / 4000 * 0.5 + 1e-4
    # Further along the path is further from the block, up to the far pose at p = 100.
    _, info = world.reset(seed=7, options={"progress": 100})
    far = world.start_path(world.block_xy)[2]
    world._set_q(far)
    assert np.linalg.norm(world.tcp_position()[:2] - world.block_xy) > 0.3


def test_a_far_pose_in_the_block_frame_makes_the_same_last_leg_for_every_block():
    table, block = (ArmWorld(ArmConfig(far_frame=f, **QUIET), seed=0) for f in ("table", "block"))
    nominal = np.asarray(table.config.block_xy)
    try:
        for a, b in zip(table.start_path(nominal), block.start_path(nominal)):
            assert np.array_equal(a, b)  # the nominal block's path is the same in both frames
        legs = []
        for xy in ([0.3, 0.2], [0.7, -0.2], [0.55, 0.05]):
            ready, lifted, far = block.start_path(np.asarray(xy))
            assert np.array_equal(table.start_path(np.asarray(xy))[2], table.start_path(nominal)[2])
            assert not np.allclose(far, table.start_path(nominal)[2], atol=0.05)
            legs.append(far[:6] - lifted[:6])
            block._set_q(far)
            assert np.linalg.norm(block.tcp_position()[:2] - xy) > 0.3
            _, info = block.reset(seed=5, options={"progress": 100})
            assert info["start_fraction"] <= 1.0
        # the last leg of the start path is the same move for every block
        assert all(np.allclose(leg, legs[0], atol=1e-9) for leg in legs)
    finally:
        table.close(), block.close()
    with pytest.raises(ValueError):
        ArmWorld(ArmConfig(far_frame="world"))


def test_progress_out_of_range_is_refused(world):
    with pytest.raises(ValueError):
        world.reset(options={"progress": 101})


# -- the plan view ---------------------------------------------------------------------------------


def test_plan_view_kernel_matches_reference_and_rays(world):
    import pybullet as pb

    c, view = world._client, world.vision
    world.reset(seed=8, options={"progress": 80})
    world.step(np.array([20, 22, 12, 16, 25, 10, 16]))
    labels = view.capture(c)
    ref, _ = view.capture_reference(c)
    assert np.array_equal(labels, ref)
    frm = np.c_[view.pixel_x.ravel(), view.pixel_y.ravel(), np.full(2500, 3.0)]
    to = frm.copy()
    to[:, 2] = -1.0
    hits = np.array([r[0] for r in c.rayTestBatch(frm.tolist(), to.tolist())]).reshape(50, 50)
    mine, rays = np.isin(labels, [ARM, BLOCK]), np.isin(hits, [world.arm, world.block])
    assert (mine != rays).sum() <= max(0.03 * rays.sum(), 6)  # the same collision geometry, to the edge pixels
    vm, pm = view.tiny_renderer_matrices()
    seg = np.reshape(c.getCameraImage(50, 50, vm, pm, renderer=pb.ER_TINY_RENDERER)[4], (50, 50))
    tiny = np.isin(seg, [world.arm, world.block])
    # TinyRenderer draws the visual meshes, a little inside the collision hulls.
    assert (mine & tiny).sum() / (mine | tiny).sum() > 0.7
    assert (mine & tiny).sum() / tiny.sum() > 0.9


def test_stick_drawing_matches_reference_follows_the_links_and_shows_the_block(world):
    view = world.vision
    world.reset(seed=8, options={"progress": 80})
    world.step(np.array([20, 22, 12, 16, 25, 10, 16]))
    sticks = world.sticks()
    hull = view.capture(world._client)
    drawn = view.capture(world._client, sticks)
    armless = view.capture(world._client, np.zeros((0, 2, 3)))
    assert not (armless == ARM).any()
    assert np.array_equal(drawn, view.draw_sticks_reference(armless, sticks))
    near_hull = np.zeros_like(hull, dtype=bool)  # the hulls' arm pixels and their 4-neighbours
    arm = hull == ARM
    near_hull[:] = arm
    near_hull[1:] |= arm[:-1]
    near_hull[:-1] |= arm[1:]
    near_hull[:, 1:] |= arm[:, :-1]
    near_hull[:, :-1] |= arm[:, 1:]
    stick = drawn == ARM
    assert 0 < stick.sum() < arm.sum() / 3
    assert (stick & near_hull).sum() >= 0.9 * stick.sum()  # the lines run inside the links
    world.reset(seed=8, options={"progress": 0})  # the grasp-ready pose: the hand over the block
    assert (view.capture(world._client) == BLOCK).sum() == 0
    assert (view.capture(world._client, world.sticks()) == BLOCK).sum() >= 1


def test_block_marker_is_a_disc_about_the_block_seen_through_the_hand_and_a_turned_camera():
    w = ArmWorld(ArmConfig(block_marker=3.0, **QUIET), seed=0)
    try:
        obs, _ = w.reset(seed=8, options={"progress": 0})  # the hand over the block hides it
        plain = w.vision.capture(w._client)
        assert (plain == BLOCK).sum() == 0
        labels = w.plan_view()
        x, y = w.block_pose()[0][:2]
        pixel = 0.8 / 50
        inside = (w.vision.pixel_x - x) ** 2 + (w.vision.pixel_y - y) ** 2 <= (3.0 * pixel) ** 2
        assert 25 <= inside.sum() <= 32  # about pi * 3 ** 2
        assert np.array_equal(labels == BLOCK, inside)
        assert np.array_equal(labels[~inside], plain[~inside])  # the rest as the camera sees it
        assert np.array_equal(obs[:2500].reshape(50, 50)[inside], np.ones(inside.sum(), dtype=np.int8))
        w.set_faults([{"kind": "camera", "shift_x": 2 * pixel, "shift_y": 0.0, "rotation": 0.0}])
        moved = w.plan_view() == BLOCK  # the camera 2 pixels further out: the block 2 rows lower
        assert np.array_equal(moved, np.roll(inside, 2, axis=0))
    finally:
        w.close()
    with pytest.raises(ValueError, match="block_marker"):
        ArmWorld(ArmConfig(block_marker=-1.0))


def test_an_inverted_marker_turns_off_where_the_hand_is_over_it():
    w = ArmWorld(ArmConfig(block_marker=5.0, block_marker_mode="invert", **QUIET), seed=0)
    try:
        w.reset(seed=8, options={"progress": 0})  # the hand over the block
        plain = w.vision.capture(w._client)
        labels = w.plan_view()
        x, y = w.block_pose()[0][:2]
        inside = (w.vision.pixel_x - x) ** 2 + (w.vision.pixel_y - y) ** 2 <= (5.0 * 0.8 / 50) ** 2
        seen = np.isin(plain, (ARM, BLOCK))
        assert (inside & seen).sum() > 10 and (inside & ~seen).sum() > 10  # the hand covers part of the disc
        assert np.array_equal(labels == BLOCK, inside & ~seen)  # the table in the disc is on
        assert not (labels[inside] == ARM).any()  # the arm in it is off
        assert np.array_equal(labels[~inside], plain[~inside])
    finally:
        w.close()
    with pytest.raises(ValueError, match="block_marker_mode"):
        ArmWorld(ArmConfig(block_marker=5.0, block_marker_mode="xor"))


def test_a_camera_without_the_arm_sees_the_block_alone():
    w = ArmWorld(ArmConfig(arm_drawing="none", block_marker=3.0, **QUIET), seed=0)
    try:
        obs, _ = w.reset(seed=8, options={"progress": 60})
        labels = w.plan_view()
        assert not (labels == ARM).any() and 25 <= (labels == BLOCK).sum() <= 32
        assert obs[:2500].sum() == (labels == BLOCK).sum()
        assert obs[2500:].sum() > 7 * 10  # the joints' bands tell the arm's pose
    finally:
        w.close()
    with pytest.raises(ValueError, match="arm_drawing"):
        ArmWorld(ArmConfig(arm_drawing="lines"))


def test_both_motions_draw_the_same_sticks():
    worlds = [ArmWorld(ArmConfig(motion=m, arm_drawing="stick", **QUIET), seed=0) for m in MOTIONS]
    try:
        for w in worlds:
            w.reset(seed=4, options={"progress": 60})
        assert np.allclose(worlds[0].sticks(), worlds[1].sticks(), atol=1e-6)
        assert np.array_equal(worlds[0].plan_view(), worlds[1].plan_view())
    finally:
        for w in worlds:
            w.close()


# -- faults ----------------------------------------------------------------------------------------


def test_faults_round_trip_as_plain_dicts():
    faults = [F.FrozenJoint(1), F.SensorFailure("joint3", "noisy", 0.2), F.CameraMisalignment(0.02, 0, 0.1),
              F.Obstruction((0.4, 0.1, 0.1), (0.05, 0.05, 0.1), True)]
    dicts = [F.to_dict(f) for f in faults]
    assert json.loads(json.dumps(dicts)) == dicts
    assert list(F.parse(dicts)) == faults
    for bad in ({"kind": "nope"}, {"kind": "sensor", "group": "goal"}, {"kind": "sensor", "group": "vision", "mode": "x"},
                {"kind": "frozen_joint", "joint": 9}, {"kind": "camera", "tilt": 1}):
        with pytest.raises(ValueError):
            F.parse([bad])


def test_frozen_joint_does_not_move(world):
    world.reset(seed=9, options={"progress": 100, "faults": [{"kind": "frozen_joint", "joint": 0}]})
    q0 = world.joint_states()[0]
    world.step(command(world, j0=30, j1=20))
    q1 = world.joint_states()[0]
    assert abs(q1[0] - q0[0]) < 2e-3 and abs(q1[1] - q0[1]) > 0.01
    world.set_faults([])  # at run time: the joint moves again
    world.step(command(world, j0=30))
    assert world.joint_states()[0][0] - q1[0] > 0.1
    world.reset(seed=9, options={"progress": 100, "faults": [F.FrozenJoint(2, position=-1.0)]})
    assert world.joint_states()[0][2] == pytest.approx(-1.0, abs=1e-6)
    world.step(command(world, j2=32))
    assert world.joint_states()[0][2] == pytest.approx(-1.0, abs=2e-3)
    world.reset(options={"faults": []})


def test_failed_sensor_groups(world):
    layout = world.layout
    clean, _ = world.reset(seed=10, options={"faults": []})
    off, _ = world.reset(seed=10, options={"faults": [F.SensorFailure("vision", "off")]})
    assert off[layout.slice("vision")].sum() == 0 and np.array_equal(off[2500:], clean[2500:])
    on, _ = world.reset(seed=10, options={"faults": [F.SensorFailure("joint1", "on")]})
    assert on[layout.slice("joint1")].sum() == 600 and np.array_equal(on[:2500], clean[:2500])
    noisy, _ = world.reset(seed=10, options={"faults": [F.SensorFailure("vision", "noisy", 0.1)]})
    flipped = (noisy[:2500] != clean[:2500]).mean()
    assert 0.05 < flipped < 0.15 and np.array_equal(noisy[2500:], clean[2500:])
    _, _, _, _, info = world.step(command(world, j6=CLOSE))  # the goal flag cannot fail
    assert info["goal"]
    world.set_faults([])


def test_misaligned_camera_shifts_and_rotates_the_view(world):
    clean, _ = world.reset(seed=11, options={"faults": []})
    pixel = world.config.view_size / 50
    shifted, _ = world.reset(seed=11, options={"faults": [F.CameraMisalignment(shift_x=-3 * pixel)]})
    a, b = clean[:2500].reshape(50, 50), shifted[:2500].reshape(50, 50)
    # The camera moved 3 pixels toward the robot: row i now sees what row i + 3 saw.
    assert (b[:-3] != a[3:]).sum() <= 2 and (b != a).sum() > 20
    turned, _ = world.reset(seed=11, options={"faults": [F.CameraMisalignment(rotation=math.pi / 2)]})
    # Turned a quarter counter-clockwise (seen from above): the picture turns clockwise.
    assert (turned[:2500].reshape(50, 50) != np.rot90(a, -1)).sum() <= 2
    world.set_faults([])


def test_obstruction_blocks_and_occludes(world):
    obstruction = F.Obstruction(position=(0.5, 0.0, 0.35), half_extents=(0.2, 0.2, 0.02))  # a lid over the block
    clean, _ = world.reset(seed=12, options={"faults": []})
    hidden, _ = world.reset(seed=12, options={"faults": [obstruction]})
    labels = world.vision.capture(world._client)
    assert (labels == OBSTRUCTION).sum() > 200
    assert hidden[:2500].sum() < clean[:2500].sum()  # what is under the lid is not seen
    # The forearm starts inside the lid: the physics pushes it out; the kinematic contact
    # model lets no link go deeper than it started.
    floor = -0.005 if world.config.motion == "dynamic" else penetration(world, world.arm, world._obstruction_body) - 0.002
    for _ in range(4):  # straight up: the hand is stopped by the lid
        world.step(command(world, j1=0, j3=16))
        assert penetration(world, world.arm, world._obstruction_body) > floor
    assert world.tcp_position()[2] < 0.35
    seen, _ = world.reset(seed=12, options={"faults": [{**F.to_dict(obstruction), "visible": True}]})
    assert seen[:2500].sum() > clean[:2500].sum()
    world.set_faults([])
    assert world._obstruction_body is None


# -- the tools -------------------------------------------------------------------------------------


def test_render_writes_frames_and_channel_pictures(tmp_path):
    from slearn.services.world import render

    args = types.SimpleNamespace(out=str(tmp_path), progress=0.0, moves=2, seed=0, policy="scripted",
                                 faults=None, width=160, height=120)
    assert render.main(args) == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert {"fig3.png", "frame_00.png", "frame_01.png", "channels_00.png", "channels_01.png"} <= names


def test_bench_prints_json_last(capsys):
    from slearn.services.bench import world as bench

    args = types.SimpleNamespace(moves=30, rounds=2, progress=0.0, seed=0, no_compare=True, json=True)
    assert bench.main(args) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    figures = json.loads(last)
    assert figures["channels"] == 4141 and figures["moves_per_s"] > 0 and figures["motion"] == "kinematic"
    assert {"physics_ms", "vision_ms", "encode_ms", "cpu_moves_per_s"} <= set(figures)
    assert set(figures["motions"]) == {"kinematic", "dynamic"}
    assert figures["motions"]["dynamic"]["physics_steps_per_move"] > 10
    assert figures["motions"]["kinematic"]["physics_steps_per_move"] == 0


def test_bench_sensors_tells_what_eq1_separates(capsys):
    from slearn.services.bench import sensors as bench

    assert bench.main(types.SimpleNamespace(variants="default,no-marker,window-0.6", json=True)) == 0
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["variants"]
    for r in figures.values():
        assert r["active"] > 0 and all(0.0 <= v <= 1.0 for part in ("lifted", "block_moved") for v in r[part].values())
        lifted = list(r["lifted"].values())
        assert lifted == sorted(lifted, reverse=True)  # the higher the hand, the less alike
    # From the far pose the hulls fill the view, and the block as the camera sees it hardly
    # counts; the default's marker (5 pixels) tells blocks 5 cm apart; in the 0.6 m window
    # the arm is out of view there, and the block counts more than without the marker.
    far = {name: r["far_block_moved"]["5 cm"] for name, r in figures.items()}
    assert far["no-marker"] >= 0.93 > far["default"] and far["window-0.6"] < far["no-marker"]
    with pytest.raises(SystemExit, match="unknown variants"):
        bench.main(types.SimpleNamespace(variants="nope", json=False))
