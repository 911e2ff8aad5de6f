"""What Eq. 1 tells apart in the arm world's states, for each sensor choice.

The task needs three distinctions that the paper's sensors leave to their design (how the
camera draws the scene, how a joint turns on its channels): a hand some centimetres above
the grasp-ready pose is not ready to grasp; a block some centimetres elsewhere is another
task; and, from the far start pose (the same for every block), where the block is. For each
variant (the ablation experiment's sensor variants: ``services/experiments/ablation.py``),
this prints the active channels of the grasp-ready state and Eq. 1's similarity sigma to it
of the state with the hand lifted by 1, 2, 3 and 5 cm, of the grasp-ready state of a block
moved by 1, 2, 4 and 8 cm, of the far pose's state with its block moved by 2, 5 and 10
cm (against the far pose's with the block in place), and of the grasp-ready pose of the
nominal block with the block moved away from under the hand by 2, 5 and 10 cm (the hand
beside the block, not over it). A pair matches when sigma >= 0.93.

    slearn bench sensors --json
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from slearn.shared.similarity import DEFAULT_THRESHOLD, similarity

LIFTS = (0.01, 0.02, 0.03, 0.05)
TASKS = (0.01, 0.02, 0.04, 0.08)
FAR = (0.02, 0.05, 0.10)
DIRECTION = np.array([0.6, 0.8])
"""Where the block is moved to: a direction neither along a pixel row nor a column."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--variants", help="comma-separated ablation variants (default: every one that changes the World)")
    p.add_argument("--json", action="store_true", help="end the output with one line of JSON")


def sigma(a: np.ndarray, b: np.ndarray) -> float:
    """Eq. 1 of two dense observations."""
    return similarity(np.flatnonzero(a), np.flatnonzero(b))


def measure(world_config: dict) -> dict:
    from slearn.services.world.arm import ArmConfig, ArmWorld

    w = ArmWorld(ArmConfig(**world_config), seed=0)
    try:
        w.reset(seed=0, options={"progress": 0})
        nominal = np.asarray(w.config.block_xy, dtype=np.float64)

        def state(block_xy, pose: str = "ready", lift: float = 0.0, hand_xy=None) -> np.ndarray:
            w.put_block([*block_xy, w.config.block_size[2] / 2])
            w.motion.obstacles_changed()
            ready, _, far = w.start_path(np.asarray(block_xy if hand_xy is None else hand_xy))
            q = far if pose == "far" else ready
            if lift:
                q = w.ik(np.r_[block_xy, w.config.grasp_height + lift], ready)
            w.motion.place(q)
            return w._observe()

        s0, f0 = state(nominal), state(nominal, "far")
        return {
            "active": int(s0.sum()),
            "lifted": {f"{h * 100:g} cm": round(sigma(s0, state(nominal, lift=h)), 3) for h in LIFTS},
            "block_moved": {f"{d * 100:g} cm": round(sigma(s0, state(nominal + d * DIRECTION)), 3) for d in TASKS},
            "far_block_moved": {f"{d * 100:g} cm": round(sigma(f0, state(nominal + d * DIRECTION, "far")), 3) for d in FAR},
            "hand_beside_block": {f"{d * 100:g} cm": round(sigma(s0, state(nominal + d * DIRECTION, hand_xy=nominal)), 3)
                                  for d in FAR},
        }
    finally:
        w.close()


def main(args) -> int:
    from slearn.services.experiments.ablation import VARIANTS

    names = args.variants.split(",") if args.variants else \
        ["default"] + [n for n, v in VARIANTS.items() if "world_config" in v]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"bench sensors: unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    out = {"threshold": DEFAULT_THRESHOLD, "variants": {}}
    for name in names:
        r = out["variants"][name] = {"world_config": VARIANTS[name].get("world_config", {}),
                                     **measure(VARIANTS[name].get("world_config", {}))}
        cells = [f"{k} {v:.2f}" for part in ("lifted", "block_moved", "far_block_moved", "hand_beside_block")
                 for k, v in r[part].items()]
        print(f"{name:16s} active {r['active']:4d} | lifted " + " ".join(cells[:4]) + " | block moved "
              + " ".join(cells[4:8]) + " | far, block moved " + " ".join(cells[8:11])
              + " | hand beside block " + " ".join(cells[11:]), flush=True)
    if args.json:
        print(json.dumps(out))
    return 0
