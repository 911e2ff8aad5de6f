"""Fig. 4 of the paper: progress p against moves, one worker on the arm world, empty library.

The paper's curriculum (Eq. 2: n_t = 5, alpha = 0.0025, starts drawn from [0, p]) and
parameters (Eq. 1 at 0.93, N = 7, 33 step magnitudes, resets after 10 moves), one World,
one Planner, one library, from nothing. It reports the moves at which p first reaches 25,
50, 75 and 100 (or the p reached within the budget) beside the paper's ~280,000 moves to
p = 100.

Budget: 300,000 moves (the arm world makes 150-230 moves/s on one shared core, so this is
about 25-35 minutes), capped at 38 minutes of wall time.
"""

from __future__ import annotations

from slearn.services.experiments.common import PAPER_MOVES_TO_100, run_result, train
from slearn.shared.metrics import plot_progress

FULL = {"world": "arm", "moves": 300_000}
QUICK = {"world": "planar", "moves": 20_000}


def milestones_text(res: dict) -> str:
    reached = [f"p {m} at {v:,} moves" for m, v in res["first_reach"].items() if v is not None]
    return (", ".join(reached) or "p 25 not reached") + f"; max p {res['max_p']:.1f}, final p {res['p']:.1f} " \
        f"after {res['moves']:,} moves"


def run(ctx) -> dict:
    runner, summary = train(ctx, "slearn", label="slearn")
    try:
        res = run_result(runner, summary)
    finally:
        runner.close()
    plot_progress({"S-Learning": runner.metrics.rows}, ctx.out / "fig4.png",
                  title=f"Fig. 4: progress p against moves, S-Learning on the {ctx.world} world (seed {ctx.seed})")
    to100 = res["first_reach"]["100"]
    res["paper_moves_to_100"] = PAPER_MOVES_TO_100
    res["against_paper"] = (f"p = 100 after {to100:,} moves ({to100 / PAPER_MOVES_TO_100:.2f} x the paper's)"
                            if to100 is not None else
                            f"p = 100 not reached in {res['moves']:,} moves (paper: {PAPER_MOVES_TO_100:,}); "
                            f"max p {res['max_p']:.1f}")
    res["headline"] = milestones_text(res)
    return res
