"""Robustness (the paper's title and section I): each World fault in turn, from trained learners.

"Robot responders would be robust to failed sensors, frozen actuators, misaligned cameras,
and joint obstructions." Every learner trains on the grasp from nothing (same World, seeds,
curriculum, budget). Then, for each fault, a copy of each trained learner (library,
Q-table or SB3 weights) is measured at a fixed progress (the lowest of the learners' final
p, one all of them trained at): success rate over ``before`` moves without the fault; the
fault goes in (``world.set_faults``); success rate over the first ``before`` moves with it
("right after"), and the moves until the curriculum's threshold (5 successes in the last
100 moves) is met again, up to ``recover`` moves. Every copy keeps learning throughout, as
it would in service. When S-Learning got further than that p (by 5 or more), it is measured
at its own final p as well.

The learners (``--learners``, default slearn,qlearn,ppo):
  slearn   S-Learning, the paper's: the Engine's sequence library and the Planner; its copy
           (a library snapshot) goes on ingesting every task.
  qlearn   tabular Q-learning over the exact states, reward 1 at the goal; its copy (the
           Q-table) goes on updating every move.
  ppo, a2c Stable-Baselines3's PPO and A2C (MlpPolicy, SB3's default settings; the
           ``baselines`` extra, else skipped and the result says so). The copy (the model
           saved to memory and loaded on the World) goes on learning with SB3's own loop on
           the World wrapped in Eq. 2 held at the fixed p. PPO updates once per 2,048 moves,
           so over 1,000 moves before a fault it only acts; A2C updates every 5 moves.

The faults (``services/world/faults.py``): joint 2 (shoulder) frozen where each start puts
it; the vision sensor group failed (all 2500 pixels read 0); the camera knocked 3 cm and
3 degrees out of place; a post (6 x 4 x 20 cm, seen by the camera) standing 9 cm beside
the block, on the side the arm comes from.

Budget: 100,000 training moves per learner on the arm world, then per fault and case at
most 1,000 + 5,000 moves; capped at 38 minutes. With ``--moves 60000`` and the default
learners a seed took 7.5 to 16.5 minutes here, as the load of other jobs varied
(docs/results.md, section 5); PPO's training, at about 160 moves/s on the arm, sets the
time. A2C trains at about 65 moves/s, 25 minutes for 100,000 moves: with a2c give the
command `--minutes 70` (the measurements: `slearn experiment changing-goals --help`). A run that cannot finish in its share of the
cap stops early and says so (``stopped_early``).
"""

from __future__ import annotations

from slearn.services.experiments.common import (clone_learner, eval_progress, phase, pick_learners, plot_panels,
                                                 run_result, train, train_shares)
from slearn.services.experiments.seeds import DEFAULT_SUMMARY
from slearn.services.world import faults as F

FULL = {"world": "arm", "moves": 100_000, "before": 1_000, "recover": 5_000}
QUICK = {"world": "arm", "moves": 1_000, "before": 100, "recover": 300}
SUMMARY = {**DEFAULT_SUMMARY, "results.*.*.before": "value", "results.*.*.right_after": "value",
           "results.*.*.recovered_at": "reach"}
FAULTS = {
    "frozen joint": F.FrozenJoint(joint=1),
    "failed sensor": F.SensorFailure(group="vision", mode="off"),
    "misaligned camera": F.CameraMisalignment(shift_x=0.03, shift_y=0.0, rotation=0.05),
    "obstruction": F.Obstruction(position=(0.5, -0.09, 0.1), half_extents=(0.03, 0.02, 0.1), visible=True),
}
NAMES = {"slearn": "S-Learning", "qlearn": "Q-learning", "ppo": "PPO", "a2c": "A2C", "slearn_own": "S-Learning"}
LEARNERS = ("slearn", "qlearn", "ppo", "a2c")
DEFAULT_LEARNERS = ("slearn", "qlearn", "ppo")
EXTRA_FLAGS = ("learners",)
COLORS = {"slearn": ("#9ecae1", "#08519c"), "qlearn": ("#fdae6b", "#a63603"), "slearn_own": ("#a1d99b", "#006d2c"),
          "ppo": ("#bcbddc", "#54278f"), "a2c": ("#d9d9d9", "#525252")}
"""Per case: its bar before the fault (light) and right after it (dark)."""


def add_arguments(p) -> None:
    p.add_argument("--learners", help="learners to train and measure, comma separated, of " + ", ".join(LEARNERS)
                   + f" (default: {','.join(DEFAULT_LEARNERS)}; ppo and a2c need the baselines extra, without "
                     "it they are skipped and the result says so)")


def run(ctx) -> dict:
    P = ctx.params
    if ctx.world != "arm":
        raise SystemExit("the robustness experiment needs the arm world (the planar world has no faults)")
    learners, skipped = pick_learners(getattr(ctx.args, "learners", None), LEARNERS, DEFAULT_LEARNERS)
    runners, training, results = {}, {}, {f: {} for f in FAULTS}
    try:
        for learner, share in zip(learners, train_shares(len(learners))):
            runners[learner], summary = train(ctx, learner, share=share)
            training[learner] = run_result(runners[learner], summary)
        p = eval_progress(*training.values())
        # Every learner at a progress all trained at; S-Learning also where it got to, if further.
        cases = {n: (runners[n], p) for n in learners}
        p_own = eval_progress(training["slearn"]) if "slearn" in training else p
        if p_own >= p + 5:
            cases["slearn_own"] = (runners["slearn"], p_own)
        n_cases = len(FAULTS) * len(cases)
        for i, (fname, fault) in enumerate(FAULTS.items()):
            for j, (case, (runner, at)) in enumerate(cases.items()):
                stop = ctx.stop_at(1.0 / (n_cases - i * len(cases) - j))
                results[fname][case] = measure(runner, fault, at, P, seed=ctx.seed + 100 + i, stop=stop)
                r = results[fname][case]
                ctx.log(f"{fname}, {case} at p {at}: {100 * r['before']:.1f} -> {100 * r['right_after']:.1f} "
                        f"per 100 moves, threshold again at {r['recovered_at']}")
    finally:
        for r in runners.values():
            r.close()
    progress = {c: a for c, (_, a) in cases.items()}
    plot(ctx.out / "robustness.png", results, progress, P["recover"], f"{ctx.world} world (seed {ctx.seed})")
    head = "; ".join(f"{f}: " + ", ".join(f"{c} {100 * r[c]['before']:.0f}->{100 * r[c]['right_after']:.0f} "
                                          f"(back at {r[c]['recovered_at']})" for c in cases)
                     for f, r in results.items())
    return {"training": training, "learners": learners, "skipped": skipped, "eval_progress": p, "cases": progress,
            "faults": {f: F.to_dict(x) for f, x in FAULTS.items()}, "results": results,
            "headline": head + " (successes per 100 moves; back at: moves to 5 in 100)"}


def plot(path, results: dict, cases: dict, recover: int, where: str):
    """Before and right after per fault, at the shared p and (if measured) at S-Learning's
    own p, in panels of their own (their rates differ tenfold), and the moves to recover.
    ``results`` and ``cases`` are the result's ``results`` and ``cases``."""
    groups = list(results)
    label = {c: f"{NAMES[c]} at p = {p}" for c, p in cases.items()}

    def rates(case_names):  # headroom above the bars for the legend
        bars, colors = {}, []
        for c in case_names:
            bars[f"{label[c]}, before"] = [100 * results[f][c]["before"] for f in groups]
            bars[f"{label[c]}, right after"] = [100 * results[f][c]["right_after"] for f in groups]
            colors += COLORS[c]
        top = max([5.0] + [v for vs in bars.values() for v in vs])
        return {"ylabel": "successes / 100 moves", "groups": groups, "bars": bars, "ylim": (0, 1.45 * top),
                "hlines": {"threshold": 5}, "colors": colors}

    shared = [c for c in cases if c != "slearn_own"]
    panels = [{"title": "before and over the first moves with the fault", **rates(shared)}]
    if "slearn_own" in cases:
        panels.append({"title": f"S-Learning at its own p = {cases['slearn_own']}", **rates(["slearn_own"])})
    panels.append({"title": f"moves to 5 in 100 again (none: not within {recover:,})", "ylabel": "moves",
                   "ylim": (0, 1.35 * recover),
                   "groups": groups, "bars": {label[c]: [results[f][c]["recovered_at"] for f in groups] for c in cases},
                   "colors": [COLORS[c][1] for c in cases]})
    plot_panels(path, panels, title=f"Robustness to World faults, {where}")


def measure(runner, fault, p: float, P: dict, seed: int, stop) -> dict:
    """One fault on a copy of a trained learner: before, right after, moves to the threshold."""
    learner = clone_learner(runner, seed=seed)
    runner.world.set_faults([])
    before = phase(runner, learner, P["before"], p, stop=stop)
    runner.world.set_faults([fault])
    try:
        after = phase(runner, learner, P["recover"], p, until_threshold=True, stop=stop, first=P["before"])
    finally:
        runner.world.set_faults([])
    return {"before": before["success_rate"], "right_after": after["early_rate"], "recovered_at": after["threshold_at"],
            "met_threshold_before": before["threshold_at"] is not None, "moves_after": after["moves"],
            "before_phase": before, "after_phase": after}
