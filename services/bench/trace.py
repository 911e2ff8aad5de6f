"""`slearn bench trace {world,planner}`: a World or a Planner service that times its part of every move.

The same service (``WorldActor``, ``PlannerService``), its hand-off queue, its command or
state publisher and its step wrapped in clocks, for the pipeline bench to split a move's
round trip over Zenoh into its parts. The clock is ``CLOCK_MONOTONIC``, one clock for every
process of the machine, so a World's publish and the Planner's receipt of the same state
can be subtracted. At exit the service writes what it timed, one JSON document, to
``--trace-out``; :func:`hop_parts` joins a World's and a Planner's by the state's ``seq``.

    slearn bench trace world --trace-out w0.json --id w0 --world planar --connect tcp/127.0.0.1:7447
    slearn bench trace planner --trace-out p0.json --id p0 --world planar --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from slearn.services.common.inbox import Inbox
from slearn.services.planner import service as planner_service
from slearn.services.world import actor
from slearn.shared import schemas as S

now = time.monotonic_ns

PARTS = {
    "world_encode": ("pub", "enc0", "pub", "put0"),
    "world_publish": ("pub", "put0", "pub", "put1"),
    "to_planner": ("pub", "put1", "plan", "cb"),
    "planner_handoff": ("plan", "cb", "plan", "deq"),
    "planner_decode": ("plan", "deq", "plan", "step0"),
    "match_select": ("plan", "step0", "plan", "step1"),
    "planner_encode": ("plan", "step1", "plan", "put0"),
    "planner_publish": ("plan", "put0", "plan", "put1"),
    "to_world": ("plan", "put1", "take", "cb"),
    "world_handoff": ("take", "cb", "take", "deq"),
    "world_decode": ("take", "deq", "take", "step0"),
    "world_step": ("take", "step0", "take", "step1"),
    "world_observe": ("take", "step1", "next", "enc0"),
}
"""The parts of the round trip of one state, in the order they happen: (record, clock) at
its start and at its end. ``pub``: the World publishing state s; ``plan``: the Planner
answering it (a command, or a reset when s ended the task: then ``planner_encode`` holds
the episode's encoding for the Engine); ``take``: the World taking that answer, stepping
or resetting; ``next``: it publishing state s + 1. ``to_planner`` and ``to_world`` are the
way through the router, from the return of one side's ``put`` to the other side's Zenoh
callback."""
IN_PROCESS = ("match_select", "world_step", "world_observe")
"""The parts a move costs in one process too: the rest is what the hop adds."""


class TimedInbox(Inbox):
    """The inbox, stamping each item when the callback puts it (or the loop finds it in a
    channel) and when the loop takes it."""

    last = (0, 0)

    def __init__(self, spin_s: float = 0.0):
        super().__init__(spin_s)
        put = self.put
        self.put = lambda item: put((now(), item))

    def _take(self):
        item = super()._take()
        return None if item is None else (now(), item)

    def get(self, timeout=None):
        t, item = super().get(timeout)
        self.last = (t, now())
        return item


class TimedPublisher:
    """A publisher whose ``put`` stamps its start and end into ``record()``."""

    def __init__(self, pub, record):
        self._pub, self._record = pub, record

    def put(self, payload, **kw):
        rec = self._record()
        rec["put0"] = now()
        self._pub.put(payload, **kw)
        rec["put1"] = now()

    def undeclare(self):
        self._pub.undeclare()


def timed_step(step, record):
    def wrapped(*a, **kw):
        rec = record()
        rec["step0"] = now()
        out = step(*a, **kw)
        rec["step1"] = now()
        return out

    return wrapped


class TracedWorld(actor.WorldActor):
    """A World actor that times taking each command or reset, its step and publishing each state."""

    Inbox = TimedInbox
    out: str = ""

    def __init__(self, world, session, ns: str, wid: str, spin_s: float = 0.0):
        super().__init__(world, session, ns, wid, spin_s)
        self.trace: dict[str, list] = {"take": [], "pub": []}
        self._cur: dict = {}
        self.pub = TimedPublisher(self.pub, lambda: self._cur)
        world.step = timed_step(world.step, lambda: self._cur)
        world.reset = timed_step(world.reset, lambda: self._cur)

    def _taken(self, kind: str, handler, payload: bytes) -> None:
        cb, deq = self.inbox.last
        self._cur = cur = {"seq": self.seq, "cb": cb, "deq": deq, "kind": kind}
        handler(payload)
        if "step0" in cur:
            self.trace["take"].append(cur)

    def _command(self, payload: bytes) -> None:
        self._taken("command", super()._command, payload)

    def _reset(self, payload: bytes) -> None:
        self._taken("reset", super()._reset, payload)

    def _publish(self, *a) -> None:
        cur, self._cur = self._cur, {"enc0": now()}
        super()._publish(*a)
        self.trace["pub"].append({**self._cur, "seq": self.seq})
        self._cur = cur

    def close(self) -> None:
        super().close()
        Path(self.out).write_text(json.dumps(self.trace))


class TracedPlanner(planner_service.PlannerService):
    """A Planner service that times taking each state, its control step and publishing the command."""

    Inbox = TimedInbox
    out: str = ""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.trace: list[dict] = []
        self._cur: dict = {}
        self.busy_ns = 0
        """Time the move loop spent on anything but states (library changes, ticks, queries)."""

    def _handle(self, kind: str, handler, item) -> None:
        if kind == "state":
            return super()._handle(kind, handler, item)
        t = now()
        super()._handle(kind, handler, item)
        self.busy_ns += now() - t

    def _on_state(self, payload: bytes) -> None:
        cb, deq = self.inbox.last
        self._cur = cur = {"cb": cb, "deq": deq}
        super()._on_state(payload)
        self._cur = {}  # a reset put elsewhere (a stalled World) belongs to no state
        if "put1" in cur:
            cur["seq"] = S.unpack(payload, S.Limit.STATE)["seq"]
            self.trace.append(cur)

    def _publisher(self, wid: str):
        fresh = wid not in self._pubs
        pubs = super()._publisher(wid)
        if fresh:
            record = lambda: self._cur  # noqa: E731
            pubs = self._pubs[wid] = pubs._replace(command=TimedPublisher(pubs.command, record),
                                                   reset=TimedPublisher(pubs.reset, record))
        return pubs

    def _on_info(self, item) -> None:
        super()._on_info(item)
        for slot in self.slots.values():
            if not hasattr(slot.control, "traced"):
                slot.control.step = timed_step(slot.control.step, lambda: self._cur)
                slot.control.traced = True

    def close(self) -> None:
        super().close()
        Path(self.out).write_text(json.dumps({"states": self.trace, "busy_ns": self.busy_ns}))


def hop_parts(world_trace: dict, planner_trace: dict) -> dict:
    """Each part of :data:`PARTS`, in ms per move: summed over every round trip both traces
    hold (the moves' and the resets') and divided by the moves among them (``parts``; so they
    add up to the time of those round trips, ``traced_moves_per_s``), and
    its median over the moves (``p50``, which a loaded machine's scheduling delays move less);
    ``hop_ms`` and ``move_ms`` the sums of the parts the hop adds and of all of them."""
    pub = {r["seq"]: r for r in world_trace["pub"]}
    take = {r["seq"]: r for r in world_trace["take"]}
    plan = {r["seq"]: r for r in planner_trace["states"]}
    recs = {"pub": pub, "plan": plan, "take": take, "next": {s - 1: r for s, r in pub.items()}}
    seqs = [s for s in plan if s in pub and s in take and s + 1 in pub]
    moves = [s for s in seqs if take[s]["kind"] == "command"]
    n = max(len(moves), 1)
    parts, p50 = {}, {}
    for name, (ra, ka, rb, kb) in PARTS.items():
        ms = {s: (recs[rb][s][kb] - recs[ra][s][ka]) / 1e6 for s in seqs}
        parts[name] = sum(ms.values()) / n
        p50[name] = statistics.median(ms[s] for s in moves) if moves else None
    # The move loop's other work (library changes, ticks, queries) over the whole run, per traced move.
    parts["planner_other"] = planner_trace["busy_ns"] / 1e6 / n
    traced_s = sum(pub[s + 1]["enc0"] - pub[s]["enc0"] for s in seqs) / 1e9
    hop = [k for k in PARTS if k not in IN_PROCESS]
    # States in the traced stretch whose round trip is not whole in both traces: one the Planner
    # answered with no put (a World reset for stalling, elsewhere in its loop) or not at all.
    unjoined = max(seqs) + 1 - min(seqs) - len(seqs) if seqs else 0
    return {"moves": len(moves), "resets": len(seqs) - len(moves), "unjoined": unjoined, "parts": parts, "p50": p50,
            "hop_ms": sum(parts[k] for k in hop), "hop_p50_ms": sum(p50[k] or 0.0 for k in hop),
            "move_ms": sum(parts[k] for k in PARTS), "traced_moves_per_s": len(moves) / traced_s if traced_s else None}


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="traced", metavar="{world,planner}")
    sub.required = True
    for name, module in (("world", actor), ("planner", planner_service)):
        sp = sub.add_parser(name, help=f"a {name} that times its part of every move")
        module.add_arguments(sp)
        sp.add_argument("--trace-out", required=True, help="where to write the timings at exit (JSON)")


def main(args) -> int:
    if args.traced == "world":
        TracedWorld.out = args.trace_out
        return actor.main(args, TracedWorld)
    TracedPlanner.out = args.trace_out
    return planner_service.main(args, TracedPlanner)
