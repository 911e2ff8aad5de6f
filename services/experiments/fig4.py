"""Fig. 4 of the paper: progress p against moves, one worker on the arm world, empty library.

The paper's curriculum (Eq. 2: n_t = 5, alpha = 0.0025, starts drawn from [0, p]) and
parameters (Eq. 1 at 0.93, N = 7, 33 step magnitudes, resets after 10 moves), one World,
one Planner, one library, from nothing. It reports the moves at which p first reaches 25,
50, 75 and 100 (or the p reached within the budget) beside the paper's ~280,000 moves to
p = 100.

With ``--seeds``, ``fig4.png`` draws every seed's curve (thin) and their median (thick: the
median of p over the seeds at common move points, up to the shortest run's end) and a
vertical line at the paper's 280,000 moves (named in the title instead when the runs end
before a tenth of that); ``fig4-seeds.json`` lists each seed's milestones and their median
and range, and each seed's task attempts and successes by where along the start path they
began (over the whole run and its last 100,000 moves), which a second panel of
``fig4.png`` draws: where the successes stop is what caps p.

Budget: 300,000 moves (the arm world in the kinematic motion makes 700-1,300 moves/s with
its Planner in one process here, so this is about 4-7 minutes a seed), capped at 38
minutes of wall time.
"""

from __future__ import annotations

import json
from pathlib import Path

from slearn.services.experiments.common import (MARKS, PAPER_MOVES_TO_100, json_default, median_curve, plot_panels,
                                                run_result, train)
from slearn.services.experiments.seeds import RUN_FIGURES
from slearn.shared.metrics import plot_progress

FULL = {"world": "arm", "moves": 300_000}
QUICK = {"world": "planar", "moves": 20_000}
SUMMARY = {**RUN_FIGURES, "moves_per_s": "value"}
RECORD = ("moves", "max_p", "p", "seconds", "moves_per_s")
"""A seed's figures in fig4-seeds.json, beside its seed, commit and first_reach."""


def milestones_text(res: dict) -> str:
    reached = [f"p {m} at {v:,} moves" for m, v in res["first_reach"].items() if v is not None]
    return (", ".join(reached) or "p 25 not reached") + f"; max p {res['max_p']:.1f}, final p {res['p']:.1f} " \
        f"after {res['moves']:,} moves"


def start_success(tally: dict) -> tuple[list[float], list[float]]:
    """Bin centres and successes per attempt in each bin over a run's last window of moves
    (``runner_serial.StartTally``); NaN where no attempt began."""
    edges, a, s = tally["bins"], tally["window_attempts"], tally["window_successes"]
    centres = [(lo + hi) / 2 for lo, hi in zip(edges, edges[1:])]
    return centres, [ok / n if n else float("nan") for ok, n in zip(s, a)]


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


def aggregate(out: Path, doc: dict) -> str:
    """Several seeds (``doc``: the multi-seed result): fig4-seeds.json, fig4.png, a headline."""
    ran = [r for r in doc["seeds"] if r["ok"]]
    records = [{"seed": r["seed"], "commit": r["commit"], "first_reach": r["results"]["first_reach"],
                **{k: r["results"][k] for k in RECORD}, "by_start_fraction": r["results"].get("by_start_fraction")}
               for r in ran]
    failed = [{k: r[k] for k in ("seed", "exit_code", "stderr_tail")} for r in doc["seeds"] if not r["ok"]]
    (out / "fig4-seeds.json").write_text(json.dumps(
        {"experiment": "fig4", "command": doc["command"], "settings": doc.get("settings"), "seeds": records,
         "failed": failed, "summary": doc["summary"], "paper_moves_to_100": PAPER_MOVES_TO_100},
        indent=1, default=json_default))
    curves = {r["seed"]: r["results"]["curve"] for r in ran}
    grid, median = median_curve([(c["moves"], c["p"]) for c in curves.values()])
    lines = {f"seed {s}": (c["moves"], c["p"]) for s, c in curves.items()}
    lines[f"median of {len(curves)} seeds"] = (grid, median)
    styles = {label: {"lw": 0.7, "alpha": 0.6} for label in lines}
    styles[f"median of {len(curves)} seeds"] = {"lw": 2.6, "color": "black"}
    # A quick run ends far before the paper's mark; its line would squeeze the curves to the left.
    paper = f"paper: p = 100 after {PAPER_MOVES_TO_100:,}"
    far = max(c["moves"][-1] for c in curves.values()) < PAPER_MOVES_TO_100 / 10
    panels = [{
        "title": f"Fig. 4 on the {ran[0]['results']['world']} world" + (f" ({paper} moves)" if far else ""),
        "xlabel": "moves", "ylabel": "progress p", "ylim": (0, 100), "lines": lines, "styles": styles,
        "vlines": {} if far else {paper: PAPER_MOVES_TO_100}}]
    tallies = {r["seed"]: r["by_start_fraction"] for r in records if r["by_start_fraction"]}
    if tallies:
        window = next(iter(tallies.values()))["window_moves"]
        panels.append({"title": f"where the attempts succeed (last {window:,} moves)", "marker": "o", "plain_x": True,
                       "xlabel": "start fraction along the start path", "ylabel": "successes per attempt",
                       "ylim": (0, 1), "lines": {f"seed {k}": start_success(t) for k, t in tallies.items()}})
    plot_panels(out / "fig4.png", panels)
    summary = doc["summary"]
    marks = []
    for m in MARKS:
        s = summary.get(f"first_reach.{m}")
        if s and s["reached"]:
            where = f"{s['median']:,.0f}" if s["median"] is not None else "none"
            marks.append(f"p {m} at median {where} moves ({s['min']:,} - {s['max']:,}, {s['reached']} of {s['n']} seeds)")
    mp = summary["max_p"]
    return (", ".join(marks) or "p 25 reached by no seed") + \
        f"; max p median {mp['median']:.1f} ({mp['min']:.1f} - {mp['max']:.1f})"
