"""`slearn bench pipeline`: moves/s over Zenoh against one process, the hop's parts; workers; engine capacity.

Side by side in one run, medians over ``--repeats`` alternating runs:

1. one World (the arm in the kinematic motion, or the planar world) and its Planner in one
   process (`slearn learn`'s serial runner) against the same World and Planner as separate
   processes (`slearn up`'s cluster): with the World and Planner as Zenoh peers linked
   straight to each other (the default), as clients of the router, and, with
   ``--topology two-routers``, behind a second router linked to the Engine's; ``hop_ms`` is
   the median of 1 / (Zenoh moves/s) - 1 / (in-process moves/s), what a move costs more over
   Zenoh, and the replica's lag is sampled during each run;
2. the hop's parts: one run of each kind with World and Planner as `slearn bench trace`,
   which time every part of a round trip (services/bench/trace.py);
3. aggregate moves/s with 1, 2 and 4 workers, with the CPU the processes used (cores);
4. the Engine's capacity under synthetic load (no physics, arm-shaped states): episodes/s
   ingested (batches of 64, journaled with fsync, acknowledged) and match queries/s, over
   Zenoh, from which docs/benchmarks.md estimates how many workers one Engine serves.

With ``--json`` the last line is one JSON object with ``inproc_moves_per_s``,
``zenoh_moves_per_s``, ``zenoh_client_moves_per_s``, ``hop_ms``, ``zenoh_client_hop_ms``,
``hop_parts`` (peer and client: ms a move of each part), ``ratio``, ``workers`` (worker count
-> aggregate moves/s), ``engine_episodes_per_s`` and ``engine_matches_per_s``; with
``--topology two-routers`` also ``two_routers_moves_per_s``, ``two_routers_hop_ms`` and
``two_routers_replica_lag_versions``.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

TICK = os.sysconf("SC_CLK_TCK")


ENGINE_SENDERS = 8
"""Ingest queries in flight in the Engine's load test: one per Planner's sender."""
ENGINE_TARGET_PER_S = 10_000
"""Episodes a second the Engine test offers at most (the target of one Engine's ingest)."""


def add_arguments(p) -> None:
    from slearn.services.common.inbox import add_spin_argument
    from slearn.services.common.zenoh_config import add_lowlatency_argument

    p.add_argument("--world", choices=("arm", "planar"), default="arm",
                   help="arm (in the kinematic motion, so that the hop shows) or planar (default: arm)")
    p.add_argument("--moves", type=int, default=1500, help="moves per measurement (default: 1500)")
    p.add_argument("--repeats", type=int, default=3, help="alternating in-process / Zenoh runs (default: 3)")
    p.add_argument("--workers", default="1,2,4", help="worker counts to measure (default: 1,2,4)")
    p.add_argument("--hot-paths", default="peer,client",
                   help="how the World and Planner reach each other, each measured: peer, client (default: both)")
    add_spin_argument(p)
    add_lowlatency_argument(p)
    p.add_argument("--topology", choices=("one-router", "two-routers"), default="one-router",
                   help="two-routers: also the same run through two routers linked as sites (docs/deploy.md)")
    p.add_argument("--engine-seconds", type=float, default=8.0, help="seconds per engine load test (default: 8)")
    p.add_argument("--engine-senders", type=int, default=ENGINE_SENDERS,
                   help=f"ingest queries in flight in the engine load test, as from that many Planners "
                        f"(default: {ENGINE_SENDERS})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    p.add_argument("--out", help="also write the JSON here")


def cpu_seconds(pids) -> float:
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])  # utime, stime
        except (FileNotFoundError, IndexError, ValueError):
            pass
    return total / TICK


WORLD_SETTINGS = {"arm": {"motion": "kinematic"}, "planar": {}}
"""The bench's World settings: the kinematic arm moves in about 0.5 ms, so the hop is visible."""


def settings_file(world: str, folder: Path) -> str | None:
    body = "".join(f'{k} = "{v}"\n' for k, v in WORLD_SETTINGS[world].items())
    if not body:
        return None
    path = folder / "settings.toml"
    path.write_text("[world]\n" + body)
    return str(path)


def inproc_moves_per_s(world: str, moves: int, seed: int) -> float:
    from slearn.services.runner_serial import LearnConfig, SerialRunner

    runner = SerialRunner(LearnConfig(world=world, moves=moves, seed=seed, log_every=10**9,
                                      world_config=dict(WORLD_SETTINGS[world])))
    try:
        t0 = time.perf_counter()
        summary = runner.run()
        return summary["moves"] / (time.perf_counter() - t0)
    finally:
        runner.close()


WARM_UP_S = 180.0
"""The longest wait for every World of a run to make its first 100 moves."""


def cluster_run(world: str, workers: int, moves: int, seed: int, hot_path: str = "peer", topology: str = "one-router",
                trace: Path | None = None, spin_us: float = 0.0, lowlatency: bool = False) -> dict:
    """Aggregate moves/s over ``moves`` moves after warm-up, the cores the processes used, and
    the replica's lag (the Engine's library version minus the Planner's asked just before,
    sampled every 0.2 s)."""
    from slearn.services.common.cluster import answered
    from slearn.services.runner_parallel import Monitor, TwoSites, UpCluster

    kind = TwoSites if topology == "two-routers" else UpCluster
    with tempfile.TemporaryDirectory() as tmp:
        settings = settings_file(world, Path(tmp))
        with kind(Path(tmp), world, workers, seed=seed, settings=settings, hot_path=hot_path, trace=trace,
                  spin_us=spin_us, lowlatency=lowlatency) as cluster:
            cluster.start_all()
            monitor, client = Monitor(cluster.session, cluster.ns), cluster.client(timeout=2.0)

            def total() -> int:
                monitor.poll()
                w = [x for m in monitor.latest.values() for x in m.get("worlds", {}).values()]
                return sum(x["moves"] for x in w) if len(w) == workers else -1

            deadline = time.monotonic() + WARM_UP_S
            while total() < 100 and time.monotonic() < deadline:  # warm-up: every world moving
                cluster.check()
                time.sleep(0.05)
            warmed = total()
            if warmed < 100:  # a figure from no moves would be a division by zero, or a lie
                monitor.close()
                logs = "".join(f"\n--- the last lines of {name}'s log:\n{proc.log_tail()}"
                               for name, proc in cluster.procs.items())
                raise SystemExit(f"bench pipeline: the {workers} World(s) made {max(warmed, 0)} moves within "
                                 f"the {WARM_UP_S:.0f} s warm-up (100 needed): no figure{logs}")
            pids = [p.pid for p in cluster.procs.values()]
            m0, t0, c0 = total(), time.perf_counter(), cpu_seconds(pids)
            lags = []
            while total() < m0 + moves and time.monotonic() < deadline:
                cluster.check()
                planner, engine = answered(lambda: client.planner_stats("p0")), answered(client.engine_stats)
                if engine and planner:  # a busy service may not answer within the timeout
                    lags.append((time.perf_counter(), engine["library"]["version"], planner["version"]))
                time.sleep(0.2)
            m1, t1, c1 = total(), time.perf_counter(), cpu_seconds(pids)
            monitor.close()
    lag = statistics.fmean(e - p for _, e, p in lags) if lags else None
    # In seconds: the lag in versions over the rate at which the Engine made them.
    rate = (lags[-1][1] - lags[0][1]) / (lags[-1][0] - lags[0][0]) if len(lags) > 1 and lags[-1][0] > lags[0][0] else 0
    return {"moves_per_s": (m1 - m0) / (t1 - t0), "cores": (c1 - c0) / (t1 - t0), "replica_lag_versions": lag,
            "replica_lag_s": lag / rate if lag is not None and rate > 0 else None}


def hop_ms(zenoh_rate: float, inproc_rate: float) -> float:
    """What a move over Zenoh costs more than in one process, in ms."""
    return (1 / zenoh_rate - 1 / inproc_rate) * 1e3


def traced_parts(world: str, moves: int, seed: int, hot_path: str, spin_us: float = 0.0, lowlatency: bool = False) -> dict:
    """One run of World and Planner as `slearn bench trace`: the hop split into its parts."""
    from slearn.services.bench.trace import hop_parts

    with tempfile.TemporaryDirectory() as tmp:
        cluster_run(world, 1, moves, seed, hot_path, trace=Path(tmp), spin_us=spin_us, lowlatency=lowlatency)
        return hop_parts(json.loads((Path(tmp) / "w0.json").read_text()), json.loads((Path(tmp) / "p0.json").read_text()))


def synthetic_episodes(n: int, seed: int) -> list[dict]:
    from slearn.shared import schemas as S
    from slearn.services.bench.arm_like_states import ArmLikeStates
    from slearn.shared.channels import arm_layout

    layout = arm_layout()
    states = ArmLikeStates(seed).states(n * 11)
    rng = np.random.default_rng(seed)
    eps, flag = [], layout.offset("goal")
    for i in range(n):
        trail = [s[s != flag] for s in states[i * 11 : i * 11 + 11]]  # the goal flag only where the goal is
        goal = bool(rng.random() < 0.3)
        if goal:
            trail[-1] = np.append(trail[-1], flag).astype(layout.dtype)
        eps.append({"t": "episode", "id": f"bench:{seed}:{i}", "worker": "bench", "progress": 0.0, "goal": goal,
                    "states": S.encode_states(layout, trail),
                    "commands": rng.integers(0, 33, 70).astype(np.uint8).tobytes(), "plans": []})
    return eps


def engine_capacity(seconds: float, seed: int, senders: int = ENGINE_SENDERS) -> dict:
    from slearn.services.common.cluster import Cluster
    from slearn.shared import keys
    from slearn.shared import schemas as S
    from slearn.services.bench.arm_like_states import ArmLikeStates
    from slearn.shared.channels import arm_layout

    layout = arm_layout()
    # Enough for the whole test at 1.5 times the target rate (10,000 a second), and that the
    # first batches (warm-up) weigh little: an Engine that runs out of episodes before the
    # clock stops is measured on a smaller library than the test's, which flatters it.
    episodes = synthetic_episodes(max(16000, int(1.5 * ENGINE_TARGET_PER_S * seconds)), seed)
    queries = ArmLikeStates(seed + 1).states(500)
    with tempfile.TemporaryDirectory() as tmp, Cluster(tmp, world="arm") as cluster:
        cluster.router()
        cluster.engine()
        session, client = cluster.session, cluster.client(timeout=10)
        key = keys.key(cluster.ns, keys.ENGINE_INGEST, keys.DEFAULT_ENGINE)
        sent = [0]
        lock = threading.Lock()
        # Packed before the clock starts: the test measures the Engine, and on this machine the
        # senders' packing would take CPU from it (each Planner packs its own on its own core).
        batches = [S.pack({"t": "batch", "episodes": episodes[i : i + 64]}) for i in range(0, len(episodes) - 63, 64)]
        del episodes

        def ingest_worker(k: int, stop_at: float):  # one Planner's sender: one query in flight
            j = k
            while time.monotonic() < stop_at and j < len(batches):
                for r in session.get(key, payload=batches[j], timeout=10):
                    if r.ok is not None:
                        with lock:
                            sent[0] += len(S.unpack(r.ok.payload.to_bytes(), S.Limit.ACK)["ids"])
                j += senders

        t0 = time.monotonic()
        threads = [threading.Thread(target=ingest_worker, args=(k, t0 + seconds)) for k in range(senders)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        ingest_s = time.monotonic() - t0
        ep_rate = sent[0] / ingest_s
        library = client.engine_stats()["library"]
        done = [0]

        def match_worker(k: int, stop_at: float):
            j = k
            while time.monotonic() < stop_at:
                client.match(layout, [queries[j % len(queries)]])
                with lock:
                    done[0] += 1
                j += 2

        t0 = time.monotonic()
        threads = [threading.Thread(target=match_worker, args=(k, t0 + seconds)) for k in range(2)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        match_rate = done[0] / (time.monotonic() - t0)
    return {"engine_episodes_per_s": ep_rate, "engine_matches_per_s": match_rate, "engine_ingest_s": ingest_s,
            "engine_library_sequences": library["sequences"], "engine_library_states": library["states"],
            "engine_episodes": library["episodes"]}


def print_parts(name: str, parts: dict) -> None:
    print(f"{name}: {parts['moves']} moves and {parts['resets']} resets traced, {parts['traced_moves_per_s']:.0f} moves/s; "
          f"hop {parts['hop_ms']:.3f} ms a move (sum of medians {parts['hop_p50_ms']:.3f})", flush=True)
    for k, v in parts["parts"].items():
        p50 = parts["p50"].get(k)
        print(f"    {k:16s} {v:7.3f} ms a move" + (f"   median {p50:.3f}" if p50 is not None else ""), flush=True)


def main(args) -> int:
    counts = [int(x) for x in args.workers.split(",") if x]
    hot_paths = [h for h in args.hot_paths.split(",") if h]
    if not hot_paths or set(hot_paths) - {"peer", "client"}:
        raise SystemExit("--hot-paths takes peer, client or both")
    inproc, runs = [], {h: [] for h in hot_paths}
    if args.topology == "two-routers":
        runs["two-routers"] = []
    for r in range(args.repeats):
        inproc.append(inproc_moves_per_s(args.world, args.moves, args.seed + r))
        line = f"run {r + 1}: in-process {inproc[-1]:7.1f} moves/s"
        for name, got in runs.items():
            hot, topo = ("peer", name) if name == "two-routers" else (name, "one-router")
            got.append(cluster_run(args.world, 1, args.moves, args.seed + r, hot, topo, spin_us=args.spin_us,
                                   lowlatency=args.lowlatency))
            line += f"   {name} {got[-1]['moves_per_s']:7.1f}"
        print(line, flush=True)
    med = statistics.median
    result = {"world": args.world, "world_settings": WORLD_SETTINGS[args.world], "spin_us": args.spin_us,
              "lowlatency": args.lowlatency,
              "inproc_moves_per_s": med(inproc), "inproc_runs": inproc}
    for name, got in runs.items():
        rates = [g["moves_per_s"] for g in got]
        key = {"peer": "zenoh", "client": "zenoh_client", "two-routers": "two_routers"}[name]
        result[f"{key}_moves_per_s"], result[f"{key}_runs"] = med(rates), rates
        result[f"{key}_hop_ms"] = med(hop_ms(z, i) for z, i in zip(rates, inproc))
        for lag in ("replica_lag_versions", "replica_lag_s"):
            result[f"{key}_{lag}"] = med(g[lag] or 0.0 for g in got)
    first = "zenoh" if "peer" in runs else "zenoh_client"  # the default hot path's, when it ran
    result["hop_ms"], result["ratio"] = result[f"{first}_hop_ms"], result[f"{first}_moves_per_s"] / med(inproc)
    result.pop("zenoh_hop_ms", None)
    line = f"median: in-process {med(inproc):.1f} moves/s"
    for key, name in (("zenoh", "peers"), ("zenoh_client", "clients of the router")):
        if f"{key}_moves_per_s" in result:
            hop = result["hop_ms"] if key == "zenoh" else result[f"{key}_hop_ms"]
            line += f"; {name} {result[f'{key}_moves_per_s']:.1f}, hop {hop:.3f} ms a move"
    print(line, flush=True)
    if "two_routers_moves_per_s" in result:
        print(f"two routers: {result['two_routers_moves_per_s']:.1f} moves/s, replica lag "
              f"{result['two_routers_replica_lag_versions']:.2f} versions, {result['two_routers_replica_lag_s']:.3f} s "
              f"(one router: {result['zenoh_replica_lag_versions']:.2f}, {result['zenoh_replica_lag_s']:.3f} s)",
              flush=True)
    result["hop_parts"] = {}
    for hot in hot_paths:
        result["hop_parts"][hot] = parts = traced_parts(args.world, args.moves, args.seed, hot, args.spin_us,
                                                        args.lowlatency)
        print_parts(f"hop parts ({hot})", parts)
    result["workers"], result["workers_cpu_cores"] = {}, {}
    for n in counts:
        got = cluster_run(args.world, n, args.moves * n, args.seed)
        result["workers"][str(n)], result["workers_cpu_cores"][str(n)] = got["moves_per_s"], got["cores"]
        print(f"{n} worker(s): {got['moves_per_s']:7.1f} moves/s in all, {got['cores']:.2f} cores busy", flush=True)
    result.update(engine_capacity(args.engine_seconds, args.seed, args.engine_senders))
    result["engine_senders"] = args.engine_senders
    print(f"engine: {result['engine_episodes_per_s']:.0f} episodes/s ingested (journaled), "
          f"{result['engine_matches_per_s']:.0f} matches/s at {result['engine_library_states']} states", flush=True)
    per_worker = result["inproc_moves_per_s"] / 10  # episodes/s of one worker, 10-move tasks at worst
    result["workers_one_engine_serves"] = result["engine_episodes_per_s"] / max(per_worker, 1e-9)
    print(f"=> one engine keeps up with about {result['workers_one_engine_serves']:.0f} workers "
          f"(each at most {per_worker:.0f} episodes/s)", flush=True)
    line = json.dumps(result)
    if args.out:
        Path(args.out).write_text(line + "\n")
    if args.json:
        print(line)
    return 0
