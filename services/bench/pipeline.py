"""`slearn bench pipeline`: moves/s over Zenoh against one process; workers; engine capacity.

Side by side in one run, medians over ``--repeats`` alternating runs:

1. one arm World and its Planner in one process (`slearn learn`'s serial runner) against the
   same World and Planner as separate processes over a Zenoh router (`slearn up`'s
   cluster): moves/s of each and their ratio (the hot path over Zenoh costs two hops);
2. aggregate moves/s with 1, 2 and 4 workers, with the CPU the processes used (cores);
3. the Engine's capacity under synthetic load (no physics, arm-shaped states): episodes/s
   ingested (batches of 64, journaled with fsync) and match queries/s, over Zenoh, from
   which docs/benchmarks.md estimates how many workers one Engine serves.

With ``--json`` the last line is one JSON object with ``inproc_moves_per_s``,
``zenoh_moves_per_s``, ``ratio``, ``workers`` (worker count -> aggregate moves/s),
``engine_episodes_per_s`` and ``engine_matches_per_s``.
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


def add_arguments(p) -> None:
    p.add_argument("--moves", type=int, default=1500, help="moves per measurement (default: 1500)")
    p.add_argument("--repeats", type=int, default=3, help="alternating in-process / Zenoh runs (default: 3)")
    p.add_argument("--workers", default="1,2,4", help="worker counts to measure (default: 1,2,4)")
    p.add_argument("--engine-seconds", type=float, default=8.0, help="seconds per engine load test (default: 8)")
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


def inproc_moves_per_s(moves: int, seed: int) -> float:
    from slearn.services.runner_serial import LearnConfig, SerialRunner

    runner = SerialRunner(LearnConfig(world="arm", moves=moves, seed=seed, log_every=10**9))
    try:
        t0 = time.perf_counter()
        summary = runner.run()
        return summary["moves"] / (time.perf_counter() - t0)
    finally:
        runner.close()


def cluster_moves_per_s(workers: int, moves: int, seed: int) -> tuple[float, float]:
    """Aggregate moves/s over ``moves`` moves after warm-up, and the cores the processes used."""
    from slearn.services.runner_parallel import Monitor, UpCluster

    with tempfile.TemporaryDirectory() as tmp, UpCluster(Path(tmp), "arm", workers, seed=seed) as cluster:
        cluster.start_all()
        monitor = Monitor(cluster.session, cluster.ns)

        def total() -> int:
            monitor.poll()
            w = [x for m in monitor.latest.values() for x in m.get("worlds", {}).values()]
            return sum(x["moves"] for x in w) if len(w) == workers else -1

        deadline = time.monotonic() + 120
        while total() < 100 and time.monotonic() < deadline:  # warm-up: every world moving
            cluster.check()
            time.sleep(0.05)
        pids = [p.pid for p in cluster.procs.values()]
        m0, t0, c0 = total(), time.perf_counter(), cpu_seconds(pids)
        while total() < m0 + moves and time.monotonic() < deadline:
            cluster.check()
            time.sleep(0.05)
        m1, t1, c1 = total(), time.perf_counter(), cpu_seconds(pids)
        monitor.close()
    return (m1 - m0) / (t1 - t0), (c1 - c0) / (t1 - t0)


def synthetic_episodes(n: int, seed: int) -> list[dict]:
    from slearn.shared import schemas as S
    from slearn.services.bench.arm_like_states import ArmLikeStates
    from slearn.shared.channels import arm_layout

    layout = arm_layout()
    states = ArmLikeStates(seed).states(n * 11)
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        trail = states[i * 11 : i * 11 + 11]
        goal = bool(rng.random() < 0.3)
        if goal:
            trail[-1] = np.append(trail[-1], layout.offset("goal")).astype(layout.dtype)
        eps.append({"t": "episode", "id": f"bench:{seed}:{i}", "worker": "bench", "progress": 0.0, "goal": goal,
                    "states": [S.encode_state(layout, s) for s in trail],
                    "commands": rng.integers(0, 33, 70).astype(np.uint8).tobytes(), "plans": []})
    return eps


def engine_capacity(seconds: float, seed: int) -> dict:
    from slearn.services.common.cluster import Cluster
    from slearn.shared import keys
    from slearn.shared import schemas as S
    from slearn.services.bench.arm_like_states import ArmLikeStates
    from slearn.shared.channels import arm_layout

    layout = arm_layout()
    episodes = synthetic_episodes(4000, seed)
    queries = ArmLikeStates(seed + 1).states(500)
    with tempfile.TemporaryDirectory() as tmp, Cluster(tmp, world="arm") as cluster:
        cluster.router()
        cluster.engine()
        session, client = cluster.session, cluster.client(timeout=10)
        key = keys.key(cluster.ns, keys.ENGINE_INGEST, keys.DEFAULT_ENGINE)
        sent = [0]
        lock = threading.Lock()

        def ingest_worker(k: int, stop_at: float):
            i = k * 64
            while time.monotonic() < stop_at and i + 64 <= len(episodes):
                batch = episodes[i : i + 64]
                for r in session.get(key, payload=S.pack({"t": "batch", "episodes": batch}), timeout=10):
                    if r.ok is not None:
                        with lock:
                            sent[0] += len(S.unpack(r.ok.payload.to_bytes(), S.Limit.ACK)["ids"])
                i += 2 * 64

        t0 = time.monotonic()
        threads = [threading.Thread(target=ingest_worker, args=(k, t0 + seconds)) for k in range(2)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        ep_rate = sent[0] / (time.monotonic() - t0)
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
    return {"engine_episodes_per_s": ep_rate, "engine_matches_per_s": match_rate,
            "engine_library_sequences": library["sequences"], "engine_library_states": library["states"],
            "engine_episodes": library["episodes"]}


def main(args) -> int:
    counts = [int(x) for x in args.workers.split(",") if x]
    inproc, zen = [], []
    for r in range(args.repeats):
        inproc.append(inproc_moves_per_s(args.moves, args.seed + r))
        zen.append(cluster_moves_per_s(1, args.moves, args.seed + r)[0])
        print(f"run {r + 1}: in-process {inproc[-1]:7.1f} moves/s   over Zenoh {zen[-1]:7.1f} moves/s", flush=True)
    result = {"inproc_moves_per_s": statistics.median(inproc), "zenoh_moves_per_s": statistics.median(zen)}
    result["ratio"] = result["zenoh_moves_per_s"] / result["inproc_moves_per_s"]
    result["inproc_runs"], result["zenoh_runs"] = inproc, zen
    print(f"median: in-process {result['inproc_moves_per_s']:.1f}, Zenoh {result['zenoh_moves_per_s']:.1f} moves/s, "
          f"ratio {result['ratio']:.2f}", flush=True)
    result["workers"], result["workers_cpu_cores"] = {}, {}
    for n in counts:
        rate, cores = cluster_moves_per_s(n, args.moves * n, args.seed)
        result["workers"][str(n)], result["workers_cpu_cores"][str(n)] = rate, cores
        print(f"{n} worker(s): {rate:7.1f} moves/s in all, {cores:.2f} cores busy", flush=True)
    result.update(engine_capacity(args.engine_seconds, args.seed))
    print(f"engine: {result['engine_episodes_per_s']:.0f} episodes/s ingested (journaled), "
          f"{result['engine_matches_per_s']:.0f} matches/s at {result['engine_library_states']} states", flush=True)
    per_worker = result["inproc_moves_per_s"] / 10  # episodes/s of one worker, 10-move tasks at worst
    result["workers_one_engine_serves"] = result["engine_episodes_per_s"] / max(per_worker, 1e-9)
    print(f"=> one engine keeps up with about {result['workers_one_engine_serves']:.0f} arm workers "
          f"(each at most {per_worker:.0f} episodes/s)", flush=True)
    line = json.dumps(result)
    if args.out:
        Path(args.out).write_text(line + "\n")
    if args.json:
        print(line)
    return 0
