"""`slearn engine`: the S-Learning Engine as a Zenoh service, the library's single writer.

It declares the queryables ``engine/<id>/{ingest,match,stats,snapshot,since}``, publishes
``engine/<id>/changes`` and the pool's curriculum ``engine/<id>/curriculum`` (after every
ingest batch and each second), and holds the liveliness token ``engine/<id>/alive`` (keys under
``slearn/<namespace>/``, see docs/protocol.md). Zenoh callbacks only enqueue; one worker
thread handles the queue, so the library has one writer and no locks, and ingest requests
that arrive together are journaled with one fsync (group commit) before they are answered.

    slearn engine --world arm --data runs/engine --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import logging
import queue
import threading
import time

from slearn.services.common import heap
from slearn.services.common.kernels import compiled
from slearn.services.common.lifecycle import stop_event
from slearn.services.common.zenoh_config import add_zenoh_arguments, namespace, zenoh_config
from slearn.services.engine.engine import Engine, EngineConfig
from slearn.shared import config as configfile
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.curriculum import CurriculumConfig
from slearn.shared.library import LibraryConfig

log = logging.getLogger("slearn.engine")
REQUEST_TOPICS = {"ingest": keys.ENGINE_INGEST, "match": keys.ENGINE_MATCH, "stats": keys.ENGINE_STATS,
                  "snapshot": keys.ENGINE_SNAPSHOT, "since": keys.ENGINE_SINCE}
"""The Engine's queryables: request kind -> key."""
MAX_QUEUE = 10_000
MAX_GROUP = 256
"""Most queued requests handled together (their ingests journaled with one fsync)."""
CURRICULUM_EVERY_S = 1.0
"""The pool's curriculum is published at least this often (for a planner that just started)."""
LOG_EVERY_S = 30.0
"""The library's size is logged this often."""


class EngineService:
    """The Zenoh face of an :class:`Engine`: queryables in, replies and change publications out."""

    def __init__(self, engine: Engine, session, ns: str):
        self.engine = engine
        self.session = session
        self.ns = ns
        # Not a SimpleQueue: its timed get can wait forever once a signal interrupts it
        # (services/common/inbox.py).
        self.inbox: queue.Queue = queue.Queue()
        self.dropped = 0
        eid = engine.config.id
        self._decls = [
            session.declare_queryable(keys.key(ns, topic, eid), self._enqueue(k)) for k, topic in REQUEST_TOPICS.items()
        ]
        self.changes = session.declare_publisher(keys.key(ns, keys.ENGINE_CHANGES, eid))
        self.token = session.liveliness().declare_token(keys.key(ns, keys.ENGINE_ALIVE, eid))
        self.curriculum = session.declare_publisher(keys.key(ns, keys.ENGINE_CURRICULUM, eid))
        self._curriculum_at = 0.0  # when the pool's curriculum was last published
        self._logged_at = time.monotonic()  # when the library's size was last logged
        self.served = True
        """False once the worker thread failed outside a batch (the process then exits 1)."""
        # The queries answered one by one (ingest is answered in batches, in _dispatch).
        self._answers = {"match": engine.match, "snapshot": engine.snapshot, "since": engine.since,
                         "stats": lambda payload: _with_service_counts(engine.stats(payload), self)}

    def _enqueue(self, kind: str):
        def callback(query):  # runs on a Zenoh thread: no blocking, no Zenoh calls
            if self.inbox.qsize() >= MAX_QUEUE:
                self.dropped += 1
                return
            self.inbox.put((kind, query))

        return callback

    def serve(self, stop: threading.Event) -> None:
        try:
            self._serve(stop)
        except Exception:  # outside a batch's handling: the process must end, so that it is restarted
            log.exception("engine: the worker thread failed")
            self.served = False

    def _serve(self, stop: threading.Event) -> None:
        heap.keep()  # the recovered library is frozen: no full pass walks it again
        while not stop.is_set():
            # Storage retries, due snapshots, publications and the log run on this thread too:
            # the library has one writer, and nothing reads it while that writer changes it.
            self.engine.tick()
            now = time.monotonic()
            heap.tick(now)
            if now - self._curriculum_at >= CURRICULUM_EVERY_S:
                self._publish_curriculum()
            if now - self._logged_at >= LOG_EVERY_S:
                self._log_library(now)
            try:
                first = self.inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            batch = [first]
            while len(batch) < MAX_GROUP:
                try:
                    batch.append(self.inbox.get_nowait())
                except queue.Empty:
                    break
            self._handle(batch)

    def _handle(self, batch) -> None:
        try:
            self._dispatch(batch)
        except Exception as e:  # a bug must not take the Engine down: answer, count, log, go on
            log.exception("engine: internal error on a batch of %d requests", len(batch))
            err = S.ProtocolError("internal", f"{type(e).__name__}: {e}")
            self.engine.errors["internal"] = self.engine.errors.get("internal", 0) + 1
            for _, q in batch:
                _answer(q, S.error_reply(err))

    def _dispatch(self, batch) -> None:
        ingest = [q for kind, q in batch if kind == "ingest"]
        if ingest:
            replies, pub = self.engine.ingest_batch([_payload(q) for q in ingest])
            if pub is not None:
                self.changes.put(pub)
            for q, reply in zip(ingest, replies):
                _answer(q, reply)
            self._publish_curriculum()
        for kind, q in batch:
            if kind != "ingest":
                _answer(q, self._answers[kind](_payload(q)))

    def _log_library(self, now: float) -> None:
        self._logged_at = now
        st = self.engine.library.stats()
        log.info("library: %d sequences, %d states, %d episodes, %d errors",
                 st["sequences"], st["states"], st["episodes"], sum(self.engine.errors.values()))

    def _publish_curriculum(self) -> None:
        self._curriculum_at = time.monotonic()
        self.curriculum.put(self.engine.curriculum_message())

    def close(self) -> None:
        self.token.undeclare()
        for d in self._decls:
            d.undeclare()
        self.changes.undeclare()
        self.curriculum.undeclare()


def _payload(query) -> bytes:
    p = query.payload
    return p.to_bytes() if p is not None else b""


def _answer(query, reply: bytes) -> None:
    try:
        if S.is_error(reply):
            query.reply_err(reply)
        else:
            query.reply(query.key_expr, reply)
    except Exception as e:  # the client may be gone; never let that stop the engine
        log.debug("reply failed: %s", e)
    finally:
        query.drop()


def _with_service_counts(reply: bytes, service: EngineService) -> bytes:
    if S.is_error(reply):
        return reply
    msg = S.unpack(reply, S.Limit.STATS)
    msg["requests"]["dropped_overload"] = service.dropped
    msg.pop("v", None)
    return S.pack(msg)


def add_arguments(p) -> None:
    add_zenoh_arguments(p)
    p.add_argument("--id", default=keys.DEFAULT_ENGINE, help="engine id (default: main)")
    p.add_argument("--world", default="arm", help="the World kind whose layout the library stores (default: arm)")
    p.add_argument("--data", help="journal and snapshot folder (default: [engine] data_dir, runs/engine)")
    p.add_argument("--memory", action="store_true", help="keep the library in memory only (no journal)")
    p.add_argument("--snapshot-every", type=int, default=None, help="journal records between snapshots (default: 2000)")
    p.add_argument("--no-fsync", action="store_true", help="do not fsync before acknowledging (benchmarks only)")
    p.add_argument("--settings", help="TOML settings ([engine], [library]; see deploy/slearn.toml)")


def config_from_args(args) -> EngineConfig:
    data = configfile.load(args.settings)
    cfg = configfile.build(EngineConfig, {k: v for k, v in data.get("engine", {}).items()}, "engine")
    cfg.library = configfile.build(LibraryConfig, data.get("library"), "library")
    cfg.curriculum = configfile.build(CurriculumConfig, data.get("curriculum"), "curriculum")
    cfg.id = keys.check_id(args.id)
    if args.data:
        cfg.data_dir = args.data
    if args.memory:
        cfg.data_dir = None
    if args.snapshot_every is not None:
        cfg.snapshot_every = args.snapshot_every
    if args.no_fsync:
        cfg.fsync = False
    return cfg


TWIN_WAIT_S = 12.0
"""How long a token of this id may take to go: a session that died without closing (a host
that crashed) keeps its tokens until its lease ends (10 s by default in Zenoh)."""


def twin_alive(session, ns: str, engine_id: str, wait: float = TWIN_WAIT_S) -> bool:
    """Whether an Engine with this id holds its liveliness token on the router, and keeps it ``wait`` s."""
    key = keys.key(ns, keys.ENGINE_ALIVE, engine_id)

    def alive() -> bool:
        return any(r.ok is not None for r in session.liveliness().get(key, timeout=3.0))

    if not alive():
        return False
    log.warning("engine %s: a token of this id is alive; waiting up to %.0f s for it to go", engine_id, wait)
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline:
        time.sleep(1.0)
        if not alive():
            return False
    return True


def run(engine: Engine, conf, ns: str, stop: threading.Event) -> int:
    import zenoh

    with zenoh.open(conf) as session:
        # Two Engines with one id would both apply every episode; the check and the token's
        # declaration below are not atomic, so two started within this window both run.
        if twin_alive(session, ns, engine.config.id):
            print(f"engine {engine.config.id}: another engine with this id is already alive in namespace {ns!r} "
                  "(its liveliness token is on the router); refusing to start a second writer", flush=True)
            engine.close(save=False)
            return 3
        service = EngineService(engine, session, ns)
        print(f"engine {engine.config.id} up: {len(engine.library)} sequences, version {engine.library.version}",
              flush=True)
        worker = threading.Thread(target=service.serve, args=(stop,), name="engine-worker")
        worker.start()
        try:
            while not stop.wait(1.0) and worker.is_alive():
                pass
        finally:
            stop.set()
            worker.join()
            service.close()
            saved = engine.close()
    state = "library saved" if saved else "journal kept (no snapshot: see the log)"
    print(f"engine {engine.config.id} stopped: {state} at version {engine.library.version}", flush=True)
    return 0 if service.served else 1


def main(args) -> int:
    from slearn.services.world import describe_world

    cfg = config_from_args(args)
    world = describe_world(args.world)
    compiled(world)
    engine = Engine(world, cfg, background_snapshots=True)
    stop = stop_event()
    return run(engine, zenoh_config(args), namespace(args), stop)
