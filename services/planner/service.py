"""`slearn planner`: Planner + Agent (sections II.A.1, II.A.2) for one or more Worlds.

For every World it drives (discovered by their liveliness tokens) it keeps a Planner and
runs the move loop: a state arrives, one control step
(``shared/control.py``, the serial runner's too) has the Planner match it against the local
library replica (or explore), the command goes back; at the end of a task the episode goes
to the Engine, retried until acknowledged, and the World is reset with a start drawn from
[0, p]. p is the pool's (``[curriculum] scope = "pool"``, the default): Eq. 2 over every
World's moves, which the Engine runs as it ingests their episodes and publishes on
``engine/<id>/curriculum``; until it is first heard (at most ``POOL_WAIT_S``) resets wait.
With ``scope = "world"`` each World keeps its own p here. A World silent for ``STALL_S`` seconds is reset; the episode it was in is discarded
(``Control.cut``). The Agent's goals (default: the goal flag) are replaced or extended at
run time by a message on ``planner/<id>/goals``. Progress (moves, p per World, success
rate, library size) is published on ``planner/<id>/progress`` every second.

    slearn planner --id p0 --worlds w0,w1 --connect tcp/127.0.0.1:7447
    slearn planner --worlds all            # every World it finds, for a single planner
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import zenoh

from slearn.services.common import heap
from slearn.services.common.inbox import Inbox, add_spin_argument
from slearn.services.common.kernels import compiled
from slearn.services.common.lifecycle import stop_event
from slearn.services.common.zenoh_config import add_zenoh_arguments, namespace, zenoh_config
from slearn.services.planner.replica import LibraryReplica
from slearn.services.planner.sender import EpisodeSender
from slearn.shared import config as configfile
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.agent import Agent
from slearn.shared.control import Control
from slearn.shared.curriculum import Curriculum, CurriculumConfig, PoolProgress, PoolShare
from slearn.shared.goals import GoalSet, flag_goal
from slearn.shared.library import LibraryConfig
from slearn.shared.planner import Planner, PlannerConfig
from slearn.shared.plans import GoalView
from slearn.shared.world import combine_commands

log = logging.getLogger("slearn.planner")
STALL_S = 5.0
CATCH_UP_S = 10.0
POOL_WAIT_S = 3.0
"""How long resets wait for the pool's p after the planner starts; then they go at p_start."""
BACKLOG = 512
"""Backpressure: while more of this planner's episodes than this wait for the Engine's
acknowledgement, a World's next task waits too. Fast Worlds on a busy machine outran the
Engine (the library stopped growing, the pool's p froze, the send queue filled); held
resets let the Engine catch up, and a World goes on as soon as the queue is below this."""


class WorldPublishers(NamedTuple):
    """The two keys a Planner puts on for one World."""

    command: Any
    """``world/<id>/command``: the answer to each state."""
    reset: Any
    """``world/<id>/reset``: the start of a task."""


@dataclass
class Slot:
    """One World this Planner drives: its Planner and curriculum inside one :class:`Control`."""

    wid: str
    planner: Planner
    control: Control
    alive: bool = True
    last_seq: int = 0
    last_seen: float = field(default_factory=time.monotonic)
    generation: int = -1
    first_plan_episode: int | None = None
    """The episode (1-based) in which this World's Planner first found a plan."""
    reset_waits: bool = False
    """A reset is due but waits for the pool's p."""


class PlannerService:
    """The move loop of every World of this Planner, on one thread."""

    Inbox = Inbox
    """The type of the hand-off from Zenoh to ``serve`` (a bench times it)."""

    def __init__(self, session, ns: str, pid: str, world: dict, worlds: list[str] | None,
                 planner_cfg: PlannerConfig | None = None, curriculum_cfg: CurriculumConfig | None = None,
                 library_cfg: LibraryConfig | None = None, engine_id: str = keys.DEFAULT_ENGINE, seed: int = 0,
                 spin_s: float = 0.0):
        self.session = session
        self.ns = ns
        self.pid = keys.check_id(pid, "planner id")
        self.world = world
        self.wanted = None if worlds is None else set(worlds)
        self.planner_cfg = planner_cfg or PlannerConfig()
        self.curriculum_cfg = curriculum_cfg or CurriculumConfig()
        self.pool = PoolProgress()
        """The pool's curriculum as the Engine last published it (scope "pool")."""
        self.started = time.monotonic()
        self._holding = False  # resets held back while the engine is behind (BACKLOG)
        self.replica = LibraryReplica(world, session, ns, engine_id, library_cfg)
        self.layout = self.replica.layout
        self.n_actuators, self.n_magnitudes = self.replica.n_actuators, self.replica.n_magnitudes
        self.agent = Agent(flag_goal(self.layout.offset("goal")))
        self.rng = np.random.default_rng(seed)
        self.boot = uuid.uuid4().hex[:8]
        self.slots: dict[str, Slot] = {}
        self.errors: dict[str, int] = {}
        self.inbox = self.Inbox(spin_s)
        self.sender = EpisodeSender(session, keys.key(ns, keys.ENGINE_INGEST, engine_id))
        put = self.inbox.put
        # The states of the Worlds it was told to drive, or of every World (``--worlds all``):
        # a planner of a pool with several planners does not receive the others' states.
        state_keys = [keys.key(ns, keys.WORLD_STATE)] if self.wanted is None else [
            keys.key(ns, keys.WORLD_STATE, w) for w in sorted(self.wanted)]
        self._decls = [
            *(self.inbox.subscribe(session, k, "state", hot=True) for k in state_keys),
            self.inbox.subscribe(session, keys.key(ns, keys.ENGINE_CHANGES, engine_id), "changes"),
            self.inbox.subscribe(session, keys.key(ns, keys.ENGINE_CURRICULUM, engine_id), "curriculum"),
            self.inbox.subscribe(session, keys.key(ns, keys.PLANNER_GOALS, self.pid), "goals"),
            session.liveliness().declare_subscriber(keys.key(ns, keys.WORLD_ALIVE),
                                                    lambda s: put(("alive", (str(s.key_expr), s.kind))),
                                                    history=True),
            session.declare_queryable(keys.key(ns, keys.PLANNER_STATS, self.pid), lambda q: put(("stats", q))),
        ]
        self.progress_pub = session.declare_publisher(keys.key(ns, keys.PLANNER_PROGRESS, self.pid))
        self.token = session.liveliness().declare_token(keys.key(ns, keys.PLANNER_ALIVE, self.pid))
        self._pubs: dict[str, WorldPublishers] = {}
        self._asking: dict[str, float] = {}  # world id -> when its info query went out
        self._handlers = {"state": self._on_state, "changes": self._on_changes, "since": self._on_since,
                          "goals": self._on_goals, "alive": self._on_alive, "info": self._on_info,
                          "stats": self._on_stats, "curriculum": self._on_curriculum}
        self._next = {"sync": 0.0, "report": 0.0, "check": 0.0}  # when each periodic task is due

    # -- the loop ------------------------------------------------------------------------

    def serve(self, stop: threading.Event) -> None:
        self.sender.start()
        heap.keep()
        while not stop.is_set():
            self._handle("tick", self._tick, time.monotonic())
            try:
                kind, item = self.inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            self._handle(kind, self._handlers[kind], item)

    def _handle(self, kind: str, handler, item) -> None:
        try:
            handler(item)
        except S.ProtocolError as e:
            self._count(kind, e.code)
            log.warning("planner %s rejected %s: %s", self.pid, kind, e)
        except Exception:  # a bug must not take the Planner down: count it, log it, go on
            self._count(kind, "internal")
            log.exception("planner %s: internal error on %s", self.pid, kind)

    def _tick(self, now: float) -> None:
        """The periodic work: replica sync or catch-up, the progress report, stalled Worlds."""
        due = self._next
        heap.tick(now)
        if now >= due["sync"]:
            if not self.replica.synced:
                due["sync"] = now + 2.0
                if self.replica.sync():
                    heap.settle()  # the library just loaded is frozen: no full pass walks it again
                    print(f"planner {self.pid}: library replica at version {self.replica.library.version} "
                          f"({len(self.replica.library)} sequences)", flush=True)
            else:
                # Change batches may be dropped under congestion; a gap shows at the next
                # batch, but after the last one only asking tells. The answer comes back
                # through the inbox: the move loop never waits for the engine.
                due["sync"] = now + CATCH_UP_S
                self._ask_since()
        if now >= due["report"]:
            due["report"] = now + 1.0
            self.progress_pub.put(S.pack(self.progress()))
        if now >= due["check"]:
            due["check"] = now + 1.0
            self._unstall(now)

    def _count(self, kind: str, code: str) -> None:
        key = f"{kind}.{code}"
        self.errors[key] = self.errors.get(key, 0) + 1

    def _topic(self, wid: str, topic: str) -> str:
        return keys.key(self.ns, topic, wid)

    def _publisher(self, wid: str) -> WorldPublishers:
        if wid not in self._pubs:
            # BLOCK: a lost command or reset would stall the World; express: each goes out at
            # once instead of waiting to be batched, as the World waits for it (a reset too).
            declare = lambda topic: self.session.declare_publisher(  # noqa: E731
                self._topic(wid, topic), express=True, congestion_control=zenoh.CongestionControl.BLOCK)
            self._pubs[wid] = WorldPublishers(command=declare(keys.WORLD_COMMAND), reset=declare(keys.WORLD_RESET))
        return self._pubs[wid]

    def _on_alive(self, item) -> None:
        key_expr, kind = item
        try:
            wid = keys.check_id(keys.id_of(key_expr), "world id")
        except ValueError as e:
            raise S.ProtocolError("schema", f"liveliness token {key_expr}: {e}") from None
        if self.wanted is not None and wid not in self.wanted:
            return
        if kind == zenoh.SampleKind.DELETE:
            if wid in self.slots:
                self.slots[wid].alive = False
                log.warning("world %s is gone", wid)
                print(f"planner {self.pid}: world {wid} gone", flush=True)
            return
        slot = self.slots.get(wid)
        if slot is None:
            # Ask the World what it is without waiting: the answer comes back through the inbox,
            # so a token whose World never answers cannot stall the move loop.
            if wid not in self._asking:
                self._asking[wid] = time.monotonic()
                self.session.get(self._topic(wid, keys.WORLD_INFO), lambda r: self.inbox.put(("info", (wid, r))),
                                 timeout=5.0)
            return
        if not slot.alive:
            print(f"planner {self.pid}: world {wid} back", flush=True)
        slot.alive = True
        self._reset(slot)

    def _on_info(self, item) -> None:
        wid, reply = item
        if self._asking.pop(wid, None) is None or wid in self.slots:
            return
        if reply.ok is None:
            raise S.ProtocolError("schema", f"world {wid} answered its info query with an error")
        info = S.unpack(reply.ok.payload.to_bytes(), S.Limit.INFO)
        if info.get("layout") != self.world["layout"] or info.get("n_actuators") != self.n_actuators:
            log.error("world %s has another layout or command space than this planner's; ignored", wid)
            return
        planner = Planner(self.replica.library, self.agent, self.n_actuators, self.n_magnitudes, self.planner_cfg,
                          seed=int(self.rng.integers(2**31)), worker=wid, combine=self._combine)
        slot = self.slots[wid] = Slot(wid, planner, Control(planner, self._curriculum()))
        print(f"planner {self.pid}: driving world {wid}", flush=True)
        self._reset(slot)

    def _combine(self, a, b):
        return combine_commands(a, b, self.world["magnitudes"])

    def _curriculum(self):
        """A new World's curriculum: its share of the pool's, or one of its own (scope "world")."""
        if self.curriculum_cfg.scope == "pool":
            return PoolShare(self.pool, self.curriculum_cfg)
        return Curriculum(self.curriculum_cfg)

    def _reset(self, slot: Slot) -> None:
        """Start a task on the World; the episode in progress, if any, is discarded."""
        if slot.control.cut():
            log.warning("world %s: episode cut by a reset, discarded", slot.wid)
        slot.last_seen = time.monotonic()
        slot.reset_waits = self._pool_unknown() or self._backlogged()
        if slot.reset_waits:
            return  # sent when the pool's p is heard (or at POOL_WAIT_S) and the backlog is down: _unstall
        self._publisher(slot.wid).reset.put(S.pack({"t": "reset", "progress": slot.control.curriculum.p}))

    def _pool_unknown(self) -> bool:
        return (self.curriculum_cfg.scope == "pool" and self.pool.p is None
                and time.monotonic() - self.started < POOL_WAIT_S)

    def _on_curriculum(self, payload: bytes) -> None:
        self.pool.p, self.pool.n_s, self.pool.moves = S.decode_curriculum(S.unpack(payload, S.Limit.CURRICULUM,
                                                                                   "curriculum"))
        self._send_waiting()

    def _backlogged(self) -> bool:
        pending = self.sender.pending()
        backlogged = pending > BACKLOG
        if backlogged != self._holding:  # logged where it starts and where it ends
            self._holding = backlogged
            log.warning("%d episodes wait for the engine: new tasks %s", pending,
                        "wait until it catches up" if backlogged else "go on")
        return backlogged

    def _send_waiting(self) -> None:
        for slot in self.slots.values():
            if slot.reset_waits and slot.alive and not self._pool_unknown() and not self._backlogged():
                self._reset(slot)

    def _unstall(self, now: float) -> None:
        self._send_waiting()
        for wid, since in list(self._asking.items()):
            if now - since > 10.0:
                log.warning("world %s did not answer its info query; waiting for it to come again", wid)
                del self._asking[wid]
        for slot in self.slots.values():
            if slot.alive and not slot.reset_waits and now - slot.last_seen > STALL_S:
                log.warning("world %s silent for %.0f s: resetting it", slot.wid, now - slot.last_seen)
                self._reset(slot)

    def _on_state(self, payload: bytes) -> None:
        msg = S.unpack(payload, S.Limit.STATE, "state")
        wid = S.field(msg, "world", str)
        slot = self.slots.get(wid)
        if slot is None:
            return  # another planner's world
        seq = S.integer(msg, "seq", 0, 2**62)
        move = S.integer(msg, "move", 0, 2**31)
        state = S.decode_state(self.layout, S.field(msg, "state", dict))
        if seq <= slot.last_seq and move != 0:
            return
        slot.last_seq, slot.last_seen = seq, time.monotonic()
        self._bind(slot)
        step = slot.control.step(state, move, msg.get("terminated") is True, msg.get("truncated") is True)
        if step.command is not None:
            reply = {"t": "command", "seq": seq, "command": S.encode_command(step.command)}
            self._publisher(wid).command.put(S.pack(reply))
        elif step.ended:
            self._finish(slot, step.episode)

    def _bind(self, slot: Slot) -> None:
        """After a replica resync, point the slot's Planner at the new library object."""
        if slot.generation != self.replica.generation:
            slot.planner.library = self.replica.library
            slot.planner.view = GoalView(self.replica.library, self.agent.goals)
            slot.generation = self.replica.generation

    def _finish(self, slot: Slot, episode) -> None:
        episodes = slot.control.episodes
        if slot.first_plan_episode is None and slot.planner.plans_found:
            slot.first_plan_episode = episodes
        ep_id = f"{self.pid}:{self.boot}:{slot.wid}:{episodes}"
        self.sender.submit(ep_id, S.encode_episode(episode, self.layout, ep_id, self.agent.goals.to_list()))
        self._reset(slot)

    def _on_changes(self, payload: bytes) -> None:
        self.replica.on_changes(payload)

    def _ask_since(self) -> None:
        self.session.get(self.replica.since_key, lambda r: self.inbox.put(("since", r)),
                         payload=S.pack(self.replica.since_request()), timeout=5.0)

    def _on_since(self, reply) -> None:
        if reply.ok is None or not self.replica.synced:
            return
        msg = S.unpack(reply.ok.payload.to_bytes(), S.Limit.CHANGES)
        # Batches may have arrived since the question: the answer is applied like one of them.
        if self.replica.apply_since_async(msg) and msg.get("more"):
            self._ask_since()

    def _on_goals(self, payload: bytes) -> None:
        msg = S.unpack(payload, S.Limit.GOALS, "goals")
        mode = S.field(msg, "mode", str, "replace")
        if mode not in ("replace", "add"):
            raise S.ProtocolError("schema", "mode must be 'replace' or 'add'")
        try:
            goals = GoalSet.from_list(S.field(msg, "goals", list), self.layout.size)
        except ValueError as e:
            raise S.ProtocolError("schema", f"goals: {e}") from None
        if mode == "add":
            goals = GoalSet([*self.agent.goals.goals, *goals.goals])
        self.agent.set_goals(goals)
        log.info("goals now %s", goals.to_list())
        print(f"planner {self.pid}: {len(goals.goals)} goal(s) in force ({goals.fingerprint})", flush=True)

    def _on_stats(self, query) -> None:
        try:
            query.reply(query.key_expr, S.pack({"t": "stats", **self.progress(), "errors": dict(self.errors),
                                                "replica": dict(self.replica.counts), "sender": dict(self.sender.counts),
                                                "goals": self.agent.goals.to_list()}))
        except Exception as e:
            log.debug("stats reply failed: %s", e)
        finally:
            query.drop()

    @property
    def moves(self) -> int:
        """Moves observed, over every World this Planner drives."""
        return sum(s.control.moves for s in self.slots.values())

    def progress(self) -> dict:
        worlds = {
            s.wid: {"p": s.control.curriculum.p, "moves": s.control.moves, "episodes": s.control.episodes,
                    "successes": s.control.successes, "cut": s.control.cut_episodes,
                    "success_rate": s.control.curriculum.success_rate, "alive": s.alive,
                    "plans": s.planner.plans_found, "first_plan_episode": s.first_plan_episode}
            for s in self.slots.values()
        }
        pool = None if self.curriculum_cfg.scope == "world" or self.pool.p is None else vars(self.pool).copy()
        return {"t": "progress", "planner": self.pid, "time": time.time(), "moves": self.moves, "worlds": worlds,
                "scope": self.curriculum_cfg.scope, "pool": pool,
                "library": len(self.replica.library), "version": self.replica.library.version,
                "synced": self.replica.synced, "pending_episodes": self.sender.pending(),
                "errors_total": sum(self.errors.values())}

    def close(self) -> None:
        self.sender.stop()
        self.token.undeclare()
        for d in self._decls:
            d.undeclare()
        self.progress_pub.undeclare()
        for pubs in self._pubs.values():
            for p in pubs:
                p.undeclare()


def add_arguments(p) -> None:
    add_zenoh_arguments(p)
    p.add_argument("--id", default="p0", help="planner id (default: p0)")
    p.add_argument("--worlds", default="all", help="comma-separated world ids to drive, or 'all' (default: all)")
    p.add_argument("--world", default="arm", help="World kind, for its layout (default: arm)")
    p.add_argument("--engine", default=keys.DEFAULT_ENGINE, help="engine id (default: main)")
    p.add_argument("--seed", type=int, default=0, help="seed of exploration (default: 0)")
    p.add_argument("--rematch", action="store_true", help="re-match at every move instead of executing plans")
    p.add_argument("--settings", help="TOML settings ([planner], [curriculum], [library]; see deploy/slearn.toml)")
    add_spin_argument(p)


def main(args, service_type=PlannerService) -> int:
    from slearn.services.world import describe_world

    data = configfile.load(args.settings)
    pcfg = configfile.build(PlannerConfig, data.get("planner"), "planner")
    if args.rematch:
        pcfg.rematch = True
    ccfg = configfile.build(CurriculumConfig, data.get("curriculum"), "curriculum")
    lcfg = configfile.build(LibraryConfig, data.get("library"), "library")
    world = describe_world(args.world, **data.get("world", {}))
    worlds = None if args.worlds == "all" else [keys.check_id(w, "world id") for w in args.worlds.split(",") if w]
    stop = stop_event()
    compiled(world)
    with zenoh.open(zenoh_config(args)) as session:
        service = service_type(session, namespace(args), args.id, world, worlds, pcfg, ccfg, lcfg, args.engine, args.seed,
                               args.spin_us / 1e6)
        spin = f", spinning up to {args.spin_us:.0f} us for each state" if args.spin_us else ""
        print(f"planner {args.id} up, driving {args.worlds}{spin}", flush=True)
        try:
            service.serve(stop)
        finally:
            service.close()
    print(f"planner {args.id} stopped after {service.moves} moves", flush=True)
    return 0
