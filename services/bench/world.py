"""Moves per second of one arm world, and where a move's time goes (physics, vision, encoding).

``slearn bench world --moves N [--progress P] [--json]`` drives one ``ArmWorld`` in this
process with random commands (resetting at the goal and after 10 moves, as the paper does)
and prints moves/s, the cost split per move, the random policy's success rate per episode and
the mean number of active vision pixels. It then times, on a few states of the same scene,
the two ways of getting the plan view that this world does not use: a TinyRenderer
segmentation image and a 2500-ray ``rayTestBatch`` (``--no-compare`` skips them). With
``--json`` the last line of output is one JSON object with every figure.
"""

from __future__ import annotations

import json
import platform
import statistics
import time

import numpy as np


def add_arguments(parser) -> None:
    parser.add_argument("--moves", type=int, default=2000, help="moves to time (default %(default)s)")
    parser.add_argument("--progress", type=float, default=0.0, help="curriculum progress p of the starts (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="world and policy seed (default %(default)s)")
    parser.add_argument("--no-compare", action="store_true", help="skip timing TinyRenderer and rayTestBatch")
    parser.add_argument("--json", action="store_true", help="end with one JSON line of the figures")


def run(moves: int, progress: float = 0.0, seed: int = 0) -> dict:
    """Time ``moves`` random moves of one world; return the figures."""
    from slearn.services.world.arm import ArmWorld

    rng = np.random.default_rng(seed)
    world = ArmWorld(seed=seed)
    try:
        t0 = time.perf_counter()
        world.reset(options={"progress": progress})
        world.step(world.null_command)  # compiles the vision kernel, once per process
        warm = time.perf_counter() - t0
        for key in world.timings:
            world.timings[key] = 0.0
        world.counts.update(moves=0, physics_steps=0)
        episodes = successes = pixels = steps = 0
        world.reset(options={"progress": progress})
        start = time.perf_counter()
        while steps < moves:
            obs, _, terminated, truncated, _ = world.step(rng.integers(0, world.n_magnitudes, world.n_actuators))
            steps += 1
            pixels += int(obs[:2500].sum())
            if terminated or truncated:
                episodes += 1
                successes += int(terminated)
                world.reset(options={"progress": progress})
        wall = time.perf_counter() - start
        t = world.timings
        per = 1e3 / steps
        return {
            "world": world.name,
            "moves": steps,
            "progress": progress,
            "moves_per_s": steps / wall,
            "physics_ms": t["physics"] * per,
            "vision_ms": t["vision"] * per,
            "encode_ms": t["encode"] * per,
            "reset_ms": t["reset"] * per,
            "other_ms": (wall - sum(t.values())) * per,
            "physics_steps_per_move": world.counts["physics_steps"] / max(world.counts["moves"], 1),
            "episodes": episodes,
            "success_rate": successes / max(episodes, 1),
            "active_pixels": pixels / steps,
            "channels": world.layout.size,
            "warmup_s": warm,
        }
    finally:
        world.close()


def compare_vision(samples: int = 20, seed: int = 0) -> dict:
    """Median ms of this world's plan view against TinyRenderer and rayTestBatch, same states."""
    import pybullet as pb

    from slearn.services.world.arm import ArmWorld
    from slearn.services.world.vision import ARM, BLOCK

    rng = np.random.default_rng(seed)
    world = ArmWorld(seed=seed)
    try:
        c, view = world._client, world.vision
        world.reset(options={"progress": 100})
        ours, tiny, rays, agree = [], [], [], []
        for _ in range(samples):
            world.step(rng.integers(0, world.n_magnitudes, world.n_actuators))
            t0 = time.perf_counter()
            labels = view.capture(c)
            t1 = time.perf_counter()
            vm, pm = view.tiny_renderer_matrices()
            seg = np.reshape(c.getCameraImage(50, 50, vm, pm, renderer=pb.ER_TINY_RENDERER)[4], (50, 50))
            t2 = time.perf_counter()
            frm = np.c_[view.pixel_x.ravel(), view.pixel_y.ravel(), np.full(2500, 3.0)]
            to = frm.copy()
            to[:, 2] = -1.0
            c.rayTestBatch(frm.tolist(), to.tolist())
            t3 = time.perf_counter()
            ours.append(t1 - t0)
            tiny.append(t2 - t1)
            rays.append(t3 - t2)
            mine = np.isin(labels, [ARM, BLOCK])
            theirs = np.isin(seg, [world.arm, world.block])
            agree.append((mine & theirs).sum() / max((mine | theirs).sum(), 1))
        return {
            "vision_ours_ms": 1e3 * statistics.median(ours),
            "vision_tiny_renderer_ms": 1e3 * statistics.median(tiny),
            "vision_ray_batch_ms": 1e3 * statistics.median(rays),
            "vision_iou_tiny_renderer": float(np.mean(agree)),
        }
    finally:
        world.close()


def main(args) -> int:
    figures = run(args.moves, args.progress, args.seed)
    if not args.no_compare:
        figures.update(compare_vision(seed=args.seed))
    figures["machine"] = f"{platform.machine()} {platform.python_implementation()} {platform.python_version()}"
    f = figures
    print(f"arm world, {f['moves']} random moves from p = {f['progress']:g}: {f['moves_per_s']:.0f} moves/s")
    print(f"  per move: physics {f['physics_ms']:.2f} ms ({f['physics_steps_per_move']:.1f} steps), "
          f"vision {f['vision_ms']:.2f} ms, encode {f['encode_ms']:.3f} ms, resets {f['reset_ms']:.2f} ms, "
          f"rest {f['other_ms']:.2f} ms")
    print(f"  random policy: {f['success_rate']:.1%} of {f['episodes']} episodes reach the goal; "
          f"{f['active_pixels']:.0f} active pixels per state; {f['channels']} channels")
    if "vision_ours_ms" in f:
        print(f"  plan view: ours {f['vision_ours_ms']:.2f} ms, TinyRenderer {f['vision_tiny_renderer_ms']:.1f} ms, "
              f"rayTestBatch {f['vision_ray_batch_ms']:.1f} ms; IoU with TinyRenderer {f['vision_iou_tiny_renderer']:.2f}")
    if args.json:
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in f.items()}))
    return 0
