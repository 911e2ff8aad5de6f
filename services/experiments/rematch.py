"""Executing each plan to its end (the paper) against re-matching at every move (PlannerConfig.rematch).

The paper's Planner, once it has a plan, "executes the sequence of commands contained in
that sequence" and judges the expectation at its end. The alternative re-matches the
newest state against the library at every move and switches when a better plan appears
(a dropped plan gets no outcome). Same World, seed, curriculum and budget for both.

Budget: 120,000 moves per variant on the arm world (about 11 minutes executing plans;
re-matching queries the library at every move, so it is slower), capped at 38 minutes in
all; each run gets half of the time left.
"""

from __future__ import annotations

from slearn.services.experiments.common import compare, per_variant

FULL = {"world": "arm", "moves": 120_000}
QUICK = {"world": "planar", "moves": 12_000}


def run(ctx) -> dict:
    runs = compare(ctx, {"execute": {"planner": {"rematch": False}, "name": "execute plans (paper)"},
                         "rematch": {"planner": {"rematch": True}, "name": "re-match every move"}},
                   "rematch.png", f"Plan execution against re-matching, {ctx.world} world (seed {ctx.seed})")
    e, m = runs["execute"], runs["rematch"]
    fr = {k: r["first_reach"] for k, r in runs.items()}
    return {"runs": runs, **per_variant(runs, final_p="p", max_p="max_p", first_reach="first_reach",
                                        moves_per_s="moves_per_s"),
            "headline": f"final p: execute {e['p']:.1f} (max {e['max_p']:.1f}, p 50 at {fr['execute']['50']}), "
                        f"rematch {m['p']:.1f} (max {m['max_p']:.1f}, p 50 at {fr['rematch']['50']})"}
