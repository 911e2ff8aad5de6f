"""Robustness (the paper's title and section I): each World fault in turn, from trained learners.

"Robot responders would be robust to failed sensors, frozen actuators, misaligned cameras,
and joint obstructions." Both learners train on the grasp from nothing (same World, seeds,
curriculum, budget). Then, for each fault, a copy of each trained learner (library or
Q-table) is measured at a fixed progress (the lower of the two final p): success rate
over ``before`` moves without the fault; the fault goes in (``world.set_faults``); success
rate over the first ``before`` moves with it ("right after"), and the moves until the
curriculum's threshold (5 successes in the last 100 moves) is met again, up to ``recover``
moves. Both keep learning throughout, as they would in service.

The faults (``services/world/faults.py``): joint 2 (shoulder) frozen where each start puts
it; the vision sensor group failed (all 2500 pixels read 0); the camera knocked 3 cm and
3 degrees out of place; a post (6 x 4 x 20 cm, seen by the camera) standing 9 cm beside
the block, on the side the arm comes from.

Budget: 100,000 training moves per learner on the arm world (two runs of about 8-11
minutes), then per fault and learner at most 1,000 + 5,000 moves; about 25 minutes,
capped at 38.
"""

from __future__ import annotations

from services.experiments.common import clone_learner, eval_progress, phase, plot_panels, run_result, train
from services.world import faults as F

FULL = {"world": "arm", "moves": 100_000, "before": 1_000, "recover": 5_000}
QUICK = {"world": "arm", "moves": 1_000, "before": 100, "recover": 300}
FAULTS = {
    "frozen joint": F.FrozenJoint(joint=1),
    "failed sensor": F.SensorFailure(group="vision", mode="off"),
    "misaligned camera": F.CameraMisalignment(shift_x=0.03, shift_y=0.0, rotation=0.05),
    "obstruction": F.Obstruction(position=(0.5, -0.09, 0.1), half_extents=(0.03, 0.02, 0.1), visible=True),
}
NAMES = {"slearn": "S-Learning", "qlearn": "Q-learning"}


def run(ctx) -> dict:
    P = ctx.params
    if ctx.world != "arm":
        raise SystemExit("the robustness experiment needs the arm world (the planar world has no faults)")
    runners, training, results = {}, {}, {}
    try:
        for k, learner in enumerate(NAMES):
            runners[learner], summary = train(ctx, learner, share=0.35 if k == 0 else 0.55)
            training[learner] = run_result(runners[learner], summary)
        p = eval_progress(*training.values())
        per_case = (P["before"] + P["recover"])
        for i, (fname, fault) in enumerate(FAULTS.items()):
            results[fname] = {}
            for j, (name, runner) in enumerate(runners.items()):
                left = len(FAULTS) * len(runners) - (i * len(runners) + j)
                stop = ctx.stop_at(1.0 / left)
                learner = clone_learner(runner, seed=ctx.seed + 100 + i)
                runner.world.set_faults([])
                before = phase(runner, learner, P["before"], p, stop=stop)
                runner.world.set_faults([fault])
                after = phase(runner, learner, P["recover"], p, until_threshold=True, stop=stop, first=P["before"])
                runner.world.set_faults([])
                results[fname][name] = {
                    "before": before["success_rate"], "right_after": after["early_rate"],
                    "recovered_at": after["threshold_at"], "met_threshold_before": before["threshold_at"] is not None,
                    "moves_after": after["moves"], "before_phase": before, "after_phase": after}
                ctx.log(f"{fname}, {name}: {100 * before['success_rate']:.1f} -> {100 * after['early_rate']:.1f} "
                        f"per 100 moves, threshold again at {after['threshold_at']}")
    finally:
        for r in runners.values():
            r.close()
    groups = list(FAULTS)
    bars = {}
    for name in NAMES:
        bars[f"{NAMES[name]} before"] = [100 * results[f][name]["before"] for f in groups]
        bars[f"{NAMES[name]} after"] = [100 * results[f][name]["right_after"] for f in groups]
    plot_panels(ctx.out / "robustness.png", [
        {"title": f"successes per 100 moves at p = {p}, before and right after", "ylabel": "successes / 100 moves",
         "groups": groups, "bars": bars, "hlines": {"threshold": 5}},
        {"title": f"moves to 5 in 100 again (missing: not within {P['recover']:,})", "ylabel": "moves",
         "groups": groups, "bars": {NAMES[n]: [results[f][n]["recovered_at"] for f in groups] for n in NAMES}},
    ], title=f"Robustness to World faults, {ctx.world} world (seed {ctx.seed})")
    head = "; ".join(f"{f}: S {100 * r['slearn']['before']:.0f}->{100 * r['slearn']['right_after']:.0f} "
                     f"(back at {r['slearn']['recovered_at']}), Q {100 * r['qlearn']['before']:.0f}->"
                     f"{100 * r['qlearn']['right_after']:.0f} (back at {r['qlearn']['recovered_at']})"
                     for f, r in results.items())
    return {"training": training, "eval_progress": p, "faults": {f: F.to_dict(x) for f, x in FAULTS.items()},
            "results": results, "per_case_moves": per_case, "headline": head + " (successes per 100 moves)"}
