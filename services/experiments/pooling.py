"""Pooling: 1, 2 and 4 workers sharing one engine, p against total moves and against wall time.

Real services as `slearn up` starts them (:func:`slearn.services.runner_parallel.run`): a
router, the Engine with the one library, one Planner and N World processes on loopback,
each World with its own curriculum (p is their mean, as `slearn up` reports it). Pooling
works if the total moves to a given p stay close to the single worker's while the wall
time falls with the workers the cores can run. Eq. 2 lets each World's p grow by at most
5 alpha = 0.0125 per move of its own, so on a world learnt as fast as that ceiling allows
(the planar one) N workers need N times the total moves for the same mean p, pooling or
not; the plot therefore also shows p against moves per worker. On a 2-core machine
(shared with the router, engine and planner processes) 4 workers cannot run faster than
2; the result says what they did.

Budget: 100,000 moves in all per configuration on the arm world (1 worker about 10
minutes; 2 and 4 workers share the same two cores, about 7 minutes each), capped at 38
minutes in all (each configuration gets its share of the time left).
"""

from __future__ import annotations

import threading
from types import SimpleNamespace

from slearn.services.experiments.common import curve, first_reach, plot_panels
from slearn.services.experiments.seeds import DEFAULT_SUMMARY
from slearn.shared.metrics import read_jsonl

FULL = {"world": "arm", "moves": 100_000, "workers": [1, 2, 4]}
QUICK = {"world": "planar", "moves": 4_000, "workers": [1, 2]}
SUMMARY = {**DEFAULT_SUMMARY, "runs.*.moves_per_s": "value", "runs.*.moves_to.*": "reach"}
TARGETS = (1, 2, 5, 10, 25, 50, 75, 100)


def add_arguments(p) -> None:
    p.add_argument("--workers", type=lambda s: [int(x) for x in s.split(",")],
                   help="worker counts to compare, comma separated (default: 1,2,4; --quick: 1,2)")


EXTRA_FLAGS = ("workers",)


def run_cluster(ctx, workers: int, minutes: float) -> dict:
    """One `slearn up` run with ``workers`` Worlds; its metrics and summary."""
    from slearn.services import runner_parallel

    out = ctx.out / f"workers-{workers}"
    args = SimpleNamespace(world=ctx.world, workers=workers, planners=1, moves=ctx.moves, minutes=minutes, port=0,
                           namespace=f"pool{workers}", seed=ctx.seed, settings=ctx.settings_file, rematch=False, out=str(out),
                           quiet=True)
    ctx.log(f"{workers} worker(s): {ctx.moves:,} moves, at most {minutes:.1f} min")
    summary = runner_parallel.run(args, threading.Event())
    rows = read_jsonl(out / "metrics.jsonl")
    res = {k: summary.get(k) for k in ("moves", "seconds", "moves_per_s", "p", "p_workers", "library", "exit_codes")}
    res["workers"] = workers
    res["max_p"] = max((r["p"] for r in rows), default=0.0)
    res["moves_to"] = first_reach(rows, TARGETS, "moves")
    res["moves_per_worker_to"] = {t: (m if m is None else m / workers) for t, m in res["moves_to"].items()}
    res["seconds_to"] = first_reach(rows, TARGETS, "seconds")
    res["curve"] = curve(rows, ("moves", "seconds", "p", "success_rate", "library"))
    res["curve"]["moves_per_worker"] = [m / workers for m in res["curve"]["moves"]]
    res["library_workers"] = library_workers(out / "engine")
    ctx.log(f"{workers} worker(s): p {res['p']:.2f} (max {res['max_p']:.2f}) after {res['moves']:,} moves, "
            f"{res['seconds']:.0f} s, {res['moves_per_s']:.0f} moves/s")
    return res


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
    runs = {}
    for k, n in enumerate(counts):
        left = (ctx.deadline - time.monotonic()) / 60.0 - 0.5
        runs[str(n)] = run_cluster(ctx, n, max(left / (len(counts) - k), 0.5))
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
        {"title": "p against total moves", "xlabel": "moves (all workers)", "ylabel": "progress p (mean of workers)",
         "lines": lines("moves")},
        {"title": "p against moves per worker", "xlabel": "moves / workers", "ylabel": "progress p (mean of workers)",
         "lines": lines("moves_per_worker")},
        {"title": "p against wall time", "xlabel": "wall time (s)", "ylabel": "progress p (mean of workers)",
         "lines": lines("seconds")},
    ], title=f"Pooling: workers sharing one engine, {ctx.world} world (seed {ctx.seed})")
    head = ", ".join(f"{n}w: max p {r['max_p']:.1f}, {r['moves_per_s']:.0f} moves/s" for n, r in runs.items())
    if at is not None:
        head += f"; to p {at}: " + ", ".join(
            f"{n}w {runs[n]['moves_to'][str(at)]:,} moves / {runs[n]['seconds_to'][str(at)]:.0f} s" for n in runs)
    return {"runs": runs, "compare_at_p": at, "ratios_to_one_worker": ratios, "targets": list(TARGETS),
            "headline": head}
