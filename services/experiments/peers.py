"""S-Learning beside its peers: Q-learning, PPO, A2C and random commands on outside tasks.

Every learner runs from nothing on each task with the same seeds (World seed, then learner
seed + 1), the same move budget and the same curriculum rule (Eq. 2 from its own
successes; held at p = 0 on the Gymnasium tasks, which take no progress). The tasks:
FrozenLake without and with slipping, CliffWalking and Taxi from Gymnasium's toy-text set
(``gym:<id>`` Worlds, the goal: the task ended with a positive reward, or on CliffWalking,
whose every move costs -1, simply the task ended: at its goal cell), and BECCA's own 1-D
grid task (``grid1d``); the paper's arm world too with ``--arm-moves N`` (``--tasks arm
--arm-moves N``: the arm alone). Per run: the success rate over the last 20 % of its
episodes and the moves per success over those episodes, then the mean and spread over the
seeds. PPO and A2C are Stable-Baselines3's with its default settings (the ``baselines``
extra; without it they are skipped and the result says so).

Each run also keeps p against moves (``curve``), the moves at which p first reached 25, 50,
75 and 100 (``first_reach``, null if never), its final and highest p, wall and CPU seconds,
moves per second of each, and ``memory``: ``learner_bytes``, what the learner learns into
(S-Learning's library: index, per-row and per-sequence arrays and the stored trails;
Q-learning's table with Python's own object sizes; PPO's and A2C's network parameters,
optimiser state and rollout buffer; 0 for random commands), and ``peak_rss_mb``, the
process's peak resident memory at the run's end, which counts every earlier run of the
same command too: ``learner_bytes`` is the figure to compare. The table gives, per task and
learner, the median over the seeds of each ``first_reach`` (a seed that never reached the
mark ranked last) and how many reached it. With the arm, ``peers-arm.png`` draws p against
moves, a colour per learner, each seed thin and their median thick.

Budget: 6,000 moves per run, 3 seeds, 5 tasks, 5 learners (75 runs), capped at 38 minutes
in all, each run getting a share of the time left in proportion to its budget
(``--task-moves`` gives some tasks budgets of their own). On these small tasks, with a core
to itself, PPO and A2C make 500-1,100 moves/s and the others 5,000-10,000, so the 75 runs
take about 6 minutes; a run that cannot finish in its share stops early and says so. 6,000
moves are 30 tasks of Taxi (200 moves each) or 60 of CliffWalking: too few to learn those
by any learner here; ``--task-moves taxi=40000,cliffwalking=40000`` gives them 200 and 400. On the
arm, the first 2,000 moves from nothing (seed 0, one core to itself) ran at about 1,600
moves/s for S-Learning, 2,600 for Q-learning, 460 for PPO, 240 for A2C and 2,700 for random
commands, plus 10-50 s of start-up per command; S-Learning slows as its library grows (150-230
moves/s over Fig. 4's 300,000 moves), and a loaded machine halves these or worse.
``--quick``: FrozenLake and the 1-D grid, 1,000 moves, one seed. ``--world`` is not used.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time

import numpy as np

from slearn.services.experiments.common import pick_learners, run_result
from slearn.services.experiments.seeds import RUN_FIGURES, summarise
from slearn.services.runner_serial import SB3_LEARNERS, make_runner
from slearn.shared.curriculum_env import EpisodeLog
from slearn.shared.qlearning import QLearner

TASKS = {
    "frozenlake": {"world": "gym:FrozenLake-v1", "world_config": {"env_kwargs": {"is_slippery": False}},
                   "name": "FrozenLake 4x4, no slipping"},
    "frozenlake-slippery": {"world": "gym:FrozenLake-v1", "world_config": {}, "name": "FrozenLake 4x4, slippery"},
    # Every CliffWalking move costs -1, the last one too: its goal is the end of the task.
    "cliffwalking": {"world": "gym:CliffWalking-v1", "world_config": {"goal": "terminated"},
                     "name": "CliffWalking (100 moves)"},
    "taxi": {"world": "gym:Taxi-v4", "world_config": {}, "name": "Taxi"},
    "grid1d": {"world": "grid1d", "world_config": {}, "name": "BECCA's 1-D grid"},
    "arm": {"world": "arm", "world_config": {}, "name": "the paper's arm"},
}
LEARNERS = ("slearn", "qlearn", "ppo", "a2c", "random")
NAMES = {"slearn": "S-Learning", "qlearn": "Q-learning", "ppo": "PPO", "a2c": "A2C", "random": "random"}
COLORS = {"slearn": "tab:blue", "qlearn": "tab:orange", "ppo": "tab:green", "a2c": "tab:red", "random": "tab:gray"}
"""One colour per learner in every plot of the comparison."""
REACH = {path: kind for path, kind in RUN_FIGURES.items() if kind == "reach"}
LATE = 0.2
"""The share of a run's last episodes its success rate is measured over."""

FULL = {"world": "tasks", "moves": 6_000, "seeds": 3,
        "tasks": ["frozenlake", "frozenlake-slippery", "cliffwalking", "taxi", "grid1d"]}
QUICK = {"world": "tasks", "moves": 1_000, "seeds": 1, "tasks": ["frozenlake", "grid1d"]}
SUMMARY = {"table.*.*.late_success_rate.mean": "value", "table.*.*.final_p.mean": "value",
           "table.*.*.max_p.mean": "value", "table.*.*.first_reach.*.median": "reach"}
EXTRA_FLAGS = ("tasks", "learners", "n_seeds", "arm_moves", "task_moves")


def add_arguments(p) -> None:
    p.add_argument("--tasks", help=f"tasks, comma separated, of {', '.join(TASKS)} "
                                   f"(default: {','.join(FULL['tasks'])}; --quick: {','.join(QUICK['tasks'])})")
    p.add_argument("--learners", help=f"learners, comma separated (default: {','.join(LEARNERS)})")
    p.add_argument("--n-seeds", type=int,
                   help="seeds per task and learner in this command: seed, seed + 1, ... (default: 3; --quick: 1)")
    p.add_argument("--arm-moves", type=int, help="also run every learner on the arm world for this many moves")
    p.add_argument("--task-moves", type=_budgets, metavar="TASK=N,...",
                   help="a move budget of its own for some tasks, e.g. taxi=40000,cliffwalking=40000 "
                        "(the others: --moves)")


def _budgets(text: str) -> dict[str, int]:
    try:
        pairs = [item.split("=") for item in text.split(",") if item.strip()]
        out = {k.strip(): int(v) for k, v in pairs}
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected TASK=MOVES,...: {text!r}") from None
    unknown = [k for k in out if k not in TASKS]
    if unknown or any(v < 1 for v in out.values()):
        raise argparse.ArgumentTypeError(f"unknown tasks {unknown} or a budget below 1 in {text!r}")
    return out


def late_figures(outcomes: list[tuple[int, bool]], share: float = LATE) -> dict:
    """Success rate and moves per success over the last ``share`` of the episodes."""
    late = outcomes[-max(1, round(len(outcomes) * share)):] if outcomes else []
    wins = sum(r for _, r in late)
    moves = sum(m for m, _ in late)
    return {"late_episodes": len(late), "late_success_rate": wins / len(late) if late else None,
            "late_moves_per_success": moves / wins if wins else None}


def one_run(ctx, task: str, learner: str, seed: int, moves: int, share: float) -> dict:
    spec = TASKS[task]
    world_config = {**(ctx.settings.world_config if spec["world"] == "arm" else {}), **spec["world_config"]}
    cfg = ctx.learn_config(world=spec["world"], learner=learner, moves=moves, seed=seed,
                           log_every=max(100, moves // 200), world_config=world_config)
    runner = make_runner(cfg, ctx.out / task / f"{learner}-seed{seed}", ctx.printer())
    if learner in SB3_LEARNERS:
        log = runner.env
    else:
        runner.world = log = EpisodeLog(runner.world, runner.agent)
    try:
        cpu = time.process_time()
        summary = runner.run(stop=ctx.stop_at(share))
        cpu = time.process_time() - cpu
        summary.update(budget=moves, stopped_early=summary["moves"] < moves)
        out = run_result(runner, summary)
        # On a shared machine wall time depends on the load; the process's CPU time much less.
        out.update(cpu_seconds=round(cpu, 3), moves_per_cpu_s=summary["moves"] / max(cpu, 1e-9))
        out["memory"] = {"learner_bytes": learner_bytes(runner), "peak_rss_mb": peak_rss_mb()}
    finally:
        runner.close()
    out.update(late_figures(log.outcomes))
    ctx.log(f"{task} {learner} seed {seed}: late success {out['late_success_rate']}, "
            f"{out['moves']:,} moves in {out['seconds']:.0f} s")
    return out


def learner_bytes(runner) -> int:
    """Bytes of what the learner learns into: S-Learning's library, Q-learning's table, PPO's or
    A2C's network, optimiser state and rollout buffer; random commands learn nothing (0)."""
    learner = runner.learner
    if runner.library is not None:
        return held_bytes(runner.library)
    if isinstance(learner, QLearner):
        return held_bytes(learner.q)
    return learner.nbytes() if hasattr(learner, "nbytes") else 0


def held_bytes(obj) -> int:
    """Bytes held by ``obj`` and what it refers to, each object once: a numpy array's buffer
    (capacity included), Python containers and scalars by ``sys.getsizeof``, this project's
    objects through their attributes; any other object (a module, a function, a random
    generator) by its own size only."""
    seen: set[int] = set()
    total, todo = 0, [obj]
    while todo:
        o = todo.pop()
        while isinstance(o, np.ndarray) and isinstance(o.base, np.ndarray):
            o = o.base  # a view: its buffer is its base's, counted once
        if id(o) in seen:
            continue
        seen.add(id(o))
        total += sys.getsizeof(o)
        if isinstance(o, np.ndarray):
            total += o.nbytes if o.base is not None else 0  # an owner's getsizeof has its buffer already
        elif isinstance(o, dict):
            todo += [*o.keys(), *o.values()]
        elif isinstance(o, (list, tuple, set, frozenset)):
            todo += list(o)
        elif type(o).__module__.startswith("slearn.") and hasattr(o, "__dict__"):
            todo.append(vars(o))
    return total


def peak_rss_mb() -> float:
    """The process's peak resident memory so far, in MiB (over every run it made, not this one's)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(peak / (2**20 if sys.platform == "darwin" else 2**10), 1)


def reach_summary(runs: list[dict]) -> dict:
    """Per mark, the moves to first reach it over the seeds: median (never reached ranked
    last), min, max, how many reached it, of how many."""
    got = summarise(runs, REACH)
    return {path.split(".", 1)[1]: got[path] for path in REACH if path in got}


def spread(values: list) -> dict:
    vals = [v for v in values if v is not None]
    if not vals:
        return {"mean": None, "min": None, "max": None, "n": 0}
    return {"mean": float(np.mean(vals)), "min": float(min(vals)), "max": float(max(vals)), "n": len(vals)}


def _list(text, default) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()] if text else list(default)


def run(ctx) -> dict:
    args = ctx.args
    tasks = _list(getattr(args, "tasks", None), ctx.params["tasks"])
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise SystemExit(f"unknown tasks {', '.join(unknown)}; known: {', '.join(TASKS)}")
    learners, skipped = pick_learners(getattr(args, "learners", None), LEARNERS, LEARNERS)
    n_seeds = getattr(args, "n_seeds", None) or ctx.params["seeds"]
    arm_moves = getattr(args, "arm_moves", None)
    budget = {t: ctx.moves for t in tasks if t != "arm"}
    if arm_moves or "arm" in tasks:
        budget["arm"] = arm_moves or ctx.moves
    budget.update({t: n for t, n in (getattr(args, "task_moves", None) or {}).items() if t in budget})
    seeds = [ctx.seed + k for k in range(n_seeds)]
    plan = [(t, k, s) for t in budget for k in learners for s in seeds]
    runs: dict = {t: {k: [] for k in learners} for t in budget}
    # Each run may use the time left in proportion to its budget among the runs still to go.
    for i, (task, learner, seed) in enumerate(plan):
        share = budget[task] / sum(budget[t] for t, _, _ in plan[i:])
        runs[task][learner].append(one_run(ctx, task, learner, seed, budget[task], share=share))
    table = {t: {k: {"late_success_rate": spread([r["late_success_rate"] for r in rs]),
                     "late_moves_per_success": spread([r["late_moves_per_success"] for r in rs]),
                     "final_p": spread([r["p"] for r in rs]),
                     "max_p": spread([r["max_p"] for r in rs]),
                     "first_reach": reach_summary(rs),
                     "seconds": spread([r["seconds"] for r in rs]),
                     "moves_per_s": spread([r["moves_per_s"] for r in rs]),
                     "moves_per_cpu_s": spread([r["moves_per_cpu_s"] for r in rs]),
                     "learner_bytes": spread([r["memory"]["learner_bytes"] for r in rs]),
                     "peak_rss_mb": spread([r["memory"]["peak_rss_mb"] for r in rs]),
                     "stopped_early": sum(r["stopped_early"] for r in rs)}
                 for k, rs in per.items()} for t, per in runs.items()}
    plot(ctx, table, tasks=list(budget), learners=learners, seeds=seeds)
    if "arm" in runs:
        plot_arm(ctx, runs["arm"], budget["arm"], seeds)
    head = "; ".join(f"{t}: " + ", ".join(f"{k} {_pct(v['late_success_rate']['mean'])}" for k, v in per.items())
                     for t, per in table.items())
    if "arm" in table:
        head += "; arm, highest p (mean): " + ", ".join(f"{k} {v['max_p']['mean']:.1f}" for k, v in table["arm"].items())
    return {"tasks": {t: TASKS[t] for t in budget}, "learners": learners, "skipped": skipped, "seeds": seeds,
            "moves": budget, "late_share": LATE, "table": table, "runs": runs,
            "headline": f"success over the last {LATE:.0%} of episodes: {head}"}


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.0f}%"


def plot(ctx, table: dict, tasks: list[str], learners: list[str], seeds: list[int]) -> None:
    from slearn.services.experiments.common import plot_panels

    def bars(field: str) -> dict:
        return {k: [table[t][k][field]["mean"] for t in tasks] for k in learners}

    colors = [COLORS[k] for k in learners]
    per_success = bars("late_moves_per_success")
    # No run with a late success (a short arm run): nothing to draw on a log axis.
    some = any(v for vs in per_success.values() for v in vs)
    plot_panels(ctx.out / "peers.png", [
        {"title": f"success rate, last {LATE:.0%} of episodes (mean of seeds)", "ylabel": "success rate",
         "groups": tasks, "bars": bars("late_success_rate"), "ylim": (0, 1.05), "colors": colors},
        {"title": "moves per success, same episodes", "ylabel": "moves (log)", "groups": tasks,
         "bars": per_success, "logy": some, "colors": colors},
    ], title=f"S-Learning and its peers, seeds {', '.join(map(str, seeds))}")


def plot_arm(ctx, per: dict[str, list[dict]], moves: int, seeds: list[int]) -> None:
    """``peers-arm.png``: p against moves on the arm, a colour per learner, each seed's run thin
    and the median over the seeds thick."""
    from slearn.services.experiments.common import median_curve, plot_panels

    lines, styles = {}, {}
    for learner, rs in per.items():
        color = COLORS[learner]
        for r in rs:
            label = f"_{learner} seed {r['seed']}"  # a leading underscore keeps it out of the legend
            lines[label] = (r["curve"]["moves"], r["curve"]["p"])
            styles[label] = {"lw": 0.7, "alpha": 0.5, "color": color}
        label = f"{NAMES[learner]}, median of {len(rs)} seeds" if len(rs) > 1 else NAMES[learner]
        lines[label] = median_curve([(r["curve"]["moves"], r["curve"]["p"]) for r in rs])
        styles[label] = {"lw": 2.4, "color": color}
    plot_panels(ctx.out / "peers-arm.png", [
        {"title": f"progress p against moves, {moves:,} per run", "xlabel": "moves",
         "ylabel": "progress p", "ylim": (0, 100), "lines": lines, "styles": styles}],
        title=f"S-Learning and its peers on the paper's arm, seed{'s' * (len(seeds) > 1)} {', '.join(map(str, seeds))}")
