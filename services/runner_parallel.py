"""`slearn up`: the embedded default: router, engine, planner(s) and N worlds, each its own process.

The parallel runner of the system (Sample Factory's ``runner_parallel``): the same services
a user starts by hand on several machines, started here on one, talking over a local Zenoh
router on loopback with multicast scouting off. It shows one live progress line (moves,
moves/s, p per world and overall, success rate over the last 100 moves, library size),
stops cleanly after ``--moves`` or ``--minutes`` or on Ctrl-C (the engine saves the
library), and writes into the run folder ``metrics.jsonl``, ``progress.png`` (the paper's
Fig. 4: progress p against moves, overall and per world), ``summary.json`` and the logs of
every process (``logs/``). The library stays in ``engine/`` for the next run or for
`slearn engine --data`.

    slearn up --workers 2 --moves 20000
    slearn up --world planar --workers 4 --planners 2 --minutes 5
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from pathlib import Path

from slearn.services.common.cluster import Cluster, answered
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.metrics import MetricsLog, ProgressPrinter, plot_progress

log = logging.getLogger("slearn.up")


def add_arguments(p) -> None:
    p.add_argument("--workers", type=int, default=2, help="World workers (default: 2)")
    p.add_argument("--planners", type=int, default=1, help="Planner processes; worlds are dealt out (default: 1)")
    p.add_argument("--world", default="arm", help="World kind: arm (PyBullet) or planar (default: arm)")
    p.add_argument("--moves", type=int, default=None, help="stop after this many moves in all (default: 20000)")
    p.add_argument("--minutes", type=float, default=None, help="stop after this many minutes")
    p.add_argument("--port", type=int, default=0, help="router port on 127.0.0.1 (default: a free one)")
    p.add_argument("--namespace", default=keys.DEFAULT_NAMESPACE, help="experiment namespace (default: default)")
    p.add_argument("--seed", type=int, default=0, help="base seed of worlds and planners (default: 0)")
    p.add_argument("--settings", help="TOML settings passed to every service (see deploy/slearn.toml)")
    p.add_argument("--rematch", action="store_true", help="planners re-match at every move")
    p.add_argument("--out", help="run folder (default: runs/up-<world>-<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress line")


class UpCluster(Cluster):
    """The processes of one `slearn up`: a router, the Engine, the Planners and the Worlds.

    Seeds: World ``w<i>`` gets ``seed + i``, Planner ``p<k>`` gets ``seed + 1000 + k``.
    """

    def __init__(self, out: Path, world: str, workers: int, planners: int = 1, port: int = 0,
                 namespace: str = keys.DEFAULT_NAMESPACE, seed: int = 0, settings: str | None = None,
                 rematch: bool = False):
        super().__init__(out, namespace=namespace, world=world, port=port,
                         flags=["--settings", settings] if settings else [])
        self.out = out
        self.workers, self.n_planners = workers, max(1, min(planners, workers))
        self.seed, self.rematch = seed, rematch
        self.world_ids = [f"w{i}" for i in range(workers)]

    def planner_worlds(self, k: int) -> list[str]:
        return self.world_ids[k :: self.n_planners]

    def start_all(self) -> None:
        """Router, Engine, Planners, Worlds: each tier started together and ready before the next."""
        self.router()
        self.engine()
        for k in range(self.n_planners):
            # One planner drives every World it finds, so a worker started by hand joins the run;
            # several planners share the Worlds out between them.
            worlds = "all" if self.n_planners == 1 else ",".join(self.planner_worlds(k))
            self.planner(f"p{k}", worlds, *(["--rematch"] if self.rematch else []), seed=self.seed + 1000 + k,
                         wait=False)
        self.wait_ready()
        for i, wid in enumerate(self.world_ids):
            self.world(wid, seed=self.seed + i, wait=False)
        self.wait_ready()


class Monitor:
    """Listens to the planners' progress and the engine's stats: the live figures of the run."""

    def __init__(self, session, namespace: str):
        import zenoh

        self.session = session
        self.ns = namespace
        self.sub = session.declare_subscriber(keys.key(namespace, keys.PLANNER_PROGRESS),
                                              zenoh.handlers.RingChannel(256))
        self.latest: dict[str, dict] = {}
        self.library = 0

    def poll(self) -> None:
        while True:
            sample = self.sub.try_recv()
            if sample is None:
                break
            try:
                msg = S.unpack(sample.payload.to_bytes(), S.Limit.PROGRESS)
                self.latest[str(msg["planner"])] = msg
            except (S.ProtocolError, KeyError):
                continue

    def engine_stats(self) -> dict | None:
        from slearn.services.client.client import ProtocolClient

        return answered(ProtocolClient(self.session, self.ns, timeout=2.0).engine_stats)

    def row(self, t0: float, world_ids: list[str]) -> dict:
        """The run's figures now; worlds are the ones started plus any that joined by hand."""
        worlds = {}
        for msg in self.latest.values():
            worlds.update(msg.get("worlds", {}))
        ids = [*world_ids, *sorted(set(worlds) - set(world_ids))]
        ps = [worlds[w]["p"] if w in worlds else 0.0 for w in ids]
        rates = [worlds[w]["success_rate"] for w in ids if w in worlds]
        moves = sum(int(m.get("moves", 0)) for m in self.latest.values())
        elapsed = time.monotonic() - t0
        library = max([int(m.get("library", 0)) for m in self.latest.values()] or [0])
        return {"moves": moves, "seconds": round(elapsed, 2), "moves_per_s": moves / max(elapsed, 1e-9),
                "p": sum(ps) / len(ps) if ps else 0.0, "p_workers": ps, "p_by_world": dict(zip(ids, ps)),
                "success_rate": sum(rates) / len(rates) if rates else 0.0, "library": library,
                "pending_episodes": sum(int(m.get("pending_episodes", 0)) for m in self.latest.values())}

    def close(self) -> None:
        self.sub.undeclare()


def run(args, stop: threading.Event) -> dict:
    out = Path(args.out or f"runs/up-{args.world}-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    budget = args.moves if args.moves is not None else (None if args.minutes else 20000)
    cluster = UpCluster(out, args.world, args.workers, args.planners, args.port, args.namespace, args.seed,
                        args.settings, args.rematch)
    printer = ProgressPrinter(quiet=args.quiet, interval=1.0)
    metrics = MetricsLog(out / "metrics.jsonl")
    print(f"slearn up: router {cluster.endpoint}, engine, {cluster.n_planners} planner(s), {args.workers} "
          f"{args.world} world(s); run folder {out}", flush=True)
    if cluster.n_planners == 1:
        print(f"add a worker: slearn world --world {args.world} --id w{args.workers} --connect {cluster.endpoint}"
              f"{'' if args.namespace == keys.DEFAULT_NAMESPACE else ' --namespace ' + args.namespace}", flush=True)
    row: dict = {}
    engine_errors = None
    try:
        cluster.start_all()
        monitor = Monitor(cluster.session, args.namespace)
        t0 = None
        deadline = time.monotonic() + args.minutes * 60 if args.minutes else None
        last_row = 0.0
        while not stop.is_set():
            time.sleep(0.2)
            cluster.check()
            monitor.poll()
            if t0 is None:
                if monitor.latest:
                    t0 = time.monotonic()  # the clock starts when the first planner reports
                continue
            now = time.monotonic()
            if now - last_row >= 1.0:
                last_row = now
                row = monitor.row(t0, cluster.world_ids)
                metrics.write(row)
                printer(row)
            if (budget is not None and row.get("moves", 0) >= budget) or (deadline and now >= deadline):
                break
        monitor.poll()
        if t0 is not None:
            row = monitor.row(t0, cluster.world_ids)
            engine = monitor.engine_stats()
            if engine is not None:
                row["library"] = engine["library"]["sequences"]
                engine_errors = engine["errors"]
            metrics.write(row)
            printer(row, force=True)
        monitor.close()
    finally:
        codes = cluster.close()
        metrics.close()
    summary = {**row, "workers": args.workers, "planners": cluster.n_planners, "world": args.world,
               "engine_errors": engine_errors, "exit_codes": codes, "run_folder": str(out)}
    if engine_errors:
        print(f"the engine rejected requests: {engine_errors} (see {out / 'logs' / 'engine.log'})", flush=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if metrics.rows:
        runs = {"overall": metrics.rows}
        for wid in dict.fromkeys(w for r in metrics.rows for w in r["p_by_world"]):
            runs[wid] = [{"moves": r["moves"], "p": r["p_by_world"][wid]} for r in metrics.rows if wid in r["p_by_world"]]
        plot_progress(runs, out / "progress.png", title=f"Progress p against moves: {args.workers} {args.world} worlds")
    print(f"stopped; run folder: {out} (metrics.jsonl, progress.png, summary.json, logs/, engine/)", flush=True)
    return summary


def main(args) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    summary = run(args, stop)
    bad = {k: v for k, v in summary["exit_codes"].items() if v not in (0, None)}
    if bad:
        print(f"processes that did not exit cleanly: {bad}", flush=True)
    return 0 if not bad else 1
