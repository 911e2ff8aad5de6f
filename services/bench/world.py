"""Moves per second of the arm world in both motions, and where a move's time goes.

``slearn bench world --moves N [--rounds R] [--progress P] [--json]`` drives one ``ArmWorld``
per motion (``kinematic``, the default, and ``dynamic``) in this process with random
commands, resetting at the goal and after 10 moves as the paper does, vision included. The
two worlds take turns: R rounds of N / R moves each, the order of the two swapped every
round, so that both see the same load on a shared machine; every figure is the median over
the rounds. Per motion it prints moves/s by the wall clock and per CPU second of this
process (what one process does when it has a core to itself), the cost split of a move
(physics or contact model, vision, encoding, resets, the rest), the random policy's success
rate per episode and the mean number of active vision pixels. It then times, on a few states
of the same scene, the two ways of getting the plan view that this world does not use: a
TinyRenderer segmentation image and a 2500-ray ``rayTestBatch`` (``--no-compare`` skips
them). With ``--json`` the last line of output is one JSON object with every figure: the
default motion's at the top level, each motion's under ``motions``.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time

import numpy as np

MOTIONS = ("kinematic", "dynamic")
PARTS = ("physics", "vision", "encode", "reset")


def add_arguments(parser) -> None:
    parser.add_argument("--moves", type=int, default=4000, help="moves to time per motion (default %(default)s)")
    parser.add_argument("--rounds", type=int, default=8, help="turns each motion takes (default %(default)s)")
    parser.add_argument("--progress", type=float, default=0.0, help="curriculum progress p of the starts (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="world and policy seed (default %(default)s)")
    parser.add_argument("--no-compare", action="store_true", help="skip timing TinyRenderer and rayTestBatch")
    parser.add_argument("--json", action="store_true", help="end with one JSON line of the figures")


class _Driver:
    """One world under random commands, timed in chunks."""

    def __init__(self, motion: str, progress: float, seed: int):
        from slearn.services.world.arm import ArmConfig, ArmWorld

        self.world = ArmWorld(ArmConfig(motion=motion), seed=seed)
        self.rng = np.random.default_rng(seed)
        self.progress = progress
        t0 = time.perf_counter()
        self.world.reset(options={"progress": progress})
        self.world.step(self.world.null_command)  # compiles the kernels, once per process
        self.warmup = time.perf_counter() - t0
        self.world.reset(options={"progress": progress})
        self.chunks: list[dict] = []
        self.episodes = self.successes = self.pixels = self.moves = 0

    def chunk(self, moves: int) -> None:
        w = self.world
        before = dict(w.timings)
        steps0, checks0 = w.counts["physics_steps"], w.counts["checks"]
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for _ in range(moves):
            obs, _, terminated, truncated, _ = w.step(self.rng.integers(0, w.n_magnitudes, w.n_actuators))
            self.pixels += int(obs[:2500].sum())
            if terminated or truncated:
                self.episodes += 1
                self.successes += int(terminated)
                w.reset(options={"progress": self.progress})
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        self.moves += moves
        parts = {k: w.timings[k] - before[k] for k in PARTS}
        self.chunks.append({"wall": wall, "cpu": cpu, "moves": moves, **parts,
                            "physics_steps": w.counts["physics_steps"] - steps0, "checks": w.counts["checks"] - checks0})

    def figures(self) -> dict:
        def med(f):
            return statistics.median(f(c) for c in self.chunks)

        per = {k: med(lambda c, k=k: c[k] / c["moves"] * 1e3) for k in PARTS}  # wall ms per move
        wall_ms = med(lambda c: c["wall"] / c["moves"] * 1e3)
        cpu_ms = med(lambda c: c["cpu"] / c["moves"] * 1e3)
        out = {
            "motion": self.world.config.motion,
            "moves": self.moves,
            "rounds": len(self.chunks),
            "moves_per_s": med(lambda c: c["moves"] / c["wall"]),
            "cpu_moves_per_s": med(lambda c: c["moves"] / c["cpu"]),
            "wall_ms": wall_ms,
            "cpu_ms": cpu_ms,
            **{f"{k}_ms": v for k, v in per.items()},
            "other_ms": max(wall_ms - sum(per.values()), 0.0),
            # The same split in CPU time: each part's share of the wall time, times the CPU time.
            **{f"{k}_cpu_ms": v / wall_ms * cpu_ms for k, v in per.items()},
            "physics_steps_per_move": med(lambda c: c["physics_steps"] / c["moves"]),
            "contact_checks_per_move": med(lambda c: c["checks"] / c["moves"]),
            "episodes": self.episodes,
            "success_rate": self.successes / max(self.episodes, 1),
            "active_pixels": self.pixels / max(self.moves, 1),
            "channels": self.world.layout.size,
            "warmup_s": self.warmup,
        }
        return out


def run(moves: int, progress: float = 0.0, seed: int = 0, rounds: int = 8, motions=MOTIONS) -> dict:
    """Time ``moves`` random moves of each motion in ``rounds`` alternating turns; return the
    figures (the first motion's at the top level, each one's under ``motions``)."""
    drivers = {m: _Driver(m, progress, seed) for m in motions}
    try:
        rounds = max(1, min(rounds, moves))
        for r in range(rounds):
            size = moves // rounds + (1 if r < moves % rounds else 0)
            order = list(motions) if r % 2 == 0 else list(motions)[::-1]
            for m in order:
                drivers[m].chunk(size)
        each = {m: d.figures() for m, d in drivers.items()}
    finally:
        for d in drivers.values():
            d.world.close()
    first = each[motions[0]]
    out = {"world": "arm", "progress": progress, **first, "motions": each}
    if len(motions) > 1:
        a, b = each[motions[0]], each[motions[1]]
        out[f"speedup_{motions[0]}_over_{motions[1]}"] = a["moves_per_s"] / b["moves_per_s"]
        out[f"cpu_speedup_{motions[0]}_over_{motions[1]}"] = a["cpu_moves_per_s"] / b["cpu_moves_per_s"]
    return out


def compare_vision(samples: int = 20, seed: int = 0) -> dict:
    """Median ms of this world's plan view against TinyRenderer and rayTestBatch, same states."""
    import pybullet as pb

    from slearn.services.world.arm import ArmWorld
    from slearn.services.world.vision import ARM, BLOCK

    rng = np.random.default_rng(seed)
    world = ArmWorld(seed=seed)
    try:
        world.reset(options={"progress": 100})
        ours, tiny, rays, agree = [], [], [], []
        for _ in range(samples):
            world.step(rng.integers(0, world.n_magnitudes, world.n_actuators))
            t0 = time.perf_counter()
            labels = world.plan_view()
            t1 = time.perf_counter()
            c, view = world._client, world.vision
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
    rounds = getattr(args, "rounds", 8)
    load = os.getloadavg()[0]
    figures = run(args.moves, args.progress, args.seed, rounds)
    if not args.no_compare:
        figures.update(compare_vision(seed=args.seed))
    figures["load_average"] = [load, os.getloadavg()[0]]  # at the start and the end
    figures["machine"] = f"{platform.machine()} {platform.python_implementation()} {platform.python_version()}"
    f = figures
    print(f"arm world, {f['moves']} random moves per motion from p = {f['progress']:g} in {f['rounds']} alternating "
          f"rounds (medians; load average {load:.1f} to {figures['load_average'][1]:.1f} on {os.cpu_count()} cores):")
    for m in f["motions"].values():
        steps = f"{m['physics_steps_per_move']:.1f} physics steps" if m["motion"] == "dynamic" else \
            f"{m['contact_checks_per_move']:.1f} poses checked"
        print(f"  {m['motion']}: {m['moves_per_s']:.0f} moves/s by the wall clock, {m['cpu_moves_per_s']:.0f} per CPU "
              f"second; per move (CPU ms): physics {m['physics_cpu_ms']:.3f} ({steps}), vision {m['vision_cpu_ms']:.3f}, "
              f"encode {m['encode_cpu_ms']:.3f}, resets {m['reset_cpu_ms']:.3f}, of {m['cpu_ms']:.3f}")
        print(f"    random policy: {m['success_rate']:.1%} of {m['episodes']} episodes reach the goal; "
              f"{m['active_pixels']:.0f} active pixels per state; {m['channels']} channels")
    for key in f:
        if key.startswith("speedup_"):
            print(f"  {key.replace('_', ' ')}: {f[key]:.1f} by the wall clock, {f['cpu_' + key]:.1f} per CPU second")
    if "vision_ours_ms" in f:
        print(f"  plan view: ours {f['vision_ours_ms']:.2f} ms, TinyRenderer {f['vision_tiny_renderer_ms']:.1f} ms, "
              f"rayTestBatch {f['vision_ray_batch_ms']:.1f} ms; IoU with TinyRenderer {f['vision_iou_tiny_renderer']:.2f}")
    if args.json:
        def rounded(v):
            if isinstance(v, float):
                return round(v, 4)
            if isinstance(v, dict):
                return {k: rounded(x) for k, x in v.items()}
            if isinstance(v, list):
                return [rounded(x) for x in v]
            return v

        print(json.dumps(rounded(f)))
    return 0
