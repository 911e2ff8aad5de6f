"""`slearn up`: the embedded default: router, engine, planner(s) and N worlds, each its own process.

The parallel runner of the system (Sample Factory's ``runner_parallel``): the same services
a user starts by hand on several machines, started here on one, talking over a local Zenoh
router on loopback with multicast scouting off. It shows one live progress line (moves,
moves/s, p per world and overall, success rate over the last 100 moves, library size,
restarts; under the pool's curriculum, the default, p is the pool's one p and n_s its
successes in the last 100 moves of all Worlds), stops cleanly after ``--moves`` or ``--minutes`` or on Ctrl-C / SIGTERM (the
engine saves the library), and writes into the run folder ``metrics.jsonl``,
``progress.png`` (the paper's Fig. 4: progress p against moves, overall and per world),
``summary.json`` and the logs of every process (``logs/``). The library stays in
``engine/`` for the next run or for `slearn engine --data`.

It supervises what it started (services.common.cluster.Supervisor): a service that dies is
started again after a backoff and counted; a service that keeps failing stops the run, and
the summary and Fig. 4 are still written, with the reason. A run folder that holds a run
is continued only with ``--resume`` (moves and the library go on where they were).

    slearn up --workers 2 --moves 20000
    slearn up --world planar --workers 4 --planners 2 --minutes 5
    slearn up --out runs/long --resume --minutes 60
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from pathlib import Path

from slearn.services.common.cluster import (Cluster, RestartPolicy, ServiceDied, Supervisor, answered, free_port,
                                            listening)
from slearn.services.common.inbox import add_spin_argument
from slearn.services.common.zenoh_config import add_lowlatency_argument
from slearn.services.common.lifecycle import stop_event
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.metrics import MetricsLog, ProgressPrinter, plot_progress

log = logging.getLogger("slearn.up")


def add_arguments(p) -> None:
    p.add_argument("--workers", type=int, default=2, help="World workers (default: 2)")
    p.add_argument("--planners", type=int, default=1, help="Planner processes; worlds are dealt out (default: 1)")
    p.add_argument("--world", default="arm", help="World kind: arm (PyBullet) or planar (default: arm)")
    p.add_argument("--moves", type=int, default=None,
                   help="stop after this many moves, counted from where a resumed run was (default: 20000)")
    p.add_argument("--minutes", type=float, default=None, help="stop after this many minutes")
    p.add_argument("--port", type=int, default=0, help="router port on 127.0.0.1 (default: a free one)")
    p.add_argument("--namespace", default=keys.DEFAULT_NAMESPACE, help="experiment namespace (default: default)")
    p.add_argument("--seed", type=int, default=0, help="base seed of worlds and planners (default: 0)")
    p.add_argument("--settings", help="TOML settings passed to every service (see deploy/slearn.toml)")
    p.add_argument("--rematch", action="store_true", help="planners re-match at every move")
    p.add_argument("--hot-path", choices=HOT_PATHS, default="peer",
                   help="worlds and planners as Zenoh peers linked straight to each other, or as clients "
                        "of the router (default: peer)")
    add_spin_argument(p)
    add_lowlatency_argument(p)
    p.add_argument("--out", help="run folder (default: runs/up-<world>-<time>)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out: its library, its moves, its metrics (without it a folder "
                        "that holds a run is refused)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    d = RestartPolicy()
    g = p.add_argument_group("supervision (a crashed service is started again)")
    g.add_argument("--restart-backoff", type=float, default=d.backoff_s, metavar="S",
                   help=f"wait before the first restart of a service, doubling with each (default: {d.backoff_s:g})")
    g.add_argument("--restart-backoff-max", type=float, default=d.backoff_max_s, metavar="S",
                   help=f"longest wait before a restart (default: {d.backoff_max_s:g})")
    g.add_argument("--max-restarts", type=int, default=d.max_restarts, metavar="N",
                   help=f"restarts of one service within --restart-window before the run stops "
                        f"(default: {d.max_restarts})")
    g.add_argument("--restart-window", type=float, default=d.window_s, metavar="S",
                   help=f"seconds over which restarts are counted (default: {d.window_s:g})")


def with_defaults(args) -> argparse.Namespace:
    """``args`` with every flag it lacks at its default (callers such as experiments give a few)."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return argparse.Namespace(**{**vars(parser.parse_args([])), **vars(args)})


HOT_PATHS = ("peer", "client")
"""How Worlds and Planners reach each other: straight (Zenoh peers) or through the router."""


class UpCluster(Cluster):
    """The processes of one `slearn up`: a router, the Engine, the Planners and the Worlds.

    Seeds: World ``w<i>`` gets ``seed + i``, Planner ``p<k>`` gets ``seed + 1000 + k``.
    """

    def __init__(self, out: Path, world: str, workers: int, planners: int = 1, port: int = 0,
                 namespace: str = keys.DEFAULT_NAMESPACE, seed: int = 0, settings: str | None = None,
                 rematch: bool = False, hot_path: str = "peer", trace: Path | None = None, spin_us: float = 0.0,
                 lowlatency: bool = False):
        super().__init__(out, namespace=namespace, world=world, port=port,
                         flags=(["--settings", settings] if settings else []) + (["--lowlatency"] if lowlatency else []))
        self.router_flags = ["--lowlatency"] if lowlatency else []
        """Zenoh's low-latency transport: every session the run starts uses it, the routers too."""
        self.out = out
        self.workers, self.n_planners = workers, max(1, min(planners, workers))
        self.seed, self.rematch = seed, rematch
        self.world_ids = [f"w{i}" for i in range(workers)]
        if hot_path not in HOT_PATHS:
            raise ValueError(f"hot_path must be one of {HOT_PATHS}")
        # Peers: each World and Planner also listens on loopback and links straight to the
        # others it learns of from the router, so states and commands skip the router.
        self.hot_flags = ["--mode", "peer"] if hot_path == "peer" else []
        if spin_us:  # the Worlds and Planners spin for their next message (services/common/inbox.py)
            self.hot_flags += ["--spin-us", f"{spin_us:g}"]
        self.trace = trace
        """A folder: Worlds and Planners run as `slearn bench trace` and write their timings there."""

    def planner_worlds(self, k: int) -> list[str]:
        return self.world_ids[k :: self.n_planners]

    def _hot(self, name: str, kind: str) -> tuple[list[str], dict]:
        """A World's or Planner's flags (peer mode), and its command when it is traced."""
        if self.trace is None:
            return self.hot_flags, {}
        return [*self.hot_flags, "--trace-out", str(self.trace / f"{name}.json")], {"command": ("bench", "trace", kind)}

    def start_all(self) -> None:
        """Router, Engine, Planners, Worlds: each tier started together and ready before the next."""
        self.router("router", *self.router_flags)
        self.engine()
        for k in range(self.n_planners):
            # One planner drives every World it finds, so a worker started by hand joins the run;
            # several planners share the Worlds out between them.
            worlds = "all" if self.n_planners == 1 else ",".join(self.planner_worlds(k))
            flags, how = self._hot(f"p{k}", "planner")
            self.planner(f"p{k}", worlds, *(["--rematch"] if self.rematch else []), *flags, seed=self.seed + 1000 + k,
                         wait=False, **how)
        self.wait_ready()
        for i, wid in enumerate(self.world_ids):
            flags, how = self._hot(wid, "world")
            self.world(wid, *flags, seed=self.seed + i, wait=False, **how)
        self.wait_ready()


class TwoSites(UpCluster):
    """`slearn up`'s processes over two Zenoh routers linked as sites (docs/deploy.md).

    Router A is the Engine's site; router B, the workers' site, connects to A (a zenoh session
    in router mode is a real router); the Planners and Worlds connect to B, so the hot path
    stays at site B and only episodes, library changes and queries cross the link.
    """

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.endpoint_b = f"tcp/127.0.0.1:{free_port()}"

    def endpoint_of(self, kind: str) -> str:
        return self.endpoint_b if kind in ("planner", "world") else self.endpoint

    def router(self, name: str = "router", *extra: str):
        a = super().router(name, *extra)
        self.add(f"{name}-b", "router", ["router", "--listen", self.endpoint_b, "--connect", self.endpoint, *extra],
                 listening(self.endpoint_b))
        return a


class Monitor:
    """Listens to the planners' progress and the engine's stats: the live figures of the run.

    Moves never go back: a Planner started again counts from 0, so what its previous run
    reported stays counted; ``moves_before`` and ``seconds_before`` carry a resumed run on.
    """

    def __init__(self, session, namespace: str, moves_before: int = 0, seconds_before: float = 0.0):
        import zenoh

        self.session = session
        self.ns = namespace
        self.sub = session.declare_subscriber(keys.key(namespace, keys.PLANNER_PROGRESS),
                                              zenoh.handlers.RingChannel(256))
        self.latest: dict[str, dict] = {}
        self.carried: dict[str, int] = {}  # planner -> moves of its earlier runs
        self.moves_before, self.seconds_before = moves_before, seconds_before
        self.rejected = 0
        self.library = 0

    def poll(self) -> None:
        while True:
            sample = self.sub.try_recv()
            if sample is None:
                break
            try:
                msg = S.unpack(sample.payload.to_bytes(), S.Limit.PROGRESS)
                pid, moves = S.field(msg, "planner", str), S.integer(msg, "moves", 0, 2**62)
                for w in S.field(msg, "worlds", dict).values():
                    S.number(w, "p", 0, 100), S.number(w, "success_rate", 0, 1)
                pool = S.field(msg, "pool", (dict, type(None)), None)
                if pool is not None:
                    S.decode_curriculum(pool)
            except (S.ProtocolError, AttributeError, TypeError) as e:
                self.rejected += 1
                log.warning("a progress message rejected: %s", e)
                continue
            last = self.latest.get(pid)
            if last is not None and moves < last["moves"]:
                self.carried[pid] = self.carried.get(pid, 0) + last["moves"]
            self.latest[pid] = msg

    def engine_stats(self) -> dict | None:
        from slearn.services.client.client import ProtocolClient

        return answered(ProtocolClient(self.session, self.ns, timeout=2.0).engine_stats)

    def moves(self) -> int:
        """Moves of this run so far, over every Planner and its restarts."""
        return sum(int(m["moves"]) for m in self.latest.values()) + sum(self.carried.values())

    def row(self, t0: float, world_ids: list[str]) -> dict:
        """The run's figures now; worlds are the ones started plus any that joined by hand."""
        worlds = {}
        for msg in self.latest.values():
            worlds.update(msg.get("worlds", {}))
        ids = [*world_ids, *sorted(set(worlds) - set(world_ids))]
        ps = [worlds[w]["p"] if w in worlds else 0.0 for w in ids]
        rates = [worlds[w]["success_rate"] for w in ids if w in worlds]
        moves = self.moves()
        elapsed = time.monotonic() - t0
        library = max([int(m.get("library", 0)) for m in self.latest.values()] or [0])
        # The pool's curriculum as the planner that heard the most of it reports it.
        pool = max((m["pool"] for m in self.latest.values() if m.get("pool")), key=lambda c: c["moves"], default=None)
        p = pool["p"] if pool else (sum(ps) / len(ps) if ps else 0.0)
        return {"moves": self.moves_before + moves, "seconds": round(self.seconds_before + elapsed, 2),
                "moves_per_s": moves / max(elapsed, 1e-9),
                "p": p, "p_workers": ps, "p_by_world": dict(zip(ids, ps)),
                "pool": pool is not None, "pool_n_s": pool["n_s"] if pool else None,
                "pool_moves": pool["moves"] if pool else None,
                "success_rate": sum(rates) / len(rates) if rates else 0.0, "library": library,
                "pending_episodes": sum(int(m.get("pending_episodes", 0)) for m in self.latest.values())}

    def close(self) -> None:
        self.sub.undeclare()


class RunExists(RuntimeError):
    """The run folder holds a run already and ``--resume`` was not given."""


def previous_run(out: Path) -> dict | None:
    """What ``out`` holds from earlier runs (metrics rows, summary), or None if it holds no run."""
    metrics, engine = out / "metrics.jsonl", out / "engine"
    if not (metrics.is_file() and metrics.stat().st_size) and not (engine.is_dir() and any(engine.iterdir())):
        return None
    rows = []
    if metrics.is_file():
        text = metrics.read_text(errors="replace")
        for line in text.splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line torn by a kill
            if isinstance(r, dict) and isinstance(r.get("moves"), int) and isinstance(r.get("p"), (int, float)):
                rows.append(r)
        if text and not text.endswith("\n"):
            with open(metrics, "a") as f:  # the next row starts a line of its own
                f.write("\n")
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        summary = {}
    return {"rows": rows, "summary": summary if isinstance(summary, dict) else {}}


def watch(cluster: UpCluster, supervisor: Supervisor, metrics: MetricsLog, printer, stop: threading.Event,
          budget: int | None, minutes: float | None, last: dict) -> tuple[dict, dict | None, str]:
    """Supervise and report until the budget, the time limit, the user or a failure stops the run.

    The last row, the engine's error counts and what stopped the run ("moves", "minutes",
    "user" or "failure").
    """
    monitor = Monitor(cluster.session, cluster.ns, int(last.get("moves", 0)), float(last.get("seconds", 0.0)))
    t0 = None
    deadline = time.monotonic() + minutes * 60 if minutes else None
    last_row = 0.0
    row: dict = {}
    engine_errors, stopped_by = None, "user"

    def figures() -> dict:
        return {**monitor.row(t0, cluster.world_ids), "restarts": sum(supervisor.restarts.values())}

    try:
        while not stop.is_set():
            time.sleep(0.2)
            supervisor.poll()
            if supervisor.failed:
                stopped_by = "failure"
                break
            monitor.poll()
            now = time.monotonic()
            if deadline and now >= deadline:
                stopped_by = "minutes"
                break
            if t0 is None:
                if monitor.latest:
                    t0 = now  # the clock starts when the first planner reports
                continue
            if now - last_row >= 1.0:
                last_row = now
                row = figures()
                metrics.write(row)
                printer(row)
            if budget is not None and monitor.moves() >= budget:
                stopped_by = "moves"
                break
        monitor.poll()
        if t0 is not None:
            row = figures()
            engine = monitor.engine_stats()
            if engine is not None:
                row["library"] = engine["library"]["sequences"]
                engine_errors = engine["errors"]
            metrics.write(row)
            printer(row, force=True)
    finally:
        monitor.close()
    return row, engine_errors, stopped_by


def run(args, stop: threading.Event) -> dict:
    """One `slearn up` (or the continuation of one): start, supervise, report; the summary."""
    args = with_defaults(args)
    out = Path(args.out or f"runs/up-{args.world}-{time.strftime('%Y%m%d-%H%M%S')}")
    before = previous_run(out)
    if before is not None and not args.resume:
        rows = before["rows"]
        raise RunExists(f"{out} holds a run already ({rows[-1]['moves'] if rows else 0:,} moves, a library in "
                        f"{out / 'engine'}): give --resume to continue it, or another --out for a new run")
    out.mkdir(parents=True, exist_ok=True)
    last = before["rows"][-1] if before and before["rows"] else {}
    done = before["summary"].get("sessions") if before else 0
    sessions = (done if isinstance(done, int) else 1) + 1
    budget = args.moves if args.moves is not None else (None if args.minutes else 20000)
    cluster = UpCluster(out, args.world, args.workers, args.planners, args.port, args.namespace, args.seed,
                        args.settings, args.rematch, args.hot_path, spin_us=args.spin_us, lowlatency=args.lowlatency)
    supervisor = Supervisor(cluster, RestartPolicy(args.restart_backoff, args.restart_backoff_max, args.max_restarts,
                                                   args.restart_window))
    printer = ProgressPrinter(quiet=args.quiet, interval=1.0)
    metrics = MetricsLog(out / "metrics.jsonl")
    print(f"slearn up: router {cluster.endpoint}, engine, {cluster.n_planners} planner(s), {args.workers} "
          f"{args.world} world(s); run folder {out}", flush=True)
    if before is not None:
        print(f"resuming the run in {out} at {int(last.get('moves', 0)):,} moves (session {sessions})", flush=True)
    if cluster.n_planners == 1:
        print(f"add a worker: slearn world --world {args.world} --id w{args.workers} --connect {cluster.endpoint}"
              f"{'' if args.namespace == keys.DEFAULT_NAMESPACE else ' --namespace ' + args.namespace}", flush=True)
    row, engine_errors, stopped_by, failure = {}, None, "failure", None
    try:
        try:
            cluster.start_all()
        except (ServiceDied, TimeoutError) as e:
            failure = f"a service did not start: {e}"  # a configuration error: restarting would not help
        else:
            row, engine_errors, stopped_by = watch(cluster, supervisor, metrics, printer, stop, budget, args.minutes,
                                                   last)
            failure = supervisor.failed
    finally:
        codes = cluster.close()
        metrics.close()
    summary = {"moves": int(last.get("moves", 0)), **row, "workers": args.workers, "planners": cluster.n_planners,
               "world": args.world, "engine_errors": engine_errors, "exit_codes": codes, "stopped_by": stopped_by,
               "failure": failure, "restarts": supervisor.restarts, "restart_events": supervisor.events,
               "resumed": before is not None, "moves_before": int(last.get("moves", 0)), "sessions": sessions,
               "run_folder": str(out)}
    if engine_errors:
        print(f"the engine rejected requests: {engine_errors} (see {out / 'logs' / 'engine.log'})", flush=True)
    if failure:
        print(f"slearn up stopped the run: {failure}", flush=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    rows = [*(before["rows"] if before else []), *metrics.rows]
    if rows:
        runs = {"overall": rows}
        for wid in dict.fromkeys(w for r in rows for w in r.get("p_by_world", {})):
            runs[wid] = [{"moves": r["moves"], "p": r["p_by_world"][wid]} for r in rows if wid in r.get("p_by_world", {})]
        plot_progress(runs, out / "progress.png", title=f"Progress p against moves: {args.workers} {args.world} worlds")
    print(f"stopped ({stopped_by}); run folder: {out} (metrics.jsonl, progress.png, summary.json, logs/, engine/)",
          flush=True)
    return summary


def main(args) -> int:
    stop = stop_event()
    try:
        summary = run(args, stop)
    except RunExists as e:
        print(f"slearn up: {e}", file=sys.stderr, flush=True)
        return 2
    bad = {k: v for k, v in summary["exit_codes"].items() if v not in (0, None)}
    if bad:
        print(f"processes that did not exit cleanly: {bad}", flush=True)
    return 1 if summary["failure"] or bad else 0
