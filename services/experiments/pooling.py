"""Pooling: 1, 2, 4 and 8 Worlds on one engine and one curriculum, p against total moves and wall time.

Real services as `slearn up` starts them (:func:`slearn.services.runner_parallel.run`): a
router, the Engine with the one library, M Planner processes and N World processes on
loopback. M is one per World up to the machine's cores (``--planners`` sets it): a Planner
process serves its Worlds one move at a time, so one Planner for two Worlds leaves a core
idle while it plans.
The curriculum is the pool's (``--scope pool``, the default): Eq. 2 runs once over every
World's moves, so N Worlds are one robot with N bodies and p can rise by 5 alpha per move
of the pool. Pooling works if N Worlds reach a given p in about the total moves one World
needs (efficiency moves(1) / moves(N) near 1) while the wall time falls with the Worlds
the cores can run. ``--scope world`` gives each World its own p (their mean is reported):
each p then rises by at most 5 alpha per move of its own World, so N Worlds need N times
the total moves for the same mean p whatever the library shares. On a 2-core machine
(shared with the router, engine and planner processes) more than 2 Worlds cannot run
faster than 2; the result says what they did.

The arm world runs in ``--motion kinematic`` (the paper's inertia-free arm, fast) by
default. Budget: 60,000 moves in all per configuration, capped at 38 minutes in all (each
configuration gets its share of the time left). Recorded per N: the moves and seconds to
p = 25, 50 and 100 and the efficiency at each.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from types import SimpleNamespace

from slearn.services.experiments.common import curve, first_reach, json_default, median_curve, plot_panels
from slearn.services.experiments.seeds import DEFAULT_SUMMARY, median_reach, spread
from slearn.shared.metrics import read_jsonl

FULL = {"world": "arm", "moves": 60_000, "workers": [1, 2, 4, 8]}
QUICK = {"world": "planar", "moves": 4_000, "workers": [1, 2]}
SUMMARY = {**DEFAULT_SUMMARY, "runs.*.moves_per_s": "value", "runs.*.moves_to.*": "reach"}
TARGETS = (1, 2, 5, 10, 25, 50, 75, 100)
MARKS = (25, 50, 100)
"""The p at which moves, seconds and efficiency are reported."""
AT_MOVES = (50_000, 100_000, 150_000)
P_WINDOW = 10_000
"""p at equal total moves: the mean p of the metrics rows in the last ``P_WINDOW`` moves up
to each of ``AT_MOVES`` (total moves of all Worlds). Where p hovers near a mark for long,
the moves to that mark swing with one crossing; the mean p over a window does not."""


def add_arguments(p) -> None:
    p.add_argument("--workers", type=lambda s: [int(x) for x in s.split(",")],
                   help="World counts to compare, comma separated (default: 1,2,4,8; --quick: 1,2)")
    p.add_argument("--scope", choices=("pool", "world"), default=None,
                   help="the curriculum: one for the pool (default) or one per World")
    p.add_argument("--motion", choices=("kinematic", "dynamic"), default=None,
                   help="the arm world's motion (default: kinematic)")
    p.add_argument("--planners", type=int, default=None,
                   help="Planner processes of each configuration, at most one per World (default: one per "
                        "World up to the CPU count)")


EXTRA_FLAGS = ("workers", "scope", "motion", "planners")


def planners_for(workers: int, asked: int | None) -> int:
    """The Planner processes a configuration of ``workers`` Worlds runs."""
    return max(1, min(workers, asked if asked else os.cpu_count() or 1))


def settings_file(ctx) -> str:
    """The settings every service of the runs gets: the command's ``--settings`` file as it
    is, or else one that sets the curriculum's scope and the arm's motion."""
    if ctx.settings_file:
        if getattr(ctx.args, "scope", None) or getattr(ctx.args, "motion", None):
            raise SystemExit("pooling: give --scope and --motion in the --settings file, not beside it")
        return ctx.settings_file
    scope = getattr(ctx.args, "scope", None) or "pool"
    text = f'[curriculum]\nscope = "{scope}"\n'
    if ctx.world == "arm":
        text += f'\n[world]\nmotion = "{getattr(ctx.args, "motion", None) or "kinematic"}"\n'
    path = ctx.out / "settings.toml"
    path.write_text(text)
    return str(path)


def run_cluster(ctx, workers: int, minutes: float, settings: str) -> dict:
    """One `slearn up` run with ``workers`` Worlds; its metrics and summary."""
    from slearn.services import runner_parallel

    out = ctx.out / f"workers-{workers}"
    planners = planners_for(workers, getattr(ctx.args, "planners", None))
    args = SimpleNamespace(world=ctx.world, workers=workers, planners=planners, moves=ctx.moves, minutes=minutes, port=0,
                           namespace=f"pool{workers}", seed=ctx.seed, settings=settings, rematch=False, out=str(out),
                           quiet=True)
    ctx.log(f"{workers} worker(s), {planners} planner(s): {ctx.moves:,} moves, at most {minutes:.1f} min")
    summary = runner_parallel.run(args, threading.Event())
    rows = read_jsonl(out / "metrics.jsonl")
    res = {k: summary.get(k) for k in ("moves", "seconds", "moves_per_s", "p", "p_workers", "library", "exit_codes")}
    res["workers"], res["planners"] = workers, planners
    res["pool"] = bool(rows and rows[-1].get("pool"))
    res["max_p"] = max((r["p"] for r in rows), default=0.0)
    res["moves_to"] = first_reach(rows, TARGETS, "moves")
    # The moves Eq. 2 had counted when p first reached a mark: the total moves above less those
    # whose episodes were still on their way to the Engine (its lag behind the Worlds).
    res["counted_moves_to"] = first_reach([r for r in rows if r.get("pool_moves") is not None], TARGETS,
                                          "pool_moves") if res["pool"] else None
    res["moves_per_worker_to"] = {t: (m if m is None else m / workers) for t, m in res["moves_to"].items()}
    res["seconds_to"] = first_reach(rows, TARGETS, "seconds")
    res["curve"] = curve(rows, ("moves", "seconds", "p", "success_rate", "library"))
    res["curve"]["moves_per_worker"] = [m / workers for m in res["curve"]["moves"]]
    res["library_workers"] = library_workers(out / "engine")
    ctx.log(f"{workers} worker(s): p {res['p']:.2f} (max {res['max_p']:.2f}) after {res['moves']:,} moves, "
            f"{res['seconds']:.0f} s, {res['moves_per_s']:.0f} moves/s")
    return res


def efficiency(runs: dict[str, dict], one: dict) -> dict[str, dict]:
    """Per N and mark: moves and seconds to reach it, and moves(1) / moves(N) (None where either never did)."""
    out = {}
    for n, r in runs.items():
        out[n] = {}
        for m in map(str, MARKS):
            moves, base = r["moves_to"][m], one["moves_to"][m]
            out[n][m] = {"moves": moves, "seconds": r["seconds_to"][m],
                         "efficiency": None if moves is None or base is None else base / max(moves, 1)}
            if r["counted_moves_to"] and one["counted_moves_to"]:
                counted, base = r["counted_moves_to"][m], one["counted_moves_to"][m]
                out[n][m]["counted_moves"] = counted
                out[n][m]["counted_efficiency"] = None if counted is None or base is None else base / max(counted, 1)
    return out


def p_near(curve: dict, at: int, window: int = P_WINDOW) -> float | None:
    """The mean p of a run's curve over total moves (at - window, at]; None if it never got to ``at``."""
    if not curve["moves"] or curve["moves"][-1] < at:
        return None
    ps = [p for m, p in zip(curve["moves"], curve["p"]) if at - window < m <= at]
    return sum(ps) / len(ps) if ps else None


def library_workers(data) -> dict[str, int]:
    """Sequences per contributing worker in the library the Engine saved."""
    from slearn.services.engine.journal import Journal

    snap, _ = Journal(data).load()
    counts: dict[str, int] = {}
    for seq in (snap or {}).get("sequences", []):
        counts[seq["worker"]] = counts.get(seq["worker"], 0) + 1
    return counts


def run(ctx) -> dict:
    import time

    counts = ctx.args.workers if getattr(ctx.args, "workers", None) else ctx.params["workers"]
    ctx.params["workers"] = counts
    settings = settings_file(ctx)
    runs = {}
    for k, n in enumerate(counts):
        left = (ctx.deadline - time.monotonic()) / 60.0 - 0.5
        runs[str(n)] = run_cluster(ctx, n, max(left / (len(counts) - k), 0.5), settings)
    one = runs[str(counts[0])]
    # The highest target every configuration reached: the one to compare them at.
    common = [t for t in TARGETS if all(r["moves_to"][str(t)] is not None for r in runs.values())]
    at = common[-1] if common else None
    ratios = {}
    if at is not None:
        for n, r in runs.items():
            ratios[n] = {"moves": r["moves_to"][str(at)] / max(one["moves_to"][str(at)], 1),
                         "seconds": r["seconds_to"][str(at)] / max(one["seconds_to"][str(at)], 1e-9)}
    lines = lambda x: {f"{n} worker{'s' if n != '1' else ''}": (r["curve"][x], r["curve"]["p"]) for n, r in runs.items()}
    plot_panels(ctx.out / "pooling.png", [
        {"title": "p against total moves", "xlabel": "moves (all workers)", "ylabel": "progress p",
         "lines": lines("moves")},
        {"title": "p against moves per worker", "xlabel": "moves / workers", "ylabel": "progress p",
         "lines": lines("moves_per_worker")},
        {"title": "p against wall time", "xlabel": "wall time (s)", "ylabel": "progress p",
         "lines": lines("seconds")},
    ], title=f"Pooling: Worlds sharing one engine, {ctx.world} world, curriculum per "
             f"{'pool' if one['pool'] else 'World'} (seed {ctx.seed})")
    head = ", ".join(f"{n}w: max p {r['max_p']:.1f}, {r['moves_per_s']:.0f} moves/s" for n, r in runs.items())
    if at is not None:
        head += f"; to p {at}: " + ", ".join(
            f"{n}w {runs[n]['moves_to'][str(at)]:,} moves / {runs[n]['seconds_to'][str(at)]:.0f} s" for n in runs)
    marks = efficiency(runs, one)
    head += "; efficiency moves(1)/moves(N) at p " + ", ".join(
        f"{m}: " + " ".join(f"{n}w {e[m]['efficiency']:.2f}" if e[m]["efficiency"] is not None else f"{n}w -"
                            for n, e in marks.items()) for m in map(str, MARKS))
    return {"runs": runs, "compare_at_p": at, "ratios_to_one_worker": ratios, "targets": list(TARGETS),
            "marks": marks, "scope": "pool" if one["pool"] else "world", "headline": head}


def never_worst(recs: list[dict], mark: str) -> tuple[float | None, float | None]:
    """The median efficiency and wall-time ratio to ``mark`` over the seeds whose one World
    reached it, a pool that never did counted as the worst of them (None when fewer than half
    of those pools reached it). Both rank by the ratio moves(N) / moves(1), seconds(N) /
    seconds(1), lower better: a "reach" median (``median_reach``)."""
    based = [r for r in recs if r[f"base_moves_to_{mark}"] is not None]
    moves = median_reach([None if r[f"efficiency_{mark}"] is None else 1.0 / r[f"efficiency_{mark}"] for r in based])
    wall = median_reach([r[f"wall_ratio_{mark}"] for r in based])
    return (None if not moves else 1.0 / moves), wall


def aggregate(out: Path, doc: dict) -> str:
    """Several seeds: pooling.json (per N and seed the moves and seconds to p = 25, 50, 100;
    per N the medians, the pooling efficiency and the wall-time ratio to one World), pooling.png."""
    ran = [r for r in doc["seeds"] if r["ok"]]
    seeds, by_n = [], {}
    for r in ran:
        runs = r["results"]["runs"]
        one = runs[min(runs, key=int)]
        for n, run in runs.items():
            rec = {"seed": r["seed"], "workers": int(n), "planners": run.get("planners"), "commit": r["commit"],
                   "moves": run["moves"], "seconds": run["seconds"], "moves_per_s": run["moves_per_s"],
                   "max_p": run["max_p"], "p": run["p"]}
            for m in map(str, MARKS):
                moves, base = run["moves_to"][m], one["moves_to"][m]
                secs, base_s = run["seconds_to"][m], one["seconds_to"][m]
                rec[f"moves_to_{m}"], rec[f"seconds_to_{m}"] = moves, secs
                rec[f"base_moves_to_{m}"] = base
                rec[f"efficiency_{m}"] = None if moves is None or base is None else base / max(moves, 1)
                rec[f"wall_ratio_{m}"] = None if secs is None or base_s is None else secs / max(base_s, 1e-9)
            for at in AT_MOVES:
                p, base = p_near(run["curve"], at), p_near(one["curve"], at)
                rec[f"p_at_{at}"] = p
                rec[f"p_ratio_{at}"] = None if p is None or not base else p / base
            seeds.append(rec)
            by_n.setdefault(n, []).append(rec)
    # Moves and seconds to a mark are reaches (a seed that never got there ranks last), the rest values.
    kind = lambda k: "reach" if k.startswith(("moves_to_", "seconds_to_")) else "value"
    summary = {n: {k: spread([rec[k] for rec in recs], kind(k)) for k in recs[0]
                   if k not in ("seed", "workers", "commit") and not k.startswith("base_")}
               for n, recs in sorted(by_n.items(), key=lambda kv: int(kv[0]))}
    for n, recs in by_n.items():
        for m in map(str, MARKS):
            eff, wall = never_worst(recs, m)
            summary[n][f"efficiency_{m}"]["median_never_worst"] = eff
            summary[n][f"wall_ratio_{m}"]["median_never_worst"] = wall
    (out / "pooling.json").write_text(json.dumps(
        {"experiment": "pooling", "command": doc["command"], "settings": doc.get("settings"), "seeds": seeds,
         "summary": summary, "marks": list(MARKS)}, indent=1, default=json_default))
    panels = []
    for x, title, xlabel in (("moves", "p against total moves", "moves (all Worlds)"),
                             ("moves_per_worker", "p against moves per World", "moves / Worlds"),
                             ("seconds", "p against wall time", "wall time (s)")):
        lines, styles = {}, {}
        for k, n in enumerate(summary):
            curves = [(r["results"]["runs"][n]["curve"][x], r["results"]["runs"][n]["curve"]["p"]) for r in ran]
            for (xs, ys), r in zip(curves, ran):
                lines[f"_{n} seed {r['seed']}"] = (xs, ys)  # "_": no legend entry
                styles[f"_{n} seed {r['seed']}"] = {"lw": 0.6, "alpha": 0.45, "color": f"C{k}"}
            label = f"{n} World{'s' if n != '1' else ''} (median of {len(curves)})"
            lines[label] = median_curve(curves)
            styles[label] = {"lw": 2.4, "color": f"C{k}"}
        panels.append({"title": title, "xlabel": xlabel, "ylabel": "progress p", "ylim": (0, 100), "lines": lines,
                       "styles": styles})
    plot_panels(out / "pooling.png", panels, title=f"Pooling: {len(ran)} seeds, one Engine, the pool's curriculum")
    parts = []
    for n, s in summary.items():
        e, w = s["efficiency_50"], s["wall_ratio_50"]
        parts.append(f"{n}w: p 50 in {s['moves_to_50']['reached']} of {s['moves_to_50']['n']}"
                     + (f", efficiency {e['median_never_worst']:.2f}" if e["median_never_worst"] is not None else "")
                     + (f", wall {w['median_never_worst']:.2f} of one World's"
                        if w["median_never_worst"] is not None and n != "1" else "")
                     + "; p at " + ", ".join(f"{at:,} moves {s[f'p_at_{at}']['median']:.1f}" for at in AT_MOVES
                                             if s[f"p_at_{at}"]["median"] is not None))
    return "to p 50 (medians, a pool that never got there counted worst): " + "; ".join(parts)
