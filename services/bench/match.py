"""match latency against library size: the similarity index against brute force.

Fills a SimilarityIndex with synthetic arm-like states (services/bench/arm_like_states.py: 4141
channels, about 550 active, drawn along episodes) up to each size, then times Eq. 1
matching of the same queries with the index and with the brute-force numpy scan of
packed bits (shared.similarity.match_mask_packed), in this process, in this run. Queries
are fresh states from the same distribution plus some copies of stored ones. Every query
that both answer is checked to return the same rows. Prints p50/p99 per size, their ratio,
the build time and the mean number of candidates (matching rows) per query.

    slearn bench match --sizes 1000,10000,100000,1000000 --json --out runs/bench_match.json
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
from slearn.shared.index import SimilarityIndex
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


def _time(index, rows, counts, queries, threshold, brute_at):
    """Latencies of the index on every query and of brute force on those in brute_at,
    interleaved so that both see the same load; the numbers of matches; exactness."""
    times, b_times, cands, exact = [], [], [], True
    for i, q in enumerate(queries):
        t0 = time.perf_counter()
        found = index.query(q, threshold)
        times.append(time.perf_counter() - t0)
        cands.append(len(found))
        if i in brute_at:
            t0 = time.perf_counter()
            want = np.flatnonzero(match_mask_packed(rows, counts, pack(q, index.n_channels), threshold))
            b_times.append(time.perf_counter() - t0)
            exact &= bool(np.array_equal(found, want))
            del want
        del found  # dropped as a caller would, so that its memory is reused
    return times, b_times, np.array(cands), exact


def _add_cost_us(config: ArmLikeConfig, seed: int, n_channels: int, threshold: float) -> float:
    """Amortized cost of one add() (flushes included), as the library adds states."""
    states = ArmLikeStates(seed + 7, config).states(20_000)
    index = SimilarityIndex(n_channels, threshold)
    index.add_many(states[:10_000])
    t0 = time.perf_counter()
    for s in states[10_000:]:
        index.add(s)
    return (time.perf_counter() - t0) / 10_000 * 1e6


def run(sizes, n_queries, n_copies, n_brute, threshold, config: ArmLikeConfig, seed, log=print) -> dict:
    stored = ArmLikeStates(seed, config)
    fresh = ArmLikeStates(seed + 1_000_003, config).states(n_queries)  # same distribution, other draws
    rng = np.random.default_rng(seed + 17)
    n_channels = stored.layout.size
    index = SimilarityIndex(n_channels, threshold)
    kept: list[np.ndarray] = []  # a sample of stored states, for the copy queries
    build_s, results = 0.0, []
    for size in sizes:
        while index.n_rows < size:
            batch = stored.states(min(CHUNK, size - index.n_rows))
            t0 = time.perf_counter()
            index.add_many(batch)
            build_s += time.perf_counter() - t0
            kept += [batch[i] for i in rng.choice(len(batch), min(len(batch), 200), replace=False)]
        copies = [kept[i] for i in rng.choice(len(kept), n_copies)] if n_copies else []
        queries = fresh + copies
        index.query(queries[0])  # the first call loads the compiled kernels
        brute_at = set(np.linspace(0, len(queries) - 1, min(n_brute, len(queries))).astype(int).tolist())
        rows = np.ascontiguousarray(index.packed_rows())  # brute force at its best: contiguous
        counts = popcount_rows(rows)
        gc.disable()
        try:
            times, b_times, cands, exact = _time(index, rows, counts, queries, threshold, brute_at)
        finally:
            gc.enable()
        del rows
        r = {
            "size": size,
            "index_p50_ms": _ms(times, 50), "index_p99_ms": _ms(times, 99),
            "brute_p50_ms": _ms(b_times, 50), "brute_p99_ms": _ms(b_times, 99),
            "speedup": round(float(np.median(b_times) / np.median(times)), 2),
            "build_s": round(build_s, 3), "build_us_per_row": round(build_s / size * 1e6, 2),
            "active_mean": round(float(np.mean([len(q) for q in fresh])), 1) if fresh else None,
            "candidates_mean": round(float(cands.mean()), 1),
            "candidates_fraction": round(float(cands.mean()) / size, 4),
            "candidates_fresh_mean": round(float(cands[: len(fresh)].mean()), 1) if fresh else None,
            "queries": len(queries), "brute_queries": len(b_times), "exact": exact,
            "index_mb": round(index.info()["bytes"] / 2**20, 1),
        }
        results.append(r)
        log(f"size {size}: index p50 {r['index_p50_ms']} ms, brute p50 {r['brute_p50_ms']} ms, "
            f"x{r['speedup']}, {r['candidates_mean']} candidates, exact {exact}")
    return {
        "results": results,
        "config": {
            "threshold": threshold, "world": dataclasses.asdict(config), "seed": seed, "n_channels": n_channels,
            "backend": index.backend, "add_us_amortized": round(_add_cost_us(config, seed, n_channels, threshold), 1),
            "cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
        },
    }


def _table(report: dict) -> str:
    head = f"{'size':>9} {'index p50':>10} {'p99':>8} {'brute p50':>10} {'p99':>8} {'speedup':>8} " \
           f"{'build s':>8} {'cand/query':>11} {'exact':>6}"
    lines = [head]
    for r in report["results"]:
        lines.append(f"{r['size']:>9} {r['index_p50_ms']:>10.3f} {r['index_p99_ms']:>8.3f} {r['brute_p50_ms']:>10.2f} "
                     f"{r['brute_p99_ms']:>8.2f} {r['speedup']:>8.1f} {r['build_s']:>8.2f} "
                     f"{r['candidates_mean']:>11.0f} {str(r['exact']):>6}")
    c = report["config"]
    lines.append(f"(ms; one process, {c['cpus']} cpus; threshold {c['threshold']}; backend {c['backend']}; "
                 f"add() {c['add_us_amortized']} us amortized)")
    return "\n".join(lines)


def main(args) -> int:
    log = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else print
    config = ArmLikeConfig(step=args.step, base_radius=args.base_radius, link_radius=args.link_radius)
    report = run(_sizes(args.sizes), args.queries, args.copies, args.brute_queries,
                 args.threshold, config, args.seed, log=log)
    print(_table(report))
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
    if args.json:
        print(json.dumps(report), flush=True)
    return 0 if all(r["exact"] for r in report["results"]) else 1
