"""Replaying a plan that a stored failure predicts (the paper's way) against exploring instead (the default).

Plan selection demotes a candidate that a matching failure record predicts to fail from
the current state, but takes it when no other candidate is left (``shared/plans.py``).
On the arm world that is what holds p at 1-3 early on (docs/results.md, sections 1 and 3):
from a start a few centimetres above the grasp-ready pose the stored "close the gripper"
plans all match and all fail, and they are replayed again and again, so the random
exploration that would find the trails that lower the hand never happens.
``PlannerConfig.avoid_predicted_failures`` explores instead (not the paper's; the default
since docs/results.md, section 1e, measured it on five seeds). Same World, seed, curriculum
and budget for both.

Budget: 70,000 moves per variant on the arm world (Fig. 4's run of seed 0 left the
plateau after 42,000 moves); 10-11 minutes measured, capped at 38.
"""

from __future__ import annotations

from slearn.services.experiments.common import compare, per_variant

FULL = {"world": "arm", "moves": 70_000}
QUICK = {"world": "planar", "moves": 8_000}
VARIANTS = {
    "replay": {"planner": {"avoid_predicted_failures": False}, "name": "replay predicted failures (the paper's)"},
    "avoid": {"planner": {"avoid_predicted_failures": True}, "name": "explore instead (the default)"},
}


def run(ctx) -> dict:
    runs = compare(ctx, VARIANTS, "avoid-failures.png",
                   f"Predicted failures replayed or avoided, {ctx.world} world (seed {ctx.seed})")
    fr = {k: r["first_reach"] for k, r in runs.items()}
    head = ", ".join(f"{k}: p {r['p']:.1f} (max {r['max_p']:.1f}), p 25 at {fr[k]['25']}" for k, r in runs.items())
    return {"runs": runs, **per_variant(runs, final_p="p", max_p="max_p", first_reach="first_reach", library="library"),
            "headline": head}
