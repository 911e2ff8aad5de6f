"""Changing goals (section I.A, the dynamic TD problem): after the grasp, a goal the learners never had.

Every learner trains on the grasp from nothing (same World, seeds, curriculum, budget).
Then the Agent switches the goal to another previously visited state, expressed in raw
channels: one plan-view pixel of the table that the library's stored states show the arm
over (the most often visited one at least ``min_distance`` pixels from every pixel the arm
covers at 50 start poses, so a start does not already satisfy it). Each is measured at
the same fixed progress for ``phase_moves`` moves: moves to the first success, success
rate, and the move at which it meets the curriculum's threshold (5 successes in 100
moves), beside random commands on the same goal (the measure of how hard the new goal
is). Then the goal switches back to the grasp for another ``phase_moves`` moves. Every
learner goes on learning through both phases, as in service.

The learners (``--learners``, default slearn,qlearn,ppo):
  slearn   S-Learning, the paper's: the Engine's sequence library and the Planner. It judges
           its stored trails against the new goal at once (``GoalView``): a trail that
           passed over the pixel is a plan to it. A copy of the trained library with
           daisy-chaining (``PlannerConfig.daisy_chain``, section II.B) is measured on the
           new goal too (slearn_chain). Always run: the new goal comes from its library.
  qlearn   tabular Q-learning over the exact states, reward 1 at the goals. Its values are
           for the grasp; it must learn the new goal again, updating every move.
  ppo, a2c Stable-Baselines3's PPO and A2C (MlpPolicy, SB3's default settings; the
           ``baselines`` extra, else skipped and the result says so). In each phase the
           trained model goes on learning with SB3's own loop on the same World wrapped in
           Eq. 2 held at the phase's p; its reward is 1 when the Agent's goals (the new goal,
           then the grasp) are reached. PPO updates once per 2,048 moves, A2C every 5.
All are measured at S-Learning's final p, the start poses its stored trails come from: at
a lower p, from poses near the grasp, the trails lead to the block and away from any other
place, so there would be nothing to reuse.

Budget: 100,000 training moves per learner on the arm world, then 2 phases of 5,000 moves
per learner (and 3 more: slearn_chain, random); capped at 38 minutes. With
``--moves 60000`` and the default learners a seed took 7.4 to 17 minutes here, as the
load of other jobs varied (docs/results.md, section 4); S-Learning and Q-learning train
at 1,000-2,500 moves/s alone, and PPO sets the time:
`slearn learn --world arm --learner ppo --moves 3000` took 10-38 s here (80-290 moves/s
as the machine's load varied: 350-400 moves/s acting, 3-7 s per update of 2,048 moves),
10,000 moves 62 s (161 moves/s). A2C, which updates every 5 moves, ran at 65 moves/s
(2,000 moves in 31 s): its 100,000 moves take about 25 minutes, so with a2c give the
command `--minutes 70`. A run that cannot finish in its share of the cap stops early and
says so (``stopped_early``).
"""

from __future__ import annotations

import numpy as np

from slearn.services.experiments.common import (clone_learner, eval_progress, phase, pick_learners, plot_panels,
                                                 run_result, train, train_shares)
from slearn.services.experiments.seeds import DEFAULT_SUMMARY
from slearn.services.runner_serial import make_learner
from slearn.shared.goals import ChannelGoal, GoalSet

FULL = {"world": "arm", "moves": 100_000, "phase_moves": 5_000, "min_distance": 3}
QUICK = {"world": "planar", "moves": 6_000, "phase_moves": 1_500, "min_distance": 1}
SUMMARY = {**DEFAULT_SUMMARY, "phases.*.*.success_rate": "value", "phases.*.*.first_success": "reach"}
NAMES = {"slearn": "S-Learning", "slearn_chain": "S-Learning + chains", "qlearn": "Q-learning", "ppo": "PPO",
         "a2c": "A2C", "random": "random"}
LEARNERS = ("slearn", "qlearn", "ppo", "a2c")
DEFAULT_LEARNERS = ("slearn", "qlearn", "ppo")
EXTRA_FLAGS = ("learners",)


def region_goal(library, world, p: float, min_distance: float, starts: int = 50) -> tuple[ChannelGoal, dict]:
    """The new goal: the plan-view pixel that stored states show covered most often, among
    those at least ``min_distance`` pixels from every pixel covered at ``starts`` start poses."""
    layout = world.layout
    vision = layout["vision"]
    side = int(round(vision.size ** 0.5))
    rows = np.concatenate([seq.rows for seq in library.sequences.values()])
    bits = np.unpackbits(library.index.packed_rows()[rows], axis=1, count=layout.size)
    freq = bits[:, vision.offset : vision.stop].mean(axis=0).reshape(side, side)
    covered = np.zeros((side, side), bool)
    for _ in range(starts):
        obs, _ = world.reset(options={"progress": p})
        covered |= obs[vision.offset : vision.stop].reshape(side, side).astype(bool)
    ys, xs = np.nonzero(covered)
    grid_y, grid_x = np.mgrid[0:side, 0:side]
    dist = np.sqrt((grid_y[..., None] - ys) ** 2 + (grid_x[..., None] - xs) ** 2).min(axis=-1)
    for d in (min_distance, 2, 1):
        score = np.where((dist >= d) & ~covered, freq, 0.0)
        if score.max() > 0:
            break
    y, x = np.unravel_index(int(np.argmax(score)), score.shape)
    channel = vision.offset + int(y) * side + int(x)
    info = {"pixel": [int(y), int(x)], "channel": channel, "stored_state_fraction": float(freq[y, x]),
            "distance_from_start_pixels": float(dist[y, x]), "stored_states": int(len(rows))}
    return ChannelGoal((channel,), name=f"arm over plan-view pixel ({y}, {x})"), info


def add_arguments(p) -> None:
    p.add_argument("--learners", help="learners to train and measure, comma separated, of " + ", ".join(LEARNERS)
                   + f" (default: {','.join(DEFAULT_LEARNERS)}; ppo and a2c need the baselines extra, without "
                     "it they are skipped and the result says so; slearn is always needed: the new goal "
                     "comes from its library)")


def run(ctx) -> dict:
    P = ctx.params
    learners, skipped = pick_learners(getattr(ctx.args, "learners", None), LEARNERS, DEFAULT_LEARNERS)
    if "slearn" not in learners:
        raise SystemExit("changing-goals needs slearn among the learners: the new goal is chosen from its library")
    runners, training = {}, {}
    try:
        for learner, share in zip(learners, train_shares(len(learners))):
            runners[learner], summary = train(ctx, learner, share=share)
            training[learner] = run_result(runners[learner], summary)
        # Where S-Learning's library has trails from (its final p); the others are measured there
        # too: they must learn the new goal again in either case.
        p = eval_progress(training["slearn"])
        s_run = runners["slearn"]
        grasp = s_run.agent.goals
        goal, goal_info = region_goal(s_run.library, s_run.world, p, P["min_distance"])
        new = GoalSet([goal])
        ctx.log(f"new goal: {goal.name} (in {goal_info['stored_state_fraction']:.1%} of stored states), p {p}")
        chained = clone_learner(s_run, ctx.seed + 8, {"daisy_chain": True})  # before the library learns on
        r_run = runners.get("qlearn", s_run)
        measured = {"slearn": (s_run, s_run.learner), "slearn_chain": (s_run, chained),
                    **{n: (runners[n], runners[n].learner) for n in learners if n != "slearn"},
                    "random": (r_run, make_learner("random", r_run.world, r_run.agent, None, r_run.cfg, ctx.seed + 7))}
        # Every learner's reward on the new goal is its runner's Agent goals (SB3's too: CurriculumEnv).
        plan = [("new_goal", n) for n in measured] + [("grasp_again", n) for n in learners]
        phases = {"new_goal": {}, "grasp_again": {}}
        for k, (which, name) in enumerate(plan):
            runner, learner = measured[name]
            runner.agent.set_goals(new if which == "new_goal" else grasp)
            phases[which][name] = phase(runner, learner, P["phase_moves"], p, stop=ctx.stop_at(1.0 / (len(plan) - k)))
            runner.agent.set_goals(grasp)
        q_lib = {"slearn_library_after": s_run.library.stats()["success_sequences"]}
    finally:
        for r in runners.values():
            r.close()
    ng, ga = phases["new_goal"], phases["grasp_again"]
    order = list(ng)
    plot_panels(ctx.out / "changing-goals.png", [
        {"title": f"new goal ({goal.name}), p = {p}", "ylabel": "successes per 100 moves", "groups": [NAMES[n] for n in order],
         "bars": {"new goal": [100 * ng[n]["success_rate"] for n in order],
                  "grasp again": [100 * ga[n]["success_rate"] if n in ga else None for n in order]}},
        {"title": "moves to the first success on the new goal", "ylabel": "moves", "groups": [NAMES[n] for n in order],
         "bars": {"first success": [ng[n]["first_success"] or P["phase_moves"] for n in order],
                  "5 in 100 moves": [ng[n]["threshold_at"] or P["phase_moves"] for n in order]}},
    ], title=f"Changing goals on the {ctx.world} world (seed {ctx.seed}); a missing event is drawn at the phase length")
    head = "; ".join(f"{NAMES[n]}: first success at move {ng[n]['first_success']}, "
                     f"{100 * ng[n]['success_rate']:.1f} per 100 moves" for n in order)
    return {"training": training, "eval_progress": p, "goal": goal.to_dict(), "goal_choice": goal_info,
            "learners": learners, "skipped": skipped, "phases": phases, **q_lib, "headline": head}
