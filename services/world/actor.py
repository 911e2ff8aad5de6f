"""The World actor: one World (section II.A.3) on Zenoh.

It holds the liveliness token ``world/<id>/alive`` so Planners discover it and notice when
it dies, answers ``world/<id>/info`` (its layout and command space), takes resets on
``world/<id>/reset`` and commands on ``world/<id>/command``, and publishes every state on
``world/<id>/state``. Each state carries a sequence number ``seq``; a command must name the
``seq`` of the state it answers, so a late or duplicated command is counted and ignored
instead of moving the arm twice. Without a Planner it simply waits.
"""

from __future__ import annotations

import logging
import queue
import threading

import zenoh

from slearn.services.common import heap
from slearn.services.common.inbox import Inbox, add_spin_argument
from slearn.services.common.kernels import world_compiled
from slearn.services.common.lifecycle import stop_event
from slearn.services.common.zenoh_config import add_zenoh_arguments, namespace, zenoh_config
from slearn.shared import config as configfile
from slearn.shared import keys
from slearn.shared import schemas as S

log = logging.getLogger("slearn.world")


class WorldActor:
    """Serves one World over a Zenoh session; ``serve`` runs until ``stop`` is set."""

    Inbox = Inbox
    """The type of the hand-off from Zenoh to ``serve`` (a bench times it)."""

    def __init__(self, world, session, ns: str, wid: str, spin_s: float = 0.0):
        self.world = world
        self.layout = world.layout
        self.session = session
        self.wid = keys.check_id(wid, "world id")
        self.inbox = self.Inbox(spin_s)
        self.seq = 0
        self.episode = 0
        self.moves = 0
        self.done = True
        self.counts = {"resets": 0, "moves": 0, "stale_commands": 0, "commands_after_end": 0}
        self.errors: dict[str, int] = {}
        k = lambda topic: keys.key(ns, topic, self.wid)  # noqa: E731
        # express: the hot path sends each state at once instead of waiting to batch it; BLOCK:
        # a state dropped under congestion would leave its Planner waiting for the reset timeout.
        self.pub = session.declare_publisher(k(keys.WORLD_STATE), express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        self._decls = [
            self.inbox.subscribe(session, k(keys.WORLD_COMMAND), "command", hot=True),
            self.inbox.subscribe(session, k(keys.WORLD_RESET), "reset", hot=True),
            session.declare_queryable(k(keys.WORLD_INFO), lambda q: self.inbox.put(("info", q))),
        ]
        self.token = session.liveliness().declare_token(k(keys.WORLD_ALIVE))
        self._handlers = {"reset": self._reset, "command": self._command}

    def _error(self, kind: str, err: S.ProtocolError) -> None:
        key = f"{kind}.{err.code}"
        self.errors[key] = self.errors.get(key, 0) + 1
        log.warning("world %s rejected %s: %s", self.wid, kind, err)

    def serve(self, stop: threading.Event) -> None:
        heap.keep()
        while not stop.is_set():
            heap.tick()
            try:
                kind, item = self.inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            if kind == "info":
                self._info(item)
                continue
            try:
                self._handlers[kind](item)
            except S.ProtocolError as e:
                self._error(kind, e)
            except Exception as e:  # a bug must not take the World down: count it, log it, go on
                log.exception("world %s: internal error on %s", self.wid, kind)
                self._error(kind, S.ProtocolError("internal", f"{type(e).__name__}: {e}"))

    def _reset(self, payload: bytes) -> None:
        msg = S.unpack(payload, S.Limit.RESET, "reset")
        options = {"progress": S.number(msg, "progress", 0.0, 100.0)}
        faults = S.field(msg, "faults", list, None)
        if faults is not None:
            options["faults"] = faults
        seed = S.field(msg, "seed", int, None)
        if seed is not None and not 0 <= seed < 2**63:
            raise S.ProtocolError("schema", "seed must be an integer in [0, 2**63)")
        try:
            obs, info = self.world.reset(seed=seed, options=options)
        except Exception as e:  # e.g. a fault the World cannot apply
            raise S.ProtocolError("schema", f"reset refused by the world: {e}") from None
        self.episode += 1
        self.moves = 0
        self.done = False
        self.counts["resets"] += 1
        self._publish(obs, False, False, 0.0, info)

    def _command(self, payload: bytes) -> None:
        msg = S.unpack(payload, S.Limit.COMMAND, "command")
        seq = S.integer(msg, "seq", 0, 2**62)
        cmd = S.decode_command(S.field(msg, "command", bytes), self.world.n_actuators, self.world.n_magnitudes)
        if seq != self.seq:
            self.counts["stale_commands"] += 1
            return
        if self.done:
            self.counts["commands_after_end"] += 1
            return
        obs, reward, terminated, truncated, info = self.world.step(cmd)
        self.moves += 1
        self.counts["moves"] += 1
        self.done = terminated or truncated
        self._publish(obs, terminated, truncated, reward, info)

    def _publish(self, obs, terminated, truncated, reward, info) -> None:
        self.seq += 1
        self.pub.put(S.pack({
            "t": "state", "world": self.wid, "seq": self.seq, "episode": self.episode, "move": self.moves,
            "state": S.encode_dense_state(self.layout, obs), "goal": bool(info.get("goal", False)),
            "terminated": bool(terminated), "truncated": bool(truncated), "reward": float(reward),
            # A careless World holds a command and executes it with the next one: this state is
            # the one before, unchanged, and the command still counts as a move of the trail.
            "held": info.get("careless_with") == "next",
            "progress": float(info.get("progress", 0.0)) if self.moves == 0 else None,
        }))

    def _info(self, query) -> None:
        try:
            body = {"t": "info", "id": self.wid, **self.world.describe(), "seq": self.seq, "episode": self.episode,
                    "counts": dict(self.counts), "errors": dict(self.errors)}
            reply = S.pack(body)
            if len(reply) > S.Limit.INFO:  # no client may read it: say so rather than send it
                err = S.ProtocolError("internal", f"this world's info is {len(reply)} bytes, over the limit of "
                                      f"{S.Limit.INFO}: its layout or command space is too large for the protocol")
                self._error("info", err)
                query.reply_err(S.error_reply(err))
            else:
                query.reply(query.key_expr, reply)
        except Exception as e:  # a vanished client must not stop the world
            log.debug("info reply failed: %s", e)
        finally:
            query.drop()

    def close(self) -> None:
        self.token.undeclare()
        for d in self._decls:
            d.undeclare()
        self.pub.undeclare()


def add_arguments(p) -> None:
    add_zenoh_arguments(p)
    p.add_argument("--id", default="w0", help="world id, unique on the network (default: w0)")
    p.add_argument("--world", default="arm", help="World kind: arm (PyBullet) or planar (default: arm)")
    p.add_argument("--seed", type=int, default=None, help="seed of the World's noise and starts")
    p.add_argument("--settings", help="TOML settings; its [world] section sets the World's config")
    add_spin_argument(p)


def run(world, conf, ns: str, wid: str, stop: threading.Event, actor_type=WorldActor, spin_s: float = 0.0) -> None:
    with zenoh.open(conf) as session:
        actor = actor_type(world, session, ns, wid, spin_s)
        spin = f", spinning up to {spin_s * 1e6:.0f} us for each command" if spin_s else ""
        print(f"world {wid} ({world.name}) up: {world.layout.size} channels{spin}", flush=True)
        try:
            actor.serve(stop)
        finally:
            actor.close()
    world.close()
    print(f"world {wid} stopped after {actor.counts['moves']} moves", flush=True)


def main(args, actor_type=WorldActor) -> int:
    from slearn.services.world import make_world

    data = configfile.load(args.settings)
    make = lambda: make_world(args.world, seed=args.seed, **data.get("world", {}))  # noqa: E731
    world_compiled(make())  # a throwaway World of the same settings
    world = make()
    stop = stop_event()
    run(world, zenoh_config(args), namespace(args), args.id, stop, actor_type, args.spin_us / 1e6)
    return 0
