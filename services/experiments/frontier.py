"""The frontier: where along the start path, and how far from the block's nominal place, a trained learner succeeds.

Fig. 4 gives p, a single number; when p stops rising this says why. Each variant (the
ablation's, ``--variants``) trains from nothing for the budget, then runs ``--episodes``
task attempts with the curriculum held at ``--hold`` (Eq. 2 with alpha = 0, so starts stay
drawn from [0, hold]) while it goes on learning, and counts, per bin of the start fraction
(how far along the path from grasp-ready through lifted to the far pose the start lay) and
per bin of the block's offset from its nominal place: the attempts, their success rate,
and how often a plan was found at the start itself (the start was familiar). The
*frontier* is the start fraction at which the success rate first falls below 25 %
(``lift_end``, where the path's straight lift ends and its turn toward the far pose begins,
is drawn beside it): starts
beyond it are lost attempts, and Eq. 2 settles where the starts inside it give n_t = 5
successes per 100 moves.

``--trace`` also writes every held attempt to ``VARIANT/attempts.jsonl``: its start fraction,
the block's offset, the commands, the plans replayed (sequence, offset in it, first and
last move, success) and, for a success, whether both fingers ended on the block. That is
how a learner's trick shows (docs/results.md, 1e, "The false grasp").

``--replay`` asks why a plan matched at the start failed. For every attempt with a plan at
its start, that plan's commands are replayed from the same start and block in a twin world
without command noise or carelessness: a failed plan whose replay grasps was right and the
noise undid it. For one whose replay fails too, block places on a 1 cm grid within
``SCAN`` of the real one are tried, nearest first, for the nearest where the replay would
have grasped: how far from this block the plan's own block lay. Each bin then reports
``replay_grasps`` (the share of its failed plans whose noise-free replay grasps) and
``miss`` (the median distance, m, to the nearest block place where it would have).

Budget: 150,000 training moves per variant, then 1,500 attempts at p = 60, the arm world
(about 3 minutes a variant on an idle core).
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from slearn.services.experiments.ablation import VARIANTS
from slearn.services.experiments.common import held, run_result, train
from slearn.services.runner_serial import run_episode
from slearn.shared.control import Control
from slearn.shared.metrics import save_figure

FULL = {"world": "arm", "moves": 150_000, "hold": 60.0, "episodes": 1_500}
QUICK = {"world": "arm", "moves": 1_500, "hold": 20.0, "episodes": 60}
EXTRA_FLAGS = ("variants", "hold", "episodes", "trace", "replay")
SUMMARY = {"runs.*.frontier": "value", "runs.*.held_success": "value", "runs.*.p": "value",
           "runs.*.first_reach.25": "reach", "runs.*.first_reach.50": "reach"}
FRACTION_BIN = 0.05
OFFSET_BINS = (0.0, 0.04, 0.08, 0.12, 0.2, 0.29)
"""Block offset bins, m (the largest offset at p = 100 is 20 cm in x and y: 0.28 m)."""
LOST = 0.25
"""A start-fraction bin whose success rate is below this is past the frontier."""
SCAN = 0.08
"""``--replay``: how far from the real block (m, in x and y) the block places tried reach."""


def add_arguments(p) -> None:
    p.add_argument("--variants", help=f"comma-separated variants (default: default; known: {', '.join(VARIANTS)})")
    p.add_argument("--hold", type=float, help="the p the attempts are held at (default: 60; --quick: 20)")
    p.add_argument("--episodes", type=int, help="attempts at the held p (default: 1,500; --quick: 60)")
    p.add_argument("--trace", action="store_true",
                   help="write every held attempt (start, block offset, commands, plans, the grasp) to "
                        "VARIANT/attempts.jsonl")
    p.add_argument("--replay", action="store_true",
                   help="replay each attempt's plan at the start without noise, and find the nearest block "
                        "place where it would have grasped (why plans fail)")


class Replayer:
    """The ``--replay`` twin: the World's arm without command noise or carelessness."""

    def __init__(self, world):
        from slearn.services.world.arm import ArmWorld

        self.world = ArmWorld(replace(world.config, command_noise=0.0, careless_rate=0.0), seed=0)
        self.world.reset()
        grid = np.round(np.arange(-SCAN, SCAN + 1e-9, 0.01), 3)
        places = np.array([(dx, dy) for dx in grid for dy in grid])
        self.places = places[np.argsort(np.hypot(*places.T), kind="stable")]

    def grasps(self, q7, block_xy, commands) -> bool:
        w = self.world
        w.start_at(q7, block_xy)
        return any(w.step(c)[2] for c in commands)

    def row(self, q7, block_xy, commands, success: bool) -> dict:
        quiet = self.grasps(q7, block_xy, commands)
        out = {"quiet": quiet}
        if not success and not quiet:
            hit = next((d for d in self.places[1:] if self.grasps(q7, block_xy + d, commands)), None)
            out["nearest"] = None if hit is None else [float(v) for v in hit]
        return out

    def close(self) -> None:
        self.world.close()


def attempts(runner, p: float, episodes: int, stop, trace: bool = False, replay: bool = False) -> list[dict]:
    """``episodes`` attempts at a fixed p by the trained learner, which goes on learning;
    with ``trace`` each row also holds the attempt's commands and plans, with ``replay`` what
    the noise-free replay of its plan at the start did (:class:`Replayer`)."""
    control = Control(runner.learner, held(runner, p))
    world, library, rows = runner.world, runner.library, []
    twin = Replayer(world) if replay else None
    for _ in range(episodes):
        if stop():
            break
        grasps = world.counts["goals_on_block"]
        step = run_episode(world, control)
        ep = step.episode
        if ep is not None and library is not None:
            library.ingest(ep)
        offset = np.asarray(world.block_xy) - np.asarray(world.config.block_xy)
        first = [o for o in (ep.plans if ep is not None else []) if o.start == 0]  # the plan at the start
        row = {"fraction": float(world.start_fraction), "offset": float(np.hypot(*offset)),
               "success": bool(step.reached), "plan_at_start": bool(first),
               "on_block": world.counts["goals_on_block"] > grasps}  # the world's own check of its goal
        if trace:
            row.update(block_offset=[round(float(v), 5) for v in offset],
                       commands=[] if ep is None else ep.commands.tolist(),
                       plans=[] if ep is None else [{"seq": o.seq_id, "offset": o.offset, "start": o.start,
                                                     "end": o.end, "success": o.success} for o in ep.plans])
        if twin is not None and first:
            o = first[0]
            row["replay"] = {"success": bool(o.success),
                             **twin.row(world.start_q, world.block_xy, ep.commands[o.start:o.end], o.success)}
        rows.append(row)
    if twin is not None:
        twin.close()
    return rows


def bins(rows: list[dict], key: str, edges) -> list[dict]:
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = [r for r in rows if lo <= r[key] < hi]
        out.append({"lo": round(float(lo), 4), "hi": round(float(hi), 4), "n": len(sel),
                    "success": float(np.mean([r["success"] for r in sel])) if sel else None,
                    "plan_at_start": float(np.mean([r["plan_at_start"] for r in sel])) if sel else None})
        failed = [r["replay"] for r in sel if "replay" in r and not r["replay"]["success"]]
        if failed:
            near = [np.hypot(*f["nearest"]) for f in failed if f.get("nearest")]
            out[-1].update(failed_plans=len(failed), replay_grasps=float(np.mean([f["quiet"] for f in failed])),
                           miss=float(np.median(near)) if near else None)
    return out


def frontier(by_fraction: list[dict]) -> float:
    """The start fraction where the success rate first falls below :data:`LOST`."""
    for b in by_fraction:
        if b["n"] and b["success"] < LOST:
            return b["lo"]
    return by_fraction[-1]["hi"] if by_fraction else 0.0


def lift_end(world) -> float:
    """The start fraction where the path's straight lift ends and its turn to the far pose
    begins, for the block in its nominal place."""
    seg = world.segment_lengths(world.start_path(np.asarray(world.config.block_xy)))
    return float(seg[0] / seg.sum())


def run(ctx) -> dict:
    args = ctx.args
    if ctx.world != "arm":
        raise SystemExit("frontier: the arm world only (its starts lie on a path)")
    names = (getattr(args, "variants", None) or "default").split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"frontier: unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    hold = float(ctx.params["hold"] if getattr(args, "hold", None) is None else args.hold)
    episodes = int(ctx.params["episodes"] if getattr(args, "episodes", None) is None else args.episodes)
    if not 0.0 < hold <= 100.0 or episodes < 1:
        raise SystemExit("frontier: --hold must be in (0, 100] and --episodes at least 1")
    edges = np.round(np.arange(0.0, hold / 100.0 + FRACTION_BIN / 2, FRACTION_BIN), 4)
    edges[-1] = hold / 100.0 + 1e-9
    trace, replay = bool(getattr(args, "trace", False)), bool(getattr(args, "replay", False))
    runs = {}
    for k, name in enumerate(names):
        kw = {key: v for key, v in VARIANTS[name].items() if key != "name"}
        runner, summary = train(ctx, label=name, share=0.8 / (len(names) - k), **kw)
        try:
            rows = attempts(runner, hold, episodes, ctx.stop_at(1.0 / (len(names) - k)), trace, replay)
            if trace:
                with open(ctx.out / name / "attempts.jsonl", "w") as f:
                    f.writelines(json.dumps(r) + "\n" for r in rows)
            by_fraction = bins(rows, "fraction", edges)
            runs[name] = {**run_result(runner, summary), "hold": hold, "held_episodes": len(rows),
                          "lift_end": lift_end(runner.world),
                          "held_success": float(np.mean([r["success"] for r in rows])) if rows else None,
                          "held_grasps": {"goals": sum(r["success"] for r in rows),
                                          "on_block": sum(r["on_block"] for r in rows)},
                          "frontier": frontier(by_fraction), "by_fraction": by_fraction,
                          "by_offset": bins(rows, "offset", OFFSET_BINS)}
        finally:
            runner.close()
        ctx.log(f"{name}: frontier at start fraction {runs[name]['frontier']}, "
                f"success {runs[name]['held_success']} at p {hold:g}")
    plot(ctx, runs, hold)
    head = "; ".join(f"{n}: frontier {r['frontier']:.2f}, success {r['held_success']:.2f} at p {hold:g}"
                     for n, r in runs.items() if r["held_success"] is not None)
    return {"runs": runs, "hold": hold, "episodes": episodes, "headline": head,
            "variants": {n: {k: v for k, v in VARIANTS[n].items() if k != "name"} for n in names}}


def plot(ctx, runs: dict, hold: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for k, (name, r) in enumerate(runs.items()):
        colour = f"C{k}"
        for ax, key in ((a, "by_fraction"), (b, "by_offset")):
            xs = [(x["lo"] + x["hi"]) / 2 for x in r[key] if x["n"]]
            ax.plot(xs, [x["success"] for x in r[key] if x["n"]], "-o", color=colour, label=f"{name}: success")
            ax.plot(xs, [x["plan_at_start"] for x in r[key] if x["n"]], "--", color=colour,
                    label=f"{name}: plan at the start")
        a.axvline(r["frontier"], color=colour, lw=0.8, ls=":")
    if runs:
        end = next(iter(runs.values()))["lift_end"]
        a.axvspan(0.0, end, color="0.9", zorder=0)
        a.text(end / 2, 1.0, "straight lift", ha="center", fontsize=7, color="0.4")
    a.set(xlabel="start fraction along the path (grasp-ready 0, far pose 1)", ylabel="share of attempts",
          title=f"held at p = {hold:g}: by start", ylim=(0, 1.05))
    b.set(xlabel="block offset from its nominal place, m", title="by block offset", ylim=(0, 1.05))
    a.legend(fontsize=7)
    fig.suptitle(f"The frontier after {ctx.moves:,} moves, {ctx.world} world, seed {ctx.seed}")
    save_figure(fig, ctx.out / "frontier.png")
