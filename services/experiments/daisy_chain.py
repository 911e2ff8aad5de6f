"""Daisy-chaining library sequences (section II.B, beyond the paper): moves to p = 50 and 100 with and without.

With ``PlannerConfig.daisy_chain`` the Planner, when no single stored sequence leads from
the current state to the goal, searches the library as a graph (``shared/chaining.py``):
it follows sequences and jumps between them where a stored state matches another stored
state by Eq. 1, and executes the fewest-moves chain it finds. Same World, seed, curriculum
and budget with and without; the result counts the searches, the chains found and the
time they took.

Budget: 200,000 moves per variant on the arm world (about 18 minutes each at the ~190
moves/s measured for `slearn experiment fig4`, which reached p = 50 after 179,000 moves
with seed 0), capped at 38 minutes in all; each run gets half of the time left, so a
slower variant stops early and says so.
"""

from __future__ import annotations

import time
from contextlib import contextmanager

from slearn.services.experiments.common import compare, per_variant

FULL = {"world": "arm", "moves": 200_000}
QUICK = {"world": "planar", "moves": 12_000}


@contextmanager
def counted_chains():
    """Count the Planner's chain searches, the chains found, their jumps and their cost."""
    import slearn.shared.planner as planner_module

    original = planner_module.chain_plan
    stats = {"searches": 0, "found": 0, "jumps": 0, "moves": 0, "seconds": 0.0}

    def counting(*args, **kwargs):
        t0 = time.perf_counter()
        plan = original(*args, **kwargs)
        stats["seconds"] += time.perf_counter() - t0
        stats["searches"] += 1
        if plan is not None:
            stats["found"] += 1
            stats["jumps"] += plan.jumps
            stats["moves"] += plan.expected
        return plan

    planner_module.chain_plan = counting
    try:
        yield stats
    finally:
        planner_module.chain_plan = original


def run(ctx) -> dict:
    with counted_chains() as stats:
        runs = compare(ctx, {"single": {"planner": {"daisy_chain": False}, "name": "single sequences"},
                             "chained": {"planner": {"daisy_chain": True}, "name": "daisy-chained"}},
                       "daisy-chain.png", f"Daisy-chaining on the {ctx.world} world (seed {ctx.seed})")
    stats["ms_per_search"] = 1000 * stats["seconds"] / max(stats["searches"], 1)
    stats["mean_jumps"] = stats["jumps"] / max(stats["found"], 1)
    stats["mean_moves"] = stats["moves"] / max(stats["found"], 1)
    fr = {k: {m: r["first_reach"][m] for m in ("25", "50", "75", "100")} for k, r in runs.items()}
    return {"runs": runs, "chains": stats, "first_reach": fr,
            **per_variant(runs, final_p="p", max_p="max_p"),
            "headline": f"p 25 / 50 / 100 at {fr['single']['25']} / {fr['single']['50']} / {fr['single']['100']} "
                        f"moves without chaining, {fr['chained']['25']} / {fr['chained']['50']} / "
                        f"{fr['chained']['100']} with it; max p "
                        f"{runs['single']['max_p']:.1f} / {runs['chained']['max_p']:.1f}; {stats['found']:,} chains "
                        f"from {stats['searches']:,} searches ({stats['ms_per_search']:.2f} ms each)"}
