"""S-Learning against the tabular Q-learning baseline: same world, curriculum, budget and seeds.

The paper sets S-Learning beside temporal-difference methods (section I.A). Both learners
run from nothing on the same World with the same seeds (World seed, then learner seed + 1,
as `slearn learn`), the same Eq. 2 curriculum and the same move budget; both progress
curves go on one plot. Q-learning (``shared/qlearning.py``) hashes states exactly, so a
state it has not seen has no values however similar it is to one it has.

Budget: 150,000 moves per learner (two runs of about 12-17 minutes each on the arm world),
capped at 38 minutes in all; each run gets half of the time.
"""

from __future__ import annotations

from slearn.services.experiments.common import compare

FULL = {"world": "arm", "moves": 150_000}
QUICK = {"world": "planar", "moves": 12_000}


def run(ctx) -> dict:
    runs = compare(ctx, {"slearn": {"learner": "slearn", "name": "S-Learning"},
                         "qlearn": {"learner": "qlearn", "name": "Q-learning"}},
                   "baseline.png", f"S-Learning against Q-learning on the {ctx.world} world (seed {ctx.seed})")
    s, q = runs["slearn"], runs["qlearn"]
    return {"runs": runs,
            "final_p": {k: r["p"] for k, r in runs.items()},
            "max_p": {k: r["max_p"] for k, r in runs.items()},
            "success_per_move": {k: r["successes"] / max(r["moves"], 1) for k, r in runs.items()},
            "headline": f"final p: S-Learning {s['p']:.1f} (max {s['max_p']:.1f}), Q-learning {q['p']:.1f} "
                        f"(max {q['max_p']:.1f}) after {s['moves']:,} / {q['moves']:,} moves"}
