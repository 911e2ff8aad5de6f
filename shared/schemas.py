"""Message schemas: msgpack maps with a schema version, validated on the way in.

Every payload is a msgpack map with ``"v": 2`` (:data:`VERSION`; version 1 is read too).
States travel as ``{"f": form, "d": bytes}``
(form ``"packed"`` or ``"sparse"``, see :mod:`slearn.shared.channels`), a message's states all
packed as one block of rows (bytes, :func:`encode_states`), commands as bytes of
one uint8 magnitude index per actuator. :func:`unpack` refuses payloads over their :class:`Limit`
before parsing, and every ``decode_*`` raises :class:`ProtocolError` with a short code
(``size``, ``msgpack``, ``version``, ``schema``) and a message naming the bad field: the
services count it, log it, answer it where it was a query, and go on. docs/protocol.md
shows one example of every message.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import msgpack
import numpy as np

from slearn.shared.channels import PACKED, ChannelLayout, WireStates
from slearn.shared.episode import Episode, PlanOutcome
from slearn.shared.goals import GoalSet, flag_goal
from slearn.shared.keys import check_id
from slearn.shared.library import SEQUENCE_KINDS

VERSION = 2
"""The schema version this release sends: 2, in which a message's states may travel as one
block of packed rows (:func:`encode_states`)."""
VERSIONS = (1, 2)
"""The schema versions this release reads: 1 (every state its own map) is 2 without the block,
so old journals, snapshots and senders are still read, while a receiver of release 1 refuses
what this one sends as ``version`` (send it again later), never as a verdict."""
KB = 1024
MB = 1024 * KB


class Limit:
    """Largest payload (bytes) :func:`unpack` accepts, per message type, checked before parsing.

    The routers' size filters (deploy/zenoh) drop the inbound messages at the same numbers.
    """

    STATE = 64 * KB
    """``world/<id>/state``."""
    COMMAND = 4 * KB
    """``world/<id>/command``."""
    RESET = 16 * KB
    """``world/<id>/reset``."""
    INFO = 64 * KB
    """A World's answer on ``world/<id>/info``."""
    GOALS = 256 * KB
    """``planner/<id>/goals``."""
    PROGRESS = 256 * KB
    """``planner/<id>/progress``."""
    CURRICULUM = 4 * KB
    """``engine/<id>/curriculum``: the pool's p."""
    EPISODE = 4 * MB
    """An ingest request: one episode or a batch of them."""
    ACK = 256 * KB
    """The Engine's answer to an ingest request (ids acknowledged, duplicate, rejected)."""
    MATCH = 256 * KB
    """A match request: recent states and goals."""
    PLAN = 64 * KB
    """The Engine's answer to a match request."""
    REQUEST = 16 * KB
    """A stats, snapshot, since or info request."""
    ERROR = 16 * KB
    """An error answer to any request."""
    STATS = 1 * MB
    """The Engine's or a Planner's stats (a Planner's carry its goals)."""
    CHANGES = 16 * MB
    """A published change batch, or the Engine's answer to a since request."""
    SNAPSHOT = 16 * MB
    """One page of the Engine's answer to a snapshot request."""


VERDICTS = frozenset({"size", "msgpack", "schema"})
"""Error codes that judge the request itself: sent again unchanged it gets the same answer. Any
other error (``version``, ``internal``, ``storage``: the Engine cannot write its journal now,
or one from Zenoh such as a timeout) says nothing about the request: send it again later."""


class ProtocolError(ValueError):
    """A payload that breaks the protocol; ``code`` is one of size, msgpack, version, schema (or
    internal, storage: a service's own trouble, see VERDICTS)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def pack(msg: dict[str, Any]) -> bytes:
    return msgpack.packb({"v": VERSION, **msg}, use_bin_type=True)


class Packed:
    """A list whose items are packed already, each as byte strings that follow one another:
    :func:`pack_parts` puts it into a map by reference, without packing its items again."""

    __slots__ = ("items",)

    def __init__(self, items: list[tuple[bytes, ...]]):
        self.items = items

    def __len__(self) -> int:
        return len(self.items)


def pack_parts(doc: dict[str, Any]) -> list[bytes]:
    """``doc`` as msgpack, in pieces to write or join in order; a :class:`Packed` value goes in
    as the array of its items. It unpacks as ``doc`` with each Packed value the list of its items
    unpacked. (The Engine's snapshots: a large library's sequences are not copied once more.)"""
    packer = msgpack.Packer(use_bin_type=True)
    parts = [map_head(len(doc))]
    for key, value in doc.items():
        parts.append(packer.pack(key))
        if isinstance(value, Packed):
            parts.append(packer.pack_array_header(len(value.items)))
            for item in value.items:
                parts.extend(item)
        else:
            parts.append(packer.pack(value))
    return parts


def packed_map(fields: dict[str, Any]) -> tuple[int, bytes]:
    """A map's entries packed, without the map's head: (how many, their bytes), for items of a
    :class:`Packed` list that a map head joins to other entries."""
    body = msgpack.packb(fields, use_bin_type=True)
    return len(fields), body[len(map_head(len(fields))) :]


@functools.lru_cache(maxsize=64)
def map_head(n: int) -> bytes:
    """The head of a msgpack map of ``n`` entries."""
    return msgpack.Packer().pack_map_header(n)


def unpack(data: bytes, limit: int, *types: str) -> dict[str, Any]:
    """Parse a payload of at most ``limit`` bytes (a :class:`Limit`) into a map, or raise ProtocolError.

    With ``types``, the map's ``t`` must be one of them (the message types this key takes).
    """
    if not data:
        raise ProtocolError("msgpack", f"empty payload (a msgpack map with \"v\": {VERSION} was expected)")
    if len(data) > limit:
        raise ProtocolError("size", f"payload of {len(data)} bytes exceeds the limit of {limit}")
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several exception types for garbage
        raise ProtocolError("msgpack", f"not msgpack: {type(e).__name__}") from None
    if not isinstance(msg, dict):
        raise ProtocolError("schema", "a payload must be a map")
    v = msg.get("v")
    if type(v) is not int or v not in VERSIONS:  # True and 1.0 equal 1 in Python; only the integer is version 1
        raise ProtocolError("version", f"schema version {v!r} is not one of the integers {VERSIONS[0]}-{VERSIONS[-1]} "
                            f"(this release reads those and sends {VERSION})")
    if types:
        message_type(msg, types)
    return msg


def message_type(msg: dict, types: tuple[str, ...]) -> str:
    """The map's ``t`` when it is one of ``types``; otherwise a ``schema`` error that lists them."""
    t = msg.get("t", ...)
    if t in types:
        return t
    known = ", ".join(repr(x) for x in types)
    if t is ...:
        raise ProtocolError("schema", f"missing field 't' (the message type; this key takes {known})")
    if t not in types:
        raise ProtocolError("schema", f"unknown message type {t!r}; this key takes {known}")
    return t


def field(msg: dict, name: str, types, default=...):
    if name not in msg:
        if default is ...:
            raise ProtocolError("schema", f"missing field {name!r}")
        return default
    v = msg[name]
    if isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise ProtocolError("schema", f"field {name!r} must be {types}, got bool")
    if not isinstance(v, types):
        raise ProtocolError("schema", f"field {name!r} must be {types}, got {type(v).__name__}")
    return v


def number(msg: dict, name: str, lo: float, hi: float, default=...) -> float:
    v = field(msg, name, (int, float), default)
    if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
        raise ProtocolError("schema", f"field {name!r} must be a number in [{lo}, {hi}]")
    return float(v)


def integer(msg: dict, name: str, lo: int, hi: int, default=...) -> int:
    v = field(msg, name, int, default)
    if not lo <= v <= hi:
        raise ProtocolError("schema", f"field {name!r} must be an integer in [{lo}, {hi}]")
    return int(v)


# -- states and commands ------------------------------------------------------------------


def encode_state(layout: ChannelLayout, state: np.ndarray, form: str | None = None) -> dict[str, Any]:
    f, d = layout.encode(state, form)
    return {"f": f, "d": d}


def encode_dense_state(layout: ChannelLayout, dense: np.ndarray) -> dict[str, Any]:
    """``encode_state(layout, layout.from_dense(dense))``, cheaper (a World's observation)."""
    f, d = layout.encode_dense(dense)
    return {"f": f, "d": d}


def decode_state(layout: ChannelLayout, obj: Any, what: str = "state") -> np.ndarray:
    if not isinstance(obj, dict) or not isinstance(obj.get("f"), str) or not isinstance(obj.get("d"), bytes):
        raise ProtocolError("schema", f"{what} must be a map {{f: form, d: bytes}}")
    try:
        return layout.decode(obj["f"], obj["d"])
    except ValueError as e:
        raise ProtocolError("schema", f"{what}: {e}") from None


def encode_states(layout: ChannelLayout, states) -> bytes | list[dict[str, Any]]:
    """A message's states (a :class:`WireStates`, or sparse states): one block of packed rows
    (``n x layout.n_bytes`` bytes) when every state is packed, as their smaller form or as they
    came, else one ``{"f": form, "d": bytes}`` map each."""
    if isinstance(states, WireStates):
        rows = states.packed_rows()
        return rows.tobytes() if rows is not None else [{"f": f, "d": d} for f, d in states.wire()]
    encoded = [layout.encode(s) for s in states]
    if encoded and all(f == PACKED for f, _ in encoded):
        return b"".join(d for _, d in encoded)
    return [{"f": f, "d": d} for f, d in encoded]


def states_count(layout: ChannelLayout, states: Any, what: str = "states") -> int:
    """How many states a message's ``states`` (a list of maps or a block of packed rows) holds."""
    if isinstance(states, bytes):
        if len(states) % layout.n_bytes:
            raise ProtocolError("schema", f"{what}: a block of packed states is a multiple of "
                                f"{layout.n_bytes} bytes, not {len(states)}")
        return len(states) // layout.n_bytes
    if not isinstance(states, list):
        raise ProtocolError("schema", f"{what} must be a list of states or a block of packed states (bytes)")
    return len(states)


def decode_states(layout: ChannelLayout, objs: list | bytes, what: str = "states") -> WireStates:
    """``[decode_state(layout, o, f"{what}[i]") ...]`` as :class:`WireStates`: all checked now,
    the packed ones unpacked together when first read. ``objs`` may also be one block of
    packed rows (bytes)."""
    if isinstance(objs, bytes):
        states_count(layout, objs, what)  # a whole number of rows
        try:
            return WireStates.block(layout, objs)
        except ValueError as e:
            raise ProtocolError("schema", f"{what}{e}") from None
    try:  # the common case in two comprehensions; a bad item is then found and named one by one
        forms, datas = [o["f"] for o in objs], [o["d"] for o in objs]
        well_formed = all(type(f) is str for f in forms) and all(type(d) is bytes for d in datas)
    except (TypeError, KeyError):
        well_formed = False
    if not well_formed:
        for i, obj in enumerate(objs):
            if not isinstance(obj, dict) or not isinstance(obj.get("f"), str) or not isinstance(obj.get("d"), bytes):
                raise ProtocolError("schema", f"{what}[{i}] must be a map {{f: form, d: bytes}}")
        forms, datas = [o["f"] for o in objs], [o["d"] for o in objs]  # str and bytes subclasses
    try:
        return WireStates(layout, forms, datas)
    except ValueError as e:
        raise ProtocolError("schema", f"{what}{e}") from None


def encode_command(cmd: np.ndarray) -> bytes:
    return np.asarray(cmd, dtype=np.uint8).tobytes()


def decode_command(data: Any, n_actuators: int, n_magnitudes: int, what: str = "command") -> np.ndarray:
    if not isinstance(data, bytes) or len(data) != n_actuators:
        raise ProtocolError("schema", f"{what} must be {n_actuators} bytes")
    cmd = np.frombuffer(data, dtype=np.uint8).astype(np.int64)
    if cmd.max(initial=0) >= n_magnitudes:
        raise ProtocolError("schema", f"{what} magnitudes must be < {n_magnitudes}")
    return cmd


def decode_commands(data: Any, n: int, n_actuators: int, n_magnitudes: int) -> np.ndarray:
    if not isinstance(data, bytes) or len(data) != n * n_actuators:
        raise ProtocolError("schema", f"commands must be {n} x {n_actuators} bytes")
    cmds = np.frombuffer(data, dtype=np.uint8).astype(np.int64).reshape(n, n_actuators)
    if cmds.size and cmds.max() >= n_magnitudes:
        raise ProtocolError("schema", f"command magnitudes must be < {n_magnitudes}")
    return cmds


# -- episodes (Planner -> Engine) ---------------------------------------------------------


MAX_EPISODE_ID = 200
"""Longest episode id (characters)."""


def encode_episode(ep: Episode, layout: ChannelLayout, episode_id: str, goals: list[dict] | None = None) -> dict[str, Any]:
    """An episode for ingest; ``goals`` (a ``GoalSet.to_list()``) names the goals it was judged
    by, when they are not the World's goal flag."""
    msg = {
        "t": "episode",
        "id": episode_id,
        "worker": ep.worker,
        "progress": float(ep.progress),
        "goal": bool(ep.goal_reached),
        "states": encode_states(layout, ep.states),
        "commands": encode_command(ep.commands.reshape(-1)) if ep.commands.size else b"",
        "plans": [[p.seq_id, p.offset, p.start, p.expected, p.end, bool(p.success)] for p in ep.plans],
    }
    if goals is not None:
        msg["goals"] = goals
    return msg


@functools.lru_cache(maxsize=16)
def _flag_goal(channel: int) -> GoalSet:
    """flag_goal(channel), made once: every episode of a World with a goal flag is judged by it
    (only read here, never changed)."""
    return flag_goal(channel)


def episode_goals(msg: dict, layout: ChannelLayout) -> GoalSet | None:
    """The goals an episode was judged by: the ones it names, else the World's goal flag (None: neither)."""
    named = field(msg, "goals", list, None)
    if named is None:
        return _flag_goal(layout.offset("goal")) if "goal" in layout else None
    try:
        return GoalSet.from_list(named, layout.size)
    except ValueError as e:
        raise ProtocolError("schema", f"goals: {e}") from None


def reaches(goals: GoalSet, states: WireStates) -> bool:
    """Whether the last state satisfies ``goals``, read from its packed bits when it came packed."""
    row = states.packed_row(-1)
    return goals.satisfied_packed(row) if row is not None else goals.satisfied(states[-1])


def decode_episode(msg: dict, layout: ChannelLayout, n_actuators: int, n_magnitudes: int, max_moves: int = 1000,
                   states: WireStates | None = None, commands: np.ndarray | None = None):
    """An (episode id, Episode) from a validated map.

    ``states`` and ``commands``, when given, are the map's own, already checked
    (:func:`decode_episodes` checks a batch's together).

    ``goal`` is checked against the episode's last state: true exactly when the episode made
    a move and its last state satisfies the goals in force (:func:`episode_goals`), as a
    Planner judges it. What the Engine cannot check from the episode alone (the plans' ids
    against its library) it checks in ``Engine``; the rest (that the commands were the ones
    executed, that the states are what the World reported) it trusts the Planner for.
    """
    message_type(msg, ("episode",))
    ep_id = field(msg, "id", str)
    if not 0 < len(ep_id) <= MAX_EPISODE_ID:
        raise ProtocolError("schema", f"episode id must be 1-{MAX_EPISODE_ID} characters")
    try:
        worker = check_id(field(msg, "worker", str), "worker")
    except ValueError as e:
        raise ProtocolError("schema", str(e)) from None
    states_raw = field(msg, "states", (list, bytes))
    if not 1 <= states_count(layout, states_raw) <= max_moves + 1:
        raise ProtocolError("schema", f"an episode holds 1 to {max_moves + 1} states")
    if states is None:
        states = decode_states(layout, states_raw)
    n = len(states) - 1
    if commands is None:
        commands = decode_commands(field(msg, "commands", bytes), n, n_actuators, n_magnitudes)
    plans = []
    for i, p in enumerate(field(msg, "plans", list, [])):
        if (not isinstance(p, list) or len(p) != 6 or not all(isinstance(x, int) and not isinstance(x, bool) for x in p[:5])
                or not isinstance(p[5], bool)):
            raise ProtocolError("schema", f"plans[{i}] must be [seq_id, offset, start, expected, end, success]")
        seq_id, offset, start, expected, end, success = p
        if seq_id < 0 or offset < 0 or not 0 <= start <= end <= n or expected < 1:
            raise ProtocolError("schema", f"plans[{i}] is out of range")
        plans.append(PlanOutcome(seq_id, offset, start, expected, end, success))
    goal = field(msg, "goal", bool)
    goals = episode_goals(msg, layout)
    if goals is None:
        if goal:
            raise ProtocolError("schema", "goal is true but this world has no goal flag: name the goals (goals)")
    elif goal and n == 0:
        raise ProtocolError("schema", "goal is true but the episode made no move (a start state reaches no goal)")
    elif goal != reaches(goals, states):
        which = "none of the goals in force" if goal else "the goals in force"
        raise ProtocolError("schema", f"goal is {str(goal).lower()} but the last state satisfies {which}"
                            + ("" if "goals" in msg else " (the goal flag: the episode names no goals)"))
    ep = Episode(states, commands, goal, plans, worker, number(msg, "progress", 0, 100, 0.0))
    return ep_id, ep


def decode_episodes(items: list, layout: ChannelLayout, n_actuators: int, n_magnitudes: int,
                    max_moves: int = 1000) -> list:
    """``decode_episode`` of each item of a batch: an (episode id, Episode), or the ProtocolError
    that rejects it. The states and commands of every item that sends them all packed and well
    formed are checked together, in one pass over the batch; the others (and any that pass
    cannot accept) are decoded alone, which names what is wrong."""
    checked = _wire_checked_together(items, layout, n_actuators, n_magnitudes, max_moves)
    out: list = []
    for k, item in enumerate(items):
        try:
            if not isinstance(item, dict):
                raise ProtocolError("schema", "an episode must be a map")
            out.append(decode_episode(item, layout, n_actuators, n_magnitudes, max_moves, *checked.get(k, (None, None))))
        except ProtocolError as e:
            out.append(e)
    return out


def _wire_checked_together(items: list, layout: ChannelLayout, n_actuators: int, n_magnitudes: int,
                           max_moves: int) -> dict[int, tuple[WireStates, np.ndarray]]:
    """For the items whose states all came packed with the layout's width (as one block, or a
    map each) and whose commands have the right length: item index -> (states, commands),
    checked as decode_states and decode_commands check them (no bit past the last channel,
    magnitudes in range)."""
    width, picked, blocks, datas, cmds, sizes = layout.n_bytes, [], [], [], [], []
    for k, item in enumerate(items):
        try:
            objs, c = item["states"], item["commands"]
        except (TypeError, KeyError):
            continue
        if type(c) is not bytes:
            continue
        if type(objs) is bytes:  # one block of packed rows
            n, ragged = divmod(len(objs), width)
            if ragged or not 1 <= n <= max_moves + 1 or len(c) != (n - 1) * n_actuators:
                continue
            block, d = objs, None
        else:
            if type(objs) is not list or not 1 <= len(objs) <= max_moves + 1 or len(c) != (len(objs) - 1) * n_actuators:
                continue
            try:
                forms, d = [o["f"] for o in objs], [o["d"] for o in objs]
            except (TypeError, KeyError):
                continue
            # Each a set of one: every form packed, every state bytes of the layout's width.
            if not (forms.count(PACKED) == len(forms) and set(map(type, d)) == {bytes} and set(map(len, d)) == {width}):
                continue
            block, n = b"".join(d), len(d)
        picked.append(k)
        blocks.append(block)
        datas.append(d)
        cmds.append(c)
        sizes.append(n)
    if not picked:
        return {}
    rows = np.frombuffer(b"".join(blocks), dtype=np.uint8).reshape(-1, width)
    commands = np.frombuffer(b"".join(cmds), dtype=np.uint8)
    ends = np.cumsum(sizes)
    cmd_ends = (ends - np.arange(1, len(sizes) + 1)) * n_actuators  # an episode of s states has s - 1 commands
    bad = set(np.searchsorted(ends, np.flatnonzero(rows[:, -1] & layout.tail_mask), side="right").tolist())
    bad.update(np.searchsorted(cmd_ends, np.flatnonzero(commands >= n_magnitudes), side="right").tolist())
    commands = commands.astype(np.int64)
    out, a, c0 = {}, 0, 0
    for j, (k, b, c1) in enumerate(zip(picked, ends.tolist(), cmd_ends.tolist())):
        if j not in bad:
            out[k] = (WireStates.packed(layout, rows[a:b], datas[j]), commands[c0:c1].reshape(-1, n_actuators))
        a, c0 = b, c1
    return out


# -- the pool's curriculum (Engine -> Planners) ----------------------------------------


def decode_curriculum(msg: dict) -> tuple[float, int, int]:
    """The (p, n_s, moves) of a publication on ``engine/<id>/curriculum`` (Eq. 2 over the pool)."""
    return (number(msg, "p", 0.0, 100.0), integer(msg, "n_s", 0, 2**31), integer(msg, "moves", 0, 2**62))


# -- library changes (Engine -> replicas) -------------------------------------------------


def encode_change(change: dict[str, Any], layout: ChannelLayout) -> dict[str, Any]:
    if change["op"] != "add":
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in change.items()}
    out = {k: v for k, v in change.items() if k not in ("states", "packed_states", "commands")}
    # Already packed rows (a snapshot of the library), or the states (an episode's trail: as they came).
    out["states"] = change["packed_states"] if "packed_states" in change else encode_states(layout, change["states"])
    cmds = np.asarray(change["commands"])
    out["commands"] = encode_command(cmds.reshape(-1)) if cmds.size else b""
    out["weight"] = float(out["weight"])
    return out


def decode_change(obj: Any, layout: ChannelLayout, n_actuators: int, n_magnitudes: int) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise ProtocolError("schema", "a change must be a map")
    op = field(obj, "op", str)
    seq_id = integer(obj, "id", 0, 2**62)
    if op == "remove":
        return {"op": op, "id": seq_id}
    if op == "weight":
        return {"op": op, "id": seq_id, "weight": number(obj, "weight", -1e9, 1e9),
                "successes": integer(obj, "successes", 0, 2**62), "failures": integer(obj, "failures", 0, 2**62)}
    if op != "add":
        raise ProtocolError("schema", f"unknown change op {op!r}")
    kind = field(obj, "kind", str)
    if kind not in SEQUENCE_KINDS:
        raise ProtocolError("schema", f"kind must be one of {SEQUENCE_KINDS}")
    states = decode_states(layout, field(obj, "states", (list, bytes)))
    if not states:
        raise ProtocolError("schema", "a sequence holds at least one state")
    return {
        "op": op, "id": seq_id, "kind": kind, "states": states,
        "commands": decode_commands(field(obj, "commands", bytes), len(states) - 1, n_actuators, n_magnitudes),
        "weight": number(obj, "weight", -1e9, 1e9),
        "successes": integer(obj, "successes", 0, 2**62, 0), "failures": integer(obj, "failures", 0, 2**62, 0),
        "source": integer(obj, "source", -1, 2**62, -1), "source_offset": integer(obj, "source_offset", 0, 2**31, 0),
        "worker": field(obj, "worker", str, ""),
    }


def decode_snapshot(doc: dict, layout: ChannelLayout, n_actuators: int, n_magnitudes: int) -> dict[str, Any]:
    """An encoded library snapshot (the Engine's file, or a download's pages joined) in the
    form ``SequenceLibrary.from_snapshot`` takes; its adds are decoded as they are read."""
    adds = field(doc, "sequences", list)
    return {
        "version": integer(doc, "version", 0, 2**62),
        "next_id": integer(doc, "next_id", 0, 2**62),
        "counters": field(doc, "counters", dict, {}),
        "sequences": (decode_change(a, layout, n_actuators, n_magnitudes) for a in adds),
    }


def error_reply(err: ProtocolError) -> bytes:
    return pack({"t": "error", "code": err.code, "error": err.message})


_ERROR_PREFIX = pack({"t": "error"})[1:]  # after the map header: "v": VERSION, "t": "error"


def is_error(reply: bytes) -> bool:
    """Whether a reply built by :func:`pack` is an error (without parsing a large reply)."""
    return reply[1 : 1 + len(_ERROR_PREFIX)] == _ERROR_PREFIX
