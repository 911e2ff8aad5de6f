"""Write PNG frames of an arm-world episode (the paper's Fig. 3) and pictures of its channels.

``slearn world render --out DIR --progress P --moves N --seed S --policy random|scripted``
runs one episode and writes, in DIR:

- ``frame_00.png`` ... : a perspective view of the scene after each move (TinyRenderer);
- ``fig3.png``: those frames side by side, as in the paper's Fig. 3;
- ``channels_00.png`` ... : what the learner sees at each move: the 50 x 50 plan view, one
  bar per joint group with its active channels, and the goal flag.

The random policy is the novice of Fig. 3a. The scripted policy steers each joint toward the
grasp-ready pose with the nearest step magnitude and then closes the gripper; it reads the
world's ground truth, which no learner gets, and only shows what a good reach looks like.
"""

from __future__ import annotations

import json
import os

import numpy as np

POLICIES = ("random", "scripted")
DESCENT_STEP = 0.08  # m: how far it goes down per move over the block


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="runs/render", help="directory to write the PNGs into (default %(default)s)")
    parser.add_argument("--progress", type=float, default=0.0, help="curriculum progress p in [0, 100] of the start")
    parser.add_argument("--moves", type=int, default=10, help="moves to run at most (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="world and policy seed (default %(default)s)")
    parser.add_argument("--policy", choices=POLICIES, default="scripted", help="who moves the arm (default %(default)s)")
    parser.add_argument("--faults", default=None, help='faults as JSON, e.g. \'[{"kind": "frozen_joint", "joint": 1}]\'')
    parser.add_argument("--width", type=int, default=480, help="frame width in pixels")
    parser.add_argument("--height", type=int, default=360, help="frame height in pixels")


def scripted_action(world, rng=None) -> np.ndarray:
    """Steer the hand over the block where it now is, then straight down in short steps to
    the grasp-ready height, then close. Far from the block it heads for the lifted pose of the
    start path; near it, for an IK pose above it. Each joint takes the step magnitude nearest
    to its error from the pose wanted."""
    cfg = world.config
    block_xy = world.block_pose()[0][:2]
    q, _, _ = world.joint_states()
    tcp = world.tcp_position()
    lateral = np.linalg.norm(tcp[:2] - block_xy)
    if lateral > 0.05:
        goal = world.start_path(block_xy)[1]
    else:
        # Over the block: go down; beside it: first up, clear of its top, and over.
        height = tcp[2] - DESCENT_STEP if lateral < 0.01 else max(tcp[2], cfg.grasp_height + 0.06)
        goal = world.ik([block_xy[0], block_xy[1], max(height, cfg.grasp_height)], q)
    err = goal - q
    action = np.argmin(np.abs(world.magnitudes - err[:, None]), axis=1)
    action[6] = world.null_command[6]
    if lateral < 0.01 and tcp[2] < cfg.grasp_height + 0.01:
        action[6] = 0  # the largest closing step
    return action


def random_action(world, rng) -> np.ndarray:
    return rng.integers(0, world.n_magnitudes, world.n_actuators)


def channel_figure(layout, obs: np.ndarray, title: str = ""):
    """A picture of one state by its layout alone: a square group (vision) as a grid, every
    other group as a bar of its channels with the active ones marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grids = [g for g in layout.groups if int(np.sqrt(g.size)) ** 2 == g.size and g.size > 100]
    bars = [g for g in layout.groups if g not in grids]
    fig = plt.figure(figsize=(10, 5.5))
    gs = fig.add_gridspec(max(len(bars), 1), 2, width_ratios=[1, 1.3], wspace=0.2, hspace=1.6)
    for g in grids[:1]:
        ax = fig.add_subplot(gs[:, 0])
        side = int(np.sqrt(g.size))
        ax.imshow(obs[g.offset : g.stop].reshape(side, side), cmap="Greys", vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(f"{g.name}: {int(obs[g.offset:g.stop].sum())} of {g.size} active", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel("robot side at the bottom; +x up, +y left", fontsize=7)
    for row, g in enumerate(bars):
        ax = fig.add_subplot(gs[row, 1])
        bits = obs[g.offset : g.stop]
        ax.imshow(bits[None, :], cmap="Greys", vmin=0, vmax=1, aspect="auto", interpolation="nearest")
        for c in np.flatnonzero(bits):
            ax.axvline(c, color="tab:red", lw=1.5)
        if g.size == 1:
            label = "ON" if bits[0] else "off"
        else:
            label = "active " + (", ".join(str(int(c)) for c in np.flatnonzero(bits)[:6]) or "none")
        ax.set_title(f"{g.name} ({g.size} channels): {label}", fontsize=8, loc="left")
        ax.set_yticks([])
        ax.set_xlim(-0.5, g.size - 0.5)
        ax.set_xticks([0, g.size - 1] if g.size > 1 else [])
        ax.tick_params(labelsize=6, length=2, pad=1)
    fig.suptitle(title, fontsize=10)
    return fig


def main(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from slearn.services.world.arm import ArmWorld

    os.makedirs(args.out, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    world = ArmWorld(seed=args.seed)
    try:
        options = {"progress": args.progress}
        if args.faults:
            options["faults"] = json.loads(args.faults)
        obs, info = world.reset(seed=args.seed, options=options)
        policy = scripted_action if args.policy == "scripted" else random_action
        frames, states, notes = [world.camera_image(args.width, args.height)], [obs], ["start"]
        for k in range(args.moves):
            obs, reward, terminated, truncated, info = world.step(policy(world, rng))
            frames.append(world.camera_image(args.width, args.height))
            states.append(obs)
            if info["careless_with"] == "next":
                note = "held: careless"
            else:
                note = f"move {info['moves']}" + (" (2 commands)" if info["careless"] else "")
            notes.append(note + (" GOAL" if info["goal"] else ""))
            if terminated or truncated:
                break
        for k, (frame, state, note) in enumerate(zip(frames, states, notes)):
            plt.imsave(os.path.join(args.out, f"frame_{k:02d}.png"), frame)
            fig = channel_figure(world.layout, state, f"{note}: {int(state.sum())} active channels, p = {args.progress:g}")
            fig.savefig(os.path.join(args.out, f"channels_{k:02d}.png"), dpi=90)
            plt.close(fig)
        cols = min(len(frames), 6)
        rows = (len(frames) + cols - 1) // cols
        fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.4 * rows), squeeze=False)
        for ax in axes.ravel():
            ax.axis("off")
        for ax, frame, note in zip(axes.ravel(), frames, notes):
            ax.imshow(frame)
            ax.set_title(note, fontsize=9)
        fig.suptitle(f"{args.policy} policy from p = {args.progress:g} (seed {args.seed})")
        fig.tight_layout()
        fig.savefig(os.path.join(args.out, "fig3.png"), dpi=90)
        plt.close(fig)
        print(f"wrote {len(frames)} frames and channel pictures to {args.out}; goal: {bool(info['goal'])}")
    finally:
        world.close()
    return 0
