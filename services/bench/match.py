"""match and plan selection latency against library size: the index against brute force.

Fills a sequence library with synthetic arm-like states (services/bench/arm_like_states.py:
4141 channels, about 550 active, drawn along episodes) up to each size, as
:func:`arm_like_library` describes, then times on the same queries: Eq. 1 matching with the
library's similarity index and with the brute-force numpy scan of packed bits
(shared.similarity.match_mask_packed), and plan selection by ``select_plan_fast`` (the
Planner's) and by the exhaustive ``select_plan``, in this process, in this run. Queries are
fresh states from the same distribution plus some copies of stored ones. Every query that
brute force answers is checked to return the index's rows, and on every query the fast plan
is checked to be the exhaustive one (``select_mismatches``). The fast selection is timed
twice: in a pass of its own, query after query, as the Planner calls it at every move
(``select_p50_ms``), and interleaved right after the index and the exhaustive selection,
whose candidate sets leave the caches cold for it (``select_cold_p50_ms``). Prints p50/p99
per size, the build time and the mean number of candidates (matching rows) per query.

    slearn bench match --sizes 1000,10000,100000,1000000 --json --out runs/bench_match.json

It also adds ``--stall-rows`` rows trail by trail to an index with its trees built inline and
to one that builds them in the background (the services'), and reports the longest single add
of each (``add_longest_ms_inline``, ``add_longest_ms_background``): how long a build holds up
the thread that adds.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import platform
import sys
import time

import numpy as np

from slearn.services.bench.arm_like_states import ArmLikeConfig, ArmLikeStates
from slearn.shared.channels import pack
from slearn.shared.goals import flag_goal
from slearn.shared.index import SimilarityIndex
from slearn.shared.library import FAILURE, SUCCESS, LibraryConfig, SequenceLibrary
from slearn.shared.plans import GoalView, select_plan, select_plan_fast
from slearn.shared.similarity import DEFAULT_THRESHOLD, match_mask_packed, popcount_rows

CHUNK = 100_000  # states generated and added at a time (bounds the generator's memory)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default="1000,10000,100000,1000000",
                        help="library sizes, comma-separated (default: %(default)s)")
    parser.add_argument("--queries", type=int, default=200, help="fresh queries per size (default: %(default)s)")
    parser.add_argument("--copies", type=int, default=20,
                        help="extra queries that are copies of stored states (default: %(default)s)")
    parser.add_argument("--brute-queries", type=int, default=40,
                        help="of those, how many brute force also answers (it is slow; default: %(default)s)")
    parser.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD, help="sigma threshold (default: 0.93)")
    parser.add_argument("--step", type=float, default=ArmLikeConfig.step,
                        help="largest joint step of the synthetic world (rad); larger means fewer "
                             "candidates per query (default: %(default)s)")
    parser.add_argument("--base-radius", type=float, default=ArmLikeConfig.base_radius,
                        help="radius (px) of the always-visible base blob; 0 hides the base as the "
                             "PyBullet arm world does (default: %(default)s)")
    parser.add_argument("--link-radius", type=float, default=ArmLikeConfig.link_radius,
                        help="half-width (px) of the moving links (default: %(default)s)")
    parser.add_argument("--failure-share", type=float, default=0.5,
                        help="share of stored sequences that are failure records (default: %(default)s)")
    parser.add_argument("--stall-rows", type=int, default=STALL_ROWS,
                        help="rows added trail by trail to time the longest add, with the trees built inline "
                             "and in the background (default: %(default)s, past the first big tree; 0: skip)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the stored and the query streams")
    parser.add_argument("--out", metavar="FILE", help="also write the results as JSON to FILE")
    parser.add_argument("--json", action="store_true", help="end the output with one line of JSON")


def _sizes(text: str) -> list[int]:
    sizes = sorted({int(float(s)) for s in text.split(",") if s.strip()})
    if not sizes or sizes[0] < 1:
        raise ValueError(f"--sizes needs positive sizes, got {text!r}")
    return sizes


def _ms(times: list[float], q: float) -> float:
    return round(float(np.percentile(times, q)) * 1e3, 4)


def _time(library, view, rows, counts, live, queries, threshold, brute_at):
    """Latencies of the index, of brute force (on the queries in brute_at) and of both plan
    selections (and the CPU time of the index and the fast selection); the numbers of
    matches; whether the index was exact; how many fast plans were not the exhaustive one.

    The first pass interleaves them query by query, so that all see the same load; there the
    fast selection runs right after the index's query of the same state and the exhaustive
    selection of the one before, whose candidate sets leave the caches cold for it
    (``select_cold``). The second pass times the fast selection alone, query after query,
    as the Planner calls it at every move (``select``), and checks its plans again."""
    index = library.index
    t = {k: [] for k in ("index", "brute", "select_cold", "exhaustive", "index_cpu", "select_cold_cpu",
                         "select", "select_cpu")}
    cands, exact, mismatches, want_plans = [], True, 0, []
    for i, q in enumerate(queries):
        c0, t0 = time.thread_time(), time.perf_counter()
        found = index.query(q, threshold)
        t["index"].append(time.perf_counter() - t0)
        t["index_cpu"].append(time.thread_time() - c0)
        cands.append(len(found))
        if i in brute_at:
            t0 = time.perf_counter()
            want = np.flatnonzero(match_mask_packed(rows, counts, pack(q, index.n_channels), threshold) & live)
            t["brute"].append(time.perf_counter() - t0)
            exact &= bool(np.array_equal(found, want))
            del want
        del found  # dropped as a caller would, so that its memory is reused
        c0, t0 = time.thread_time(), time.perf_counter()
        fast = select_plan_fast(library, view, [q], threshold=threshold)
        t["select_cold"].append(time.perf_counter() - t0)
        t["select_cold_cpu"].append(time.thread_time() - c0)
        t0 = time.perf_counter()
        slow = select_plan(library, view, [q], threshold=threshold)
        t["exhaustive"].append(time.perf_counter() - t0)
        mismatches += not _same_plan(fast, slow)
        want_plans.append(slow)
    for q, slow in zip(queries, want_plans):
        c0, t0 = time.thread_time(), time.perf_counter()
        fast = select_plan_fast(library, view, [q], threshold=threshold)
        t["select"].append(time.perf_counter() - t0)
        t["select_cpu"].append(time.thread_time() - c0)
        mismatches += not _same_plan(fast, slow)
    return t, np.array(cands), exact, mismatches


def _same_plan(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return (a.seq_id, a.offset, a.similarity, a.weight) == (b.seq_id, b.offset, b.similarity, b.weight) \
        and bool(np.array_equal(a.commands, b.commands))


def arm_like_library(library: SequenceLibrary, stored: ArmLikeStates, n_states: int, rng, failure_share: float):
    """Append arm-like sequences to the library until it holds n_states states.

    Each sequence is the last 8 states (7 moves) of one 10-move episode of the stream, and
    one in ``failure_share`` is a failure record instead: it stands for a replay that failed,
    so its source is an earlier success sequence and its states are the source's from a
    random offset on, each with a few pixels flipped. A success sequence's last state has
    the goal flag on. Its weight is what a few plan outcomes (Poisson, mean 2, 40 %
    successes) leave under the library's rules; one weakened below the floor is removed,
    its rows left as tombstones, as in a run.
    """
    cfg, goal = library.config, stored.layout.offset("goal")
    per = stored.config.episode_moves + 1
    successes = [s.id for s in library.sequences.values() if s.kind == SUCCESS]
    while library.n_states < n_states:
        batch = stored.states(per * max(1, min(CHUNK, n_states - library.n_states) // 8))
        for e in range(0, len(batch) - per + 1, per):
            n_rows = min(8, n_states - library.n_states)
            if n_rows < 1:
                break
            change = {"op": "add", "id": library.next_id, "commands": rng.integers(0, 33, (n_rows - 1, 7)),
                      "weight": cfg.initial_weight, "kind": SUCCESS}
            if successes and rng.random() < failure_share:
                src = library.sequences.get(successes[int(rng.integers(len(successes)))])
                if src is not None:  # (None: removed)
                    off = int(rng.integers(len(src.rows)))
                    packed = library.index.packed_rows()
                    states = [_flip(packed[int(r)], rng, goal) for r in src.rows[off : off + n_rows]]
                    change.update(kind=FAILURE, states=states, source=src.id, source_offset=off,
                                  commands=rng.integers(0, 33, (len(states) - 1, 7)))
            if change["kind"] == SUCCESS:
                states = batch[e + per - n_rows : e + per]
                if states[-1][-1] != goal:  # the goal flag is the last channel
                    states[-1] = np.append(states[-1], goal).astype(states[-1].dtype)
                outcomes = rng.random(rng.poisson(2.0)) < 0.4
                weight = cfg.initial_weight
                for ok in outcomes:
                    weight = min(weight + cfg.reinforce, cfg.max_weight) if ok else weight - cfg.weaken
                change.update(states=states, weight=float(weight))
            library.apply(change)
            if change["weight"] < cfg.floor:
                library.apply({"op": "remove", "id": change["id"]})
            elif change["kind"] == SUCCESS:
                successes.append(change["id"])


def _flip(packed: np.ndarray, rng, goal: int) -> np.ndarray:
    """A stored state with three vision pixels flipped and the goal flag off (a failure's state)."""
    dense = np.unpackbits(packed, count=goal + 1)
    dense[rng.choice(2500, 3, replace=False)] ^= 1
    dense[goal] = 0
    return np.flatnonzero(dense).astype(np.uint16)


def _add_cost_us(config: ArmLikeConfig, seed: int, n_channels: int, threshold: float) -> float:
    """Amortized cost of one add() (flushes included), as the library adds states."""
    states = ArmLikeStates(seed + 7, config).states(20_000)
    index = SimilarityIndex(n_channels, threshold)
    index.add_many(states[:10_000])
    t0 = time.perf_counter()
    for s in states[10_000:]:
        index.add(s)
    return (time.perf_counter() - t0) / 10_000 * 1e6


STALL_ROWS = 140_000
"""Rows the stall test adds: past the index's first big tree (``segment_rows``, 131,072)."""


def _longest_add_ms(config: ArmLikeConfig, seed: int, n_channels: int, threshold: float, rows: int) -> dict:
    """The longest single add of an 11-state trail over ``rows`` rows added so, with the
    trees built inline and in the background (the services' index): how long a tree build
    holds up the thread that adds, which for a Planner's replica is the thread that plans."""
    states = ArmLikeStates(seed + 11, config).states(rows)
    out = {}
    for name, background in (("inline", False), ("background", True)):
        index, worst = SimilarityIndex(n_channels, threshold, background=background), 0.0
        for k in range(0, rows, 11):
            t0 = time.perf_counter()
            index.add_many(states[k : k + 11])
            worst = max(worst, time.perf_counter() - t0)
        index.wait_built()
        out[f"add_longest_ms_{name}"] = round(worst * 1e3, 2)
    return out


def run(sizes, n_queries, n_copies, n_brute, threshold, config: ArmLikeConfig, seed, failure_share=0.5,
        log=print, stall_rows: int = STALL_ROWS) -> dict:
    stored = ArmLikeStates(seed, config)
    fresh = ArmLikeStates(seed + 1_000_003, config).states(n_queries)  # same distribution, other draws
    rng = np.random.default_rng(seed + 17)
    n_channels = stored.layout.size
    library = SequenceLibrary(n_channels, LibraryConfig(threshold=threshold))
    index = library.index
    view = GoalView(library, flag_goal(stored.layout.offset("goal")))
    build_s, results = 0.0, []
    for size in sizes:
        t0 = time.perf_counter()
        arm_like_library(library, stored, size, rng, failure_share)
        build_s += time.perf_counter() - t0
        live = index._live_mask()  # brute force skips the removed rows too
        copies = [library.state(int(r)) for r in rng.choice(np.flatnonzero(live), n_copies)] if n_copies else []
        queries = fresh + copies
        index.query(queries[0])  # the first call loads the compiled kernels
        t0 = time.perf_counter()
        select_plan_fast(library, view, [queries[0]], threshold=threshold)  # and keys the new trees
        keys_s = time.perf_counter() - t0
        brute_at = set(np.linspace(0, len(queries) - 1, min(n_brute, len(queries))).astype(int).tolist())
        rows = np.ascontiguousarray(index.packed_rows())  # brute force at its best: contiguous
        counts = popcount_rows(rows)
        gc.disable()
        try:
            t, cands, exact, mismatches = _time(library, view, rows, counts, live, queries, threshold, brute_at)
        finally:
            gc.enable()
        del rows
        r = {
            "size": size,
            "index_p50_ms": _ms(t["index"], 50), "index_p99_ms": _ms(t["index"], 99),
            "select_p50_ms": _ms(t["select"], 50), "select_p99_ms": _ms(t["select"], 99),
            "select_cold_p50_ms": _ms(t["select_cold"], 50), "select_cold_p99_ms": _ms(t["select_cold"], 99),
            "exhaustive_p50_ms": _ms(t["exhaustive"], 50), "exhaustive_p99_ms": _ms(t["exhaustive"], 99),
            "select_mismatches": mismatches,
            # The same, by the CPU time of this thread: what the machine's other jobs take from
            # the wall clock does not count (cache and memory contention still does).
            "index_cpu_p50_ms": _ms(t["index_cpu"], 50), "select_cpu_p50_ms": _ms(t["select_cpu"], 50),
            "select_cpu_p99_ms": _ms(t["select_cpu"], 99), "select_cold_cpu_p50_ms": _ms(t["select_cold_cpu"], 50),
            "brute_p50_ms": _ms(t["brute"], 50), "brute_p99_ms": _ms(t["brute"], 99),
            "speedup": round(float(np.median(t["brute"]) / np.median(t["index"])), 2),
            "build_s": round(build_s, 3), "build_us_per_row": round(build_s / size * 1e6, 2),
            "keys_ms": round(keys_s * 1e3, 2),
            "sequences": len(library), "failure_sequences": library.stats()["failure_sequences"],
            "active_mean": round(float(np.mean([len(q) for q in fresh])), 1) if fresh else None,
            "candidates_mean": round(float(cands.mean()), 1),
            "candidates_fraction": round(float(cands.mean()) / size, 4),
            "candidates_fresh_mean": round(float(cands[: len(fresh)].mean()), 1) if fresh else None,
            "queries": len(queries), "brute_queries": len(t["brute"]), "exact": exact,
            "index_mb": round(index.info()["bytes"] / 2**20, 1),
        }
        results.append(r)
        log(f"size {size}: index p50 {r['index_p50_ms']} ms, select p50 {r['select_p50_ms']} ms "
            f"(after the index and the exhaustive selection {r['select_cold_p50_ms']} ms) "
            f"(exhaustive {r['exhaustive_p50_ms']} ms, {mismatches} mismatches), brute p50 {r['brute_p50_ms']} ms, "
            f"x{r['speedup']}, {r['candidates_mean']} candidates, exact {exact}")
    return {
        "results": results,
        "config": {
            "threshold": threshold, "world": dataclasses.asdict(config), "seed": seed, "n_channels": n_channels,
            "failure_share": failure_share, "backend": index.backend,
            "add_us_amortized": round(_add_cost_us(config, seed, n_channels, threshold), 1),
            "stall_rows": stall_rows,
            **(_longest_add_ms(config, seed, n_channels, threshold, stall_rows) if stall_rows else {}),
            "cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
        },
    }


def _table(report: dict) -> str:
    head = f"{'size':>9} {'index p50':>10} {'p99':>8} {'select p50':>11} {'p99':>8} {'exh. p50':>9} " \
           f"{'brute p50':>10} {'speedup':>8} {'build s':>8} {'cand/query':>11} {'exact':>6} {'mismatch':>9}"
    lines = [head]
    for r in report["results"]:
        lines.append(f"{r['size']:>9} {r['index_p50_ms']:>10.3f} {r['index_p99_ms']:>8.3f} "
                     f"{r['select_p50_ms']:>11.3f} {r['select_p99_ms']:>8.3f} {r['exhaustive_p50_ms']:>9.2f} "
                     f"{r['brute_p50_ms']:>10.2f} {r['speedup']:>8.1f} {r['build_s']:>8.2f} "
                     f"{r['candidates_mean']:>11.0f} {str(r['exact']):>6} {r['select_mismatches']:>9}")
    c = report["config"]
    lines.append(f"(ms; one process, {c['cpus']} cpus; threshold {c['threshold']}; backend {c['backend']}; "
                 f"add() {c['add_us_amortized']} us amortized)")
    if "add_longest_ms_inline" in c:
        lines.append(f"longest add of a trail over {c['stall_rows']:,} rows: {c['add_longest_ms_inline']} ms with the "
                     f"trees built inline, {c['add_longest_ms_background']} ms in the background")
    return "\n".join(lines)


def main(args) -> int:
    log = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else print
    config = ArmLikeConfig(step=args.step, base_radius=args.base_radius, link_radius=args.link_radius)
    report = run(_sizes(args.sizes), args.queries, args.copies, args.brute_queries,
                 args.threshold, config, args.seed, args.failure_share, log=log, stall_rows=args.stall_rows)
    print(_table(report))
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
    if args.json:
        print(json.dumps(report), flush=True)
    return 0 if all(r["exact"] and not r["select_mismatches"] for r in report["results"]) else 1
