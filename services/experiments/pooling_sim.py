"""Pooling simulated: N Worlds in one process in lockstep, one library, one curriculum, a replica lag.

How far pooling scales past the cores of one machine, without the cost of the processes:
N Worlds (each with its own Planner, as Worlds in service have) learn from ONE S-Learning
library and ONE pooled curriculum. Eq. 2 runs over the pooled stream of moves: n_s counts
the successes in the last 100 moves of the pool, p is updated once per pooled move in the
order the moves happen, and every World draws its starts from that one p. The paper's
ceiling of 5 alpha per move thus holds for the pool: p = 100 takes at least 8,000 pooled
moves, however many Worlds share them.

Lockstep: each pooled tick, every World makes one move, in an order drawn once from the
seed; a World whose episode ended hands it to the library and, at its next turn, resets
with a start drawn from the pool's p. The replica lag is ``d`` pooled moves: an episode
ended at pooled move m is ingested at pooled move m + d, so its changes reach plan
selection (every Planner's, its own World's too: they all read one replica) d moves late.
Episodes are ingested in the order they ended, so the library passes through the same
states as the Engine's would; only the Planners see it late. d = 0 is a perfectly fresh
library, and N = 1 with d = 0 is exactly `slearn learn` with the same seed.

World i (0-based) has the seed ``seed + SEED_STRIDE * i`` (its Planner that plus one, as in
`slearn learn`). Per (N, d, seed): total moves and moves per World to p = 25, 50, 75, 100
(from metrics rows every ``LOG_EVERY`` pooled moves), and the plans that failed, with the
stale ones among them (``plans_failed_stale``: begun after a failure of the same sequence
had happened in the pool, before the library had any: the price of replaying a plan in
several Worlds at once, or again within an episode, before its failure counts). ``--until P`` ends a configuration
once p reaches P, so a grid can stop at the mark it compares.

Budget: 300,000 pooled moves per configuration on the arm world in the kinematic motion;
N = 1, 2, 4, 8, 16, 32, 64 and d = 0, 10, 100, 1,000 (28 configurations a seed), each
configuration getting an equal share of the time left under the wall-clock cap. The full
grid is far beyond 38 minutes; docs/results.md gives the grid that was run and its command.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from collections import deque

import numpy as np

from slearn.services.common import heap
from slearn.services.experiments.common import MARKS, curve, first_reach, plot_panels
from slearn.services.runner_serial import LearnConfig, SerialRunner, episode_moves
from slearn.shared.library import SequenceLibrary

FULL = {"world": "arm", "moves": 300_000, "workers": [1, 2, 4, 8, 16, 32, 64], "delays": [0, 10, 100, 1000]}
QUICK = {"world": "planar", "moves": 2_500, "workers": [1, 4], "delays": [0, 1000]}
WORLD_CONFIG = {"arm": {"motion": "kinematic"}}
"""The arm in its inertia-free motion, the paper's (the dynamic one is about 15 times slower)."""
SEED_STRIDE = 1000
"""World i's seed is ``seed + SEED_STRIDE * i``: distinct Worlds for every seed below 1,000."""
LOG_EVERY = 100
"""Pooled moves between two metrics rows (the resolution of the moves to each p)."""


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def add_arguments(p) -> None:
    p.add_argument("--workers", type=_ints, help="Worlds in the pool, comma separated (default: 1,2,4,8,16,32,64)")
    p.add_argument("--delay", type=_ints, help="replica lags d in pooled moves, comma separated (default: 0,10,100,1000)")
    p.add_argument("--until", type=float, help="end a configuration once p reaches this (default: run the budget)")


EXTRA_FLAGS = ("workers", "delay", "until")


class ReplicaLag:
    """The lag between the S-Learning Engine's library and the replica the Planners read.

    In service the Engine ingests each episode at once and its Planners' replicas apply the
    changes later. Here the one library is the replica: an episode handed over at pooled move
    m is ingested when the pool reaches move m + delay, in the order the episodes ended.
    """

    def __init__(self, library: SequenceLibrary, delay: int, workers: int = 1):
        self.library = library
        self.delay = int(delay)
        self.workers = int(workers)
        self.pending: deque = deque()
        self.ingested = 0
        self.plans_failed = 0
        self.plans_failed_stale = 0
        """Failed plans that began after a failure of the same sequence had happened in the
        pool but before the library had it (none known yet): what the pool lost to
        replaying a plan at once in several Worlds, or within an episode, before its first
        failure counted."""
        self._failures: dict[int, tuple[int, int]] = {}  # sequence -> (first failure's move, when ingested)

    def submit(self, episode, now: int) -> None:
        self.pending.append((now + self.delay, now, episode))
        self.release(now)

    def release(self, now: int) -> None:
        """Ingest every episode due at pooled move ``now``."""
        while self.pending and self.pending[0][0] <= now:
            _, ended, episode = self.pending.popleft()
            self._count_failures(episode, ended, now)
            self.library.ingest(episode)
            self.ingested += 1

    def _count_failures(self, episode, ended: int, now: int) -> None:
        """Count the episode's failed plans, and the stale ones. A World makes one move in N
        pooled moves, so its move k of an episode of ``moves`` that ended at pooled move
        ``ended`` is dated ``ended - (moves - k) * N`` (to within one tick)."""
        moves = len(episode.states) - 1
        for po in episode.plans:
            if po.success:
                continue
            self.plans_failed += 1
            began = ended - (moves - po.start) * self.workers
            first = self._failures.get(po.seq_id)
            if first is not None and first[0] < began < first[1]:
                self.plans_failed_stale += 1
            if first is None:
                self._failures[po.seq_id] = (ended - (moves - po.end) * self.workers, now)


class Pool:
    """N Worlds in lockstep sharing one library (behind a replica lag) and one curriculum (Eq. 2)."""

    def __init__(self, base: LearnConfig, workers: int, delay: int, seed: int):
        """``base``: every World's settings (world, library, planner, curriculum); World i
        gets seed ``seed + SEED_STRIDE * i``."""
        cfgs = [dataclasses.replace(copy.deepcopy(base), seed=seed + SEED_STRIDE * i) for i in range(workers)]
        first = SerialRunner(cfgs[0], worker="w0")  # its library and curriculum are the pool's
        self.library, self.curriculum = first.library, first.curriculum
        self.runners = [first] + [SerialRunner(cfg, library=self.library, curriculum=self.curriculum, worker=f"w{i}")
                                  for i, cfg in enumerate(cfgs[1:], 1)]
        self.order = [int(i) for i in np.random.default_rng(seed).permutation(workers)]
        self.lag = ReplicaLag(self.library, delay, workers)
        self.episodes: list = [None] * workers
        self.moves = 0

    def tick(self) -> None:
        """Every World makes one move, in the pool's order."""
        for i in self.order:
            if self.episodes[i] is None:
                r = self.runners[i]
                self.episodes[i] = episode_moves(r.world, r.control)
            step = next(self.episodes[i])
            self.moves += 1
            self.lag.release(self.moves)
            if step.ended:
                self.episodes[i] = None
                if step.episode is not None:
                    self.lag.submit(step.episode, self.moves)

    def row(self, started: float) -> dict:
        return {"moves": self.moves, "moves_per_world": self.moves / len(self.runners),
                "seconds": round(time.perf_counter() - started, 3), "p": self.curriculum.p,
                "success_rate": self.curriculum.success_rate, "library": len(self.library),
                "episodes": sum(r.control.episodes for r in self.runners)}

    def run(self, moves: int, until: float | None = None, stop=None) -> list[dict]:
        """Ticks until ``moves`` pooled moves (or p reaches ``until``, or ``stop()``); the metrics rows."""
        started = time.perf_counter()
        rows, next_log = [self.row(started)], LOG_EVERY
        with heap.kept():
            while self.moves < moves and not (until is not None and self.curriculum.p >= until):
                if stop is not None and stop():
                    break
                self.tick()
                heap.tick()
                if self.moves >= next_log:
                    next_log += LOG_EVERY
                    rows.append(self.row(started))
        if rows[-1]["moves"] != self.moves:
            rows.append(self.row(started))
        return rows

    def close(self) -> None:
        for r in self.runners:
            r.close()


def run_config(ctx, workers: int, delay: int, seed: int, until: float | None, share: float) -> dict:
    """One (N, d, seed) configuration from an empty library; its figures."""
    base = ctx.learn_config(world=ctx.world)  # the command's settings, as every experiment's runs
    base.world_config = {**WORLD_CONFIG.get(ctx.world, {}), **base.world_config}
    pool = Pool(base, workers, delay, seed)
    try:
        rows = pool.run(ctx.moves, until, ctx.stop_at(share))
        out = {"workers": workers, "delay": delay, "seed": seed, "moves": pool.moves, "seconds": rows[-1]["seconds"],
               "moves_per_s": pool.moves / max(rows[-1]["seconds"], 1e-9), "p": pool.curriculum.p,
               "max_p": max(r["p"] for r in rows), "library": len(pool.library),
               "episodes": rows[-1]["episodes"], "ingested": pool.lag.ingested, "pending": len(pool.lag.pending),
               "plans_found": sum(r.learner.plans_found for r in pool.runners),
               "explored": sum(r.learner.explored for r in pool.runners),
               "guessed": sum(r.learner.guessed for r in pool.runners),
               "plans_failed": pool.lag.plans_failed, "plans_failed_stale": pool.lag.plans_failed_stale,
               "stopped_early": pool.moves < ctx.moves and not (until is not None and pool.curriculum.p >= until)}
    finally:
        pool.close()
    out["moves_to"] = first_reach(rows, MARKS, "moves")
    out["moves_per_world_to"] = first_reach(rows, MARKS, "moves_per_world")
    out["curve"] = curve(rows, ("moves", "moves_per_world", "seconds", "p", "library"))
    return out


def run(ctx) -> dict:
    args = ctx.args
    counts = getattr(args, "workers", None) or ctx.params["workers"]
    delays = getattr(args, "delay", None) or ctx.params["delays"]
    seeds = [ctx.seed]  # several: --seeds, one process per seed
    until = getattr(args, "until", None)
    ctx.params.update(workers=counts, delays=delays, seeds=seeds, until=until)
    grid = [(n, d, s) for s in seeds for d in delays for n in counts]
    runs = []
    for k, (n, d, s) in enumerate(grid):
        ctx.log(f"N {n}, d {d}, seed {s}: {ctx.moves:,} moves" + (f" or p {until:g}" if until else ""))
        r = run_config(ctx, n, d, s, until, 1.0 / (len(grid) - k))
        runs.append(r)
        with open(ctx.out / "configs.jsonl", "a") as f:  # each configuration as it ends: a long grid keeps what it ran
            f.write(json.dumps({k: v for k, v in r.items() if k != "curve"}) + "\n")
        ctx.log(f"N {n}, d {d}, seed {s}: p {r['p']:.1f} (max {r['max_p']:.1f}) after {r['moves']:,} moves, "
                f"{r['moves_per_s']:.0f} moves/s; to p 50: {r['moves_to']['50']}")
    table = summarise(runs, counts, delays)
    plot(ctx, runs, counts, delays, seeds)
    head = "; ".join(f"d {d}: " + ", ".join(f"N {n} {_fmt(table[str(d)][str(n)]['25'])}/{_fmt(table[str(d)][str(n)]['50'])}"
                                            for n in counts) for d in delays)
    return {"runs": runs, "moves_to_mean": table, "marks": list(MARKS), "seed_stride": SEED_STRIDE,
            "log_every": LOG_EVERY, "headline": "mean total moves to p 25/50: " + head}


def _fmt(v) -> str:
    return "-" if v is None else f"{v:,.0f}"


def summarise(runs: list[dict], counts, delays) -> dict:
    """Mean total moves to each mark per (d, N) over the seeds that reached it, and how many did."""
    table: dict = {}
    for d in delays:
        for n in counts:
            mine = [r for r in runs if r["workers"] == n and r["delay"] == d]
            cell = {}
            for m in MARKS:
                hits = [r["moves_to"][str(m)] for r in mine if r["moves_to"][str(m)] is not None]
                cell[str(m)] = float(np.mean(hits)) if hits and len(hits) == len(mine) else None
                cell[f"{m}_reached"] = f"{len(hits)}/{len(mine)}"
            table.setdefault(str(d), {})[str(n)] = cell
    return table


def plot(ctx, runs, counts, delays, seeds) -> None:
    """p against total moves per N (smallest and largest d, first seed); total moves to p = 25
    and 50 against N per d and seed."""
    s0 = seeds[0]
    panels = [{"title": f"p against total moves, d = {d} (seed {s0})", "xlabel": "pooled moves", "ylabel": "progress p",
               "lines": {f"N {r['workers']}": (r["curve"]["moves"], r["curve"]["p"])
                         for r in runs if r["delay"] == d and r["seed"] == s0}}
              for d in dict.fromkeys((delays[0], delays[-1]))]
    marks = {}
    for m in ("25", "50"):
        for d in delays:
            for seed in seeds:  # per seed: a run stuck on the early plateau leaves its gap, not a biased mean
                hit = {r["workers"]: r["moves_to"][m] for r in runs if r["delay"] == d and r["seed"] == seed}
                xs = [n for n in counts if hit.get(n) is not None]
                if xs:
                    marks[f"p {m}, d = {d}, seed {seed}"] = (xs, [hit[n] for n in xs])
    panels.append({"title": "total moves to p = 25 and 50 against N", "xlabel": "Worlds N (log scale)",
                   "ylabel": "pooled moves", "lines": marks, "logx": True, "marker": "o"})
    plot_panels(ctx.out / "pooling-sim.png", panels,
                title=f"Pooling simulated: N Worlds, one library lagging d moves, one curriculum ({ctx.world})")
