"""The arm world's sensor and planner choices, each against the default: which of them lets Eq. 1 see the task.

The paper fixes Table I's channel counts and Eq. 1 at 0.93, and leaves open how the camera
draws the scene and how a joint position turns on its channels. Each variant here changes
one such choice (or one Planner rule) from the command's settings, everything else equal:
same seed, curriculum, budget, World motion. With ``--seeds`` every variant runs on every
seed, and the summary gives each variant's median and range of the moves to p = 25, 50,
75 and 100 and of its final p (docs/results.md, the ablation table).

Budget: 200,000 moves per variant, the arm world in the kinematic motion; ``--variants``
picks some of them (comma-separated names).
"""

from __future__ import annotations

from slearn.services.experiments.common import compare, per_variant

FULL = {"world": "arm", "moves": 200_000}
QUICK = {"world": "arm", "moves": 1_500}
EXTRA_FLAGS = ("variants",)

VARIANTS = {
    "default": {"name": "the settings as given"},
    "no-marker": {"world_config": {"block_marker": 0.0},
                  "name": "the block as the camera sees it, hidden under the hand (the default until 2026-12-24)"},
    "select-length": {"planner": {"select": "length"},
                      "name": "plans chosen by fewest moves to the goal first (the default until 2026-12-24)"},
    "no-guess": {"planner": {"guess": False},
                 "name": "random commands where a task's start matches nothing, no guess (the default until 2026-12-24)"},
    "window-0.6": {"world_config": {"view_size": 0.6},
                   "name": "a 0.6 m window: the arm leaves the view at the far pose, the block stays"},
    "stick": {"world_config": {"arm_drawing": "stick", "stick_radius": 1.5, "view_size": 0.65, "joint_code_width": 5},
              "name": "the arm as lines (3 px), 0.65 m window, 5-channel joint bands"},
    "joint-band-5": {"world_config": {"joint_code_width": 5}, "name": "5-channel joint bands"},
    "joint-band-21": {"world_config": {"joint_code_width": 21},
                      "name": "21-channel joint bands: the joints about a third of the active channels"},
    "joint-band-scaled": {"world_config": {"joint_code_width": (21, 11, 7, 7, 7, 3, 1)},
                          "name": "joint bands of one range fraction each (21 of joint 1's 600 channels, 1 of 40)"},
    "band-21-avoid": {"world_config": {"joint_code_width": 21}, "planner": {"avoid_predicted_failures": True},
                      "name": "21-channel joint bands, exploring instead of replaying a predicted failure"},
    "block-marker-3": {"world_config": {"block_marker": 3.0},
                       "name": "the block as a 3-pixel disc that the camera always sees (about 29 pixels)"},
    "block-marker-4": {"world_config": {"block_marker": 4.0},
                       "name": "the block as a 4-pixel disc that the camera always sees (about 49 pixels)"},
    "block-marker-5": {"world_config": {"block_marker": 5.0},
                       "name": "the block as a 5-pixel disc that the camera always sees (about 81 pixels)"},
    "block-marker-6": {"world_config": {"block_marker": 6.0},
                       "name": "the block as a 6-pixel disc that the camera always sees (about 113 pixels)"},
    "invert-marker-4": {"world_config": {"block_marker": 4.0, "block_marker_mode": "invert"},
                        "name": "the block as a 4-pixel disc drawn as a negative: the hand over it turns it off"},
    "invert-marker-5": {"world_config": {"block_marker": 5.0, "block_marker_mode": "invert"},
                        "name": "the block as a 5-pixel disc drawn as a negative: the hand over it turns it off"},
    "invert-marker-6": {"world_config": {"block_marker": 6.0, "block_marker_mode": "invert"},
                        "name": "the block as a 6-pixel disc drawn as a negative: the hand over it turns it off"},
    "armless-marker-2": {"world_config": {"arm_drawing": "none", "block_marker": 2.0},
                         "name": "a camera that sees no arm, the block as a 2-pixel disc (13 pixels)"},
    "armless-marker-3": {"world_config": {"arm_drawing": "none", "block_marker": 3.0},
                         "name": "a camera that sees no arm, the block as a 3-pixel disc (29 pixels)"},
    "avoid-failures": {"planner": {"avoid_predicted_failures": True}, "name": "explore instead of replaying a predicted failure"},
    "select-weight": {"planner": {"select": "weight"},
                      "name": "plans chosen by weight first, then fewest moves to the goal"},
    "select-similarity": {"planner": {"select": "similarity"},
                          "name": "plans chosen by Eq. 1 similarity first (the nearest stored case), then fewest moves"},
    "history-2": {"planner": {"history": 2}, "name": "a candidate must match the two most recent states, not the newest alone"},
    "sparse-explore": {"planner": {"explore_moving": 2 / 7}, "name": "random commands that move two joints on average"},
}


def add_arguments(p) -> None:
    p.add_argument("--variants", help=f"comma-separated variants to run (default: all of {', '.join(VARIANTS)})")


def run(ctx) -> dict:
    names = VARIANTS if not getattr(ctx.args, "variants", None) else ctx.args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"ablation: unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    runs = compare(ctx, {n: VARIANTS[n] for n in names}, "ablation.png",
                   f"Sensor and planner choices, {ctx.world} world (seed {ctx.seed})")
    head = "; ".join(f"{k}: p 25 at {r['first_reach']['25']}, p 50 at {r['first_reach']['50']}, "
                     f"final p {r['p']:.1f} (max {r['max_p']:.1f})" for k, r in runs.items())
    return {"runs": runs, **per_variant(runs, final_p="p", max_p="max_p", first_reach="first_reach"),
            "variants": {n: {k: v for k, v in VARIANTS[n].items() if k != "name"} for n in names},
            "headline": head}
