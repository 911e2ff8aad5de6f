"""Bad input at scale: a bounded, seeded fuzz of every service input over Zenoh.

Each input key of the engine (ingest, match, stats, snapshot, since), the world (command,
reset) and the planner (goals, states, library changes, stats) gets a few hundred payloads:
random bytes, random msgpack, valid messages with mutated fields, valid payloads with
mutated bytes, and now and then one over the size limit. 3,300 in all. Afterwards every
service is still up and still does its job, every query got exactly one answer, every
bad payload was counted, and the engine's library (version, content, journal files) is
what it was. tests/test_bad_input.py checks one payload of each kind of error exactly;
this is the volume. Three crashes it found (now fixed) have a test each; the last test
checks the size limits that deploy/zenoh/router-local.json5 enforces at the router, at the byte.
"""

from __future__ import annotations

import contextlib
import copy
import os

import msgpack
import numpy as np
import pytest
import zenoh

from _zenoh_harness import ZENOH, client_conf, free_port, random_episode, router, until_received, wait_for
from slearn.services.common.cluster import Cluster
from slearn.shared import keys
from slearn.shared import schemas as S

NS = "fuzz"
BLOCK = zenoh.CongestionControl.BLOCK  # a put waits rather than being dropped when queues fill
SEED = int(os.environ.get("SLEARN_FUZZ_SEED", "20240611"))  # another seed: another 3,300 payloads
N_ENGINE, N_WORLD, N_PLANNER = 300, 500, 300  # per input key: 5 x 300 + 2 x 500 + 3 x 300 + 100 stats queries
FIELDS = ["v", "t", "id", "seq", "command", "commands", "states", "state", "f", "d", "goals", "mode", "progress",
          "faults", "seed", "episodes", "page", "version", "from", "to", "changes", "op", "kind", "library", "world",
          "move", "episode", "plans", "goal", "select", "threshold", "active", "inactive", "weight", "worker"]


class Fuzzer:
    """Seeded bad payloads around a list of valid messages."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def pick(self, xs):
        return xs[int(self.rng.integers(len(xs)))]

    def value(self, depth: int = 0):
        r = int(self.rng.integers(14 if depth < 3 else 10))
        if r == 0:
            return None
        if r == 1:
            return bool(self.rng.integers(2))
        if r == 2:
            return int(self.rng.integers(-2**31, 2**31))
        if r == 3:
            return self.pick([0, 1, -1, 2**63 - 1, -2**63, 2**64 - 1, 2**32, 255, 256, 10**6])
        if r == 4:
            return self.pick([0.0, -0.0, 1e308, -1e308, float("nan"), float("inf"), float("-inf"), 0.5, 100.0, 101.0])
        if r == 5:
            return self.pick(["", "packed", "sparse", "episode", "batch", "add", "remove", "weight", "channels",
                              "replace", "x" * 300, "\u00ff\u2603", "../..", "w0", "w9"])
        if r == 6:
            return self.rng.bytes(int(self.rng.integers(0, 64)))
        if r == 7:
            return bytes(int(self.rng.integers(0, 40)))
        if r == 8:
            return str(self.rng.integers(0, 10**6))
        if r == 9:
            return self.rng.bytes(int(self.pick([1, 3, 7, 26, 64, 512])))
        if r in (10, 11):
            return [self.value(depth + 1) for _ in range(int(self.rng.integers(0, 5)))]
        return {(self.pick(FIELDS) if self.rng.random() < 0.8 else self.value(3)): self.value(depth + 1)
                for _ in range(int(self.rng.integers(0, 6)))}

    def mutated(self, obj):
        obj = copy.deepcopy(obj)
        for _ in range(int(self.rng.integers(1, 4))):
            self._mutate(obj, 0)
        return obj

    def _mutate(self, obj, depth: int) -> None:
        if isinstance(obj, dict) and obj:
            k = self.pick(list(obj))
            r = self.rng.random()
            if r < 0.25:
                del obj[k]
            elif r < 0.6 or depth > 4:
                obj[k] = self.value(1)
            elif r < 0.7:
                obj[self.pick(FIELDS)] = self.value(1)
            elif isinstance(obj[k], bytes) and obj[k]:
                b = bytearray(obj[k])
                b[int(self.rng.integers(len(b)))] ^= 1 << int(self.rng.integers(8))
                obj[k] = bytes(b) if self.rng.random() < 0.5 else bytes(b[: int(self.rng.integers(len(b)))])
            else:
                self._mutate(obj[k], depth + 1)
        elif isinstance(obj, list) and obj:
            i = int(self.rng.integers(len(obj)))
            r = self.rng.random()
            if r < 0.2:
                del obj[i]
            elif r < 0.35:
                obj.append(copy.deepcopy(obj[i]))
            elif r < 0.6:
                obj[i] = self.value(1)
            else:
                self._mutate(obj[i], depth + 1)

    def mutated_bytes(self, data: bytes) -> bytes:
        b = bytearray(data)
        for _ in range(int(self.rng.integers(1, 5))):
            if not b:
                b += self.rng.bytes(4)
                continue
            i = int(self.rng.integers(len(b)))
            r = self.rng.random()
            if r < 0.4:
                b[i] ^= 1 << int(self.rng.integers(8))
            elif r < 0.6:
                b[i] = int(self.rng.integers(256))
            elif r < 0.75:
                del b[i:]
            elif r < 0.9:
                b[i:i] = self.rng.bytes(int(self.rng.integers(1, 9)))
            else:  # a huge announced length: a map, an array or a binary of 2**31 - 1
                b[i:i + 5] = self.pick([b"\xdf\x7f\xff\xff\xff", b"\xdd\x7f\xff\xff\xff", b"\xc6\x7f\xff\xff\xff", b"\xc1"])
        return bytes(b)

    def payloads(self, valid: list[dict], n: int, limit: int):
        for i in range(n):
            r = self.rng.random()
            if i % 100 == 99:
                yield self.rng.bytes(16) + bytes(limit)  # over the size limit
            elif r < 0.15:
                yield self.rng.bytes(int(self.rng.integers(0, 200)))
            elif r < 0.35:
                yield msgpack.packb(self.value(), use_bin_type=True)
            elif r < 0.45:
                yield msgpack.packb({"v": 1, **{self.pick(FIELDS): self.value(1) for _ in range(4)}}, use_bin_type=True)
            elif r < 0.8:
                yield msgpack.packb(self.mutated(self.pick(valid)), use_bin_type=True)
            else:
                yield self.mutated_bytes(msgpack.packb(self.pick(valid), use_bin_type=True))


# -- the world kind, valid messages and what would change the library ---------------------


@pytest.fixture(scope="module")
def planar():
    from slearn.services.world import describe_world, make_world

    world = make_world("planar", seed=1)
    yield world, describe_world("planar")
    world.close()


def episodes(world, n: int) -> list[dict]:
    return [{"v": S.VERSION, **S.encode_episode(random_episode(world, seed), world.layout, f"fuzz:pre:{seed}")}
            for seed in range(n)]


def would_ingest(payload: bytes, world, info: dict) -> bool:
    """Whether the engine would take anything from ``payload``: its own decoders, as the oracle."""
    try:
        msg = S.unpack(payload, S.Limit.EPISODE)
    except S.ProtocolError:
        return False
    items = msg.get("episodes") if msg.get("t") == "batch" else [msg]
    for item in items if isinstance(items, list) else []:
        if isinstance(item, dict):
            try:
                S.decode_episode(item, world.layout, world.n_actuators, world.n_magnitudes, int(info.get("max_moves", 10)))
                return True
            except S.ProtocolError:
                pass
    return False


# -- the services --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """An embedded router with no limits of its own (the services must defend themselves) and
    the engine with a journal on disk."""
    tmp = tmp_path_factory.mktemp("fuzz")
    with Cluster(tmp, namespace=NS, world="planar") as cluster:
        cluster.router()
        yield {"tmp": tmp, "ep": cluster.endpoint, "cluster": cluster, "engine": cluster.engine()}


def k(topic: str, id: str) -> str:
    return keys.key(NS, topic, id)


@contextlib.contextmanager
def stand_in_world(session, wid: str, info: dict):
    """A World that only holds its token, answers its info and keeps the resets it gets, so
    that a Planner takes it on and the test sends its states."""
    resets = []
    answer = lambda q: q.reply(q.key_expr, S.pack({"t": "info", "id": wid, **info}))  # noqa: E731
    with session.declare_subscriber(k(keys.WORLD_RESET, wid), lambda x: resets.append(x.payload.to_bytes())), \
            session.declare_queryable(k(keys.WORLD_INFO, wid), answer), \
            session.liveliness().declare_token(k(keys.WORLD_ALIVE, wid)):
        yield resets


def ask(session, key: str, payload: bytes | None = None, timeout: float = 10.0):
    replies = list(session.get(key, payload=payload, timeout=timeout))
    assert len(replies) == 1, f"{key}: {len(replies)} answers to one query"
    return replies[0]


def engine_state(session, tmp) -> tuple:
    stats = S.unpack(ask(session, k(keys.ENGINE_STATS, "main"), S.pack({"t": "stats"})).ok.payload.to_bytes(), S.Limit.STATS)
    snap = S.unpack(ask(session, k(keys.ENGINE_SNAPSHOT, "main"), S.pack({"t": "snapshot", "page": 0})).ok.payload.to_bytes(),
                    S.Limit.SNAPSHOT)
    files = sorted((p.name, p.stat().st_size) for p in (tmp / "engine").iterdir())
    return stats, (stats["library"], snap["sequences"], snap["pages"], files)


def test_engine_takes_thousands_of_bad_requests_and_its_library_does_not_move(stack, planar):
    world, info = planar
    pre = episodes(world, 3)
    with zenoh.open(client_conf(stack["ep"])) as s:
        wait_for(lambda: [r for r in s.get(k(keys.ENGINE_STATS, "main"), payload=S.pack({"t": "stats"}), timeout=2) if r.ok],
                 30, 0.2, "the engine")
        ack = ask(s, k(keys.ENGINE_INGEST, "main"), S.pack({"t": "batch", "episodes": pre}))
        assert len(S.unpack(ack.ok.payload.to_bytes(), S.Limit.ACK)["ids"]) == 3
        stats0, library0 = engine_state(s, stack["tmp"])
        assert library0[0]["version"] >= 3
        layout = world.layout
        state = lambda e, i: e["states"][i]  # noqa: E731
        valid = {
            keys.ENGINE_INGEST: (S.Limit.EPISODE, [*pre, {"v": 1, "t": "batch", "episodes": pre[:2]}]),
            keys.ENGINE_MATCH: (S.Limit.MATCH, [{"v": 1, "t": "match", "states": [state(e, 0), state(e, 1)]} for e in pre] + [
                {"v": 1, "t": "match", "states": [state(pre[0], 2)], "select": "weight", "threshold": 0.95,
                 "goals": [{"kind": "channels", "active": [layout.offset("goal")], "inactive": []}]}]),
            keys.ENGINE_STATS: (S.Limit.REQUEST, [{"v": 1, "t": "stats"}]),
            keys.ENGINE_SNAPSHOT: (S.Limit.REQUEST, [{"v": 1, "t": "snapshot", "page": 0},
                                             {"v": 1, "t": "snapshot", "page": 0, "version": library0[0]["version"]}]),
            keys.ENGINE_SINCE: (S.Limit.REQUEST, [{"v": 1, "t": "since", "version": 0}, {"v": 1, "t": "since", "version": 2}]),
        }
        fuzz = Fuzzer(SEED)
        sent = errors = skipped = 0
        for topic, (limit, msgs) in valid.items():
            for payload in fuzz.payloads(msgs, N_ENGINE, limit):
                if topic == keys.ENGINE_INGEST and would_ingest(payload, world, info):
                    skipped += 1  # a valid episode after all: the library would rightly take it
                    continue
                reply = ask(s, k(topic, "main"), payload)
                sent += 1
                if reply.ok is None:
                    err = S.unpack(reply.err.payload.to_bytes(), S.Limit.ERROR)
                    assert err["t"] == "error" and err["code"] in ("size", "msgpack", "version", "schema"), err
                    errors += 1
        assert sent >= 5 * N_ENGINE - 50 and skipped < 50
        stats1, library1 = engine_state(s, stack["tmp"])
        assert library1 == library0, "bad requests changed the library or its files"
        assert stats1["errors_total"] - stats0["errors_total"] >= errors > sent // 2
        assert stack["engine"].alive()
        # ...and it still does its job.
        fresh = {**episodes(world, 4)[3], "id": "fuzz:after"}  # a trail the library does not hold yet
        ack = S.unpack(ask(s, k(keys.ENGINE_INGEST, "main"), S.pack(fresh)).ok.payload.to_bytes(), S.Limit.ACK)
        assert ack["ids"] == ["fuzz:after"] and ack["version"] > library0[0]["version"]


def test_world_takes_thousands_of_bad_commands_and_resets_and_still_moves(stack, planar):
    with stack["cluster"].world("w0", seed=1) as w:
        with zenoh.open(client_conf(stack["ep"])) as s:
            def info():
                replies = [r for r in s.get(k(keys.WORLD_INFO, "w0"), timeout=5) if r.ok]
                return S.unpack(replies[0].ok.payload.to_bytes(), S.Limit.INFO) if replies else None

            def handled(i):
                return sum(i["counts"].values()) + sum(i["errors"].values())

            states = []
            s.declare_subscriber(k(keys.WORLD_STATE, "w0"), lambda x: states.append(S.unpack(x.payload.to_bytes(), S.Limit.STATE)))
            wait_for(info, 30, 0.2, "the world")
            # Its subscribers are declared before its info queryable: a put now reaches it.
            s.put(k(keys.WORLD_RESET, "w0"), S.pack({"t": "reset", "progress": 0.0}))
            wait_for(lambda: states, 10, what="the first state")
            seq = states[-1]["seq"]
            valid = {
                keys.WORLD_COMMAND: (S.Limit.COMMAND, [{"v": 1, "t": "command", "seq": seq, "command": bytes([4, 4, 4])},
                                                 {"v": 1, "t": "command", "seq": seq + 1, "command": bytes([0, 8, 2])}]),
                keys.WORLD_RESET: (S.Limit.RESET, [{"v": 1, "t": "reset", "progress": 50.0},
                                             {"v": 1, "t": "reset", "progress": 10.0, "seed": 3},
                                             {"v": 1, "t": "reset", "progress": 100.0, "faults": []}]),
            }
            before = handled(info())
            fuzz, sent = Fuzzer(SEED + 1), 0
            for topic, (limit, msgs) in valid.items():
                for payload in fuzz.payloads(msgs, N_WORLD, limit):
                    s.put(k(topic, "w0"), payload, congestion_control=BLOCK)
                    sent += 1
            # Every payload was handled: a reset, a move, a stale command, or a counted error.
            final = wait_for(lambda: (i := info()) and handled(i) >= before + sent and i, 60, 0.2, "every payload handled")
            assert handled(final) == before + sent
            assert sum(final["errors"].values()) > sent // 2 and w.alive()
            # ...and it still moves: a reset, then a command for the state it sends.
            n = len(states)
            s.put(k(keys.WORLD_RESET, "w0"), S.pack({"t": "reset", "progress": 0.0}))
            wait_for(lambda: len(states) > n and states[-1]["move"] == 0, 10, what="a fresh episode")
            s.put(k(keys.WORLD_COMMAND, "w0"), S.pack({"t": "command", "seq": states[-1]["seq"], "command": bytes([4, 4, 4])}))
            wait_for(lambda: states[-1]["move"] == 1, 10, what="one move")


def test_planner_takes_thousands_of_bad_goals_states_and_changes_and_keeps_a_true_replica(stack, planar):
    world, info = planar
    layout = world.layout
    # A stand-in world w9, so fuzzed states reach the move loop.
    with zenoh.open(client_conf(stack["ep"])) as s, stand_in_world(s, "w9", info) as resets:
        with stack["cluster"].planner("p0", "w9") as planner:
            wait_for(lambda: resets, 30, 0.1, "the planner to take on w9")

            def stats():
                r = ask(s, k(keys.PLANNER_STATS, "p0"))
                return S.unpack(r.ok.payload.to_bytes(), S.Limit.STATS)

            engine = lambda: S.unpack(ask(s, k(keys.ENGINE_STATS, "main"), S.pack({"t": "stats"})).ok.payload.to_bytes(),  # noqa: E731
                                      S.Limit.STATS)
            enc = lambda ids: S.encode_state(layout, layout.sparse(ids))  # noqa: E731
            st0 = wait_for(lambda: (x := stats())["synced"] and x, 30, 0.2, "the planner's replica")
            state = {"v": 1, "t": "state", "world": "w9", "seq": 1, "episode": 1, "move": 0, "state": enc([1, 2, 30]),
                     "goal": False, "terminated": False, "truncated": False, "reward": 0.0, "progress": 0.0}
            add = {"op": "add", "id": 10**6, "kind": "success", "states": [enc([1, 2]), enc([3, layout.offset("goal")])],
                   "commands": bytes([4, 4, 4]), "weight": 1.0}
            valid = {
                k(keys.PLANNER_GOALS, "p0"): (S.Limit.GOALS, [
                    {"v": 1, "t": "goals", "goals": [{"kind": "channels", "active": [layout.offset("goal")]}]},
                    {"v": 1, "t": "goals", "mode": "add", "goals": [{"kind": "channels", "active": [3], "inactive": [4]}]}]),
                k(keys.WORLD_STATE, "w9"): (S.Limit.STATE, [state, {**state, "seq": 2, "move": 1, "progress": None},
                                                      {**state, "seq": 3, "move": 2, "goal": True, "terminated": True}]),
                # Valid in form, but from a library this planner does not hold: never applied.
                k(keys.ENGINE_CHANGES, "main"): (S.Limit.CHANGES, [
                    {"v": 1, "t": "changes", "library": "forged", "from": st0["version"], "to": st0["version"] + 1,
                     "changes": [add]},
                    {"v": 1, "t": "changes", "library": "forged", "from": 0, "to": 1, "changes": [{"op": "remove", "id": 0}]}]),
            }
            fuzz = Fuzzer(SEED + 2)
            for key, (limit, msgs) in valid.items():
                for payload in fuzz.payloads(msgs, N_PLANNER, limit):
                    s.put(key, payload, congestion_control=BLOCK)
            for payload in fuzz.payloads([{"v": 1, "t": "stats"}], 100, S.Limit.REQUEST):
                assert ask(s, k(keys.PLANNER_STATS, "p0"), payload).ok is not None  # answered, whatever was asked
            # Still up, errors counted, and its replica is the engine's library, not the fuzzer's.
            def caught_up():
                st, en = stats(), engine()
                return st["synced"] and st["version"] == en["library"]["version"] and \
                    st["library"] == en["library"]["sequences"] and st
            st = wait_for(caught_up, 60, 0.5, "the replica to equal the engine's library")
            assert st["errors_total"] > N_PLANNER and st["replica"]["bad"] > 0
            assert planner.alive()


# -- crashes this fuzz found once, fixed in the services: they stay fixed -------------------


def test_world_survives_a_reset_with_a_negative_seed(stack):
    with stack["cluster"].world("w5") as w:
        with zenoh.open(client_conf(stack["ep"])) as s:
            wait_for(lambda: [r for r in s.get(k(keys.WORLD_INFO, "w5"), timeout=2) if r.ok], 30, 0.2, "the world")
            s.put(k(keys.WORLD_RESET, "w5"), S.pack({"t": "reset", "progress": 0.0, "seed": -1}))
            replies = [r for r in s.get(k(keys.WORLD_INFO, "w5"), timeout=5) if r.ok]
            assert replies and w.alive(), "the world died of a reset with seed -1"


def test_planner_survives_a_liveliness_token_with_an_invalid_world_id(stack):
    with stack["cluster"].planner("p5") as planner:
        with zenoh.open(client_conf(stack["ep"])) as s:
            token = s.liveliness().declare_token(f"slearn/{NS}/world/not a valid id/alive")
            replies = [r for r in s.get(k(keys.PLANNER_STATS, "p5"), timeout=5) if r.ok]
            token.undeclare()
            assert replies and planner.alive(), "the planner died of a world id it cannot use"


def test_planner_survives_a_state_without_a_move_number(stack, planar):
    world, info = planar
    with zenoh.open(client_conf(stack["ep"])) as s, stand_in_world(s, "w8", info) as resets:
        with stack["cluster"].planner("p8", "w8") as planner:
            wait_for(lambda: resets, 30, 0.1, "the planner to take on w8")
            s.put(k(keys.WORLD_STATE, "w8"), S.pack({"t": "state", "world": "w8", "seq": 5,
                                                      "state": S.encode_state(world.layout, world.layout.sparse([1]))}))
            replies = [r for r in s.get(k(keys.PLANNER_STATS, "p8"), timeout=5) if r.ok]
            assert replies and planner.alive(), "the planner died of a state without a move number"


# -- the router's own limits ----------------------------------------------------------------


def test_router_json5_drops_messages_over_the_limits_at_the_byte(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    with router(tmp_path, ZENOH / "router-local.json5", ep):
        with zenoh.open(client_conf(ep)) as tx, zenoh.open(client_conf(ep)) as rx:
            got = []
            rx.declare_subscriber(f"slearn/{NS}/**", lambda x: got.append((str(x.key_expr), len(x.payload.to_bytes()))))
            asked = []
            rx.declare_queryable(k(keys.ENGINE_INGEST, "main"),
                                 lambda q: (asked.append(len(q.payload.to_bytes())), q.reply(q.key_expr, b"ok")))
            until_received(lambda m: tx.put(k(keys.WORLD_STATE, "w0"), m), _Sizes(got), b"up")
            for topic, limit in ((keys.WORLD_STATE, S.Limit.STATE), (keys.WORLD_COMMAND, S.Limit.COMMAND),
                                 (keys.WORLD_RESET, S.Limit.RESET), (keys.PLANNER_GOALS, S.Limit.GOALS),
                                 (keys.ENGINE_CHANGES, S.Limit.CHANGES)):
                key = k(topic, "main" if topic == keys.ENGINE_CHANGES else ("p0" if "planner" in topic else "w0"))
                kind = topic.split("/")[-1]
                tx.put(key, os.urandom(limit + 1), congestion_control=BLOCK)
                tx.put(key, os.urandom(limit), congestion_control=BLOCK)
                wait_for(lambda: (key, limit) in got, 20, what=f"a {kind} of exactly {limit} bytes")
                assert (key, limit + 1) not in got, f"a {kind} over {limit} bytes passed the router"
            limit = S.Limit.EPISODE
            assert [r for r in tx.get(k(keys.ENGINE_INGEST, "main"), payload=os.urandom(limit + 1), timeout=1) if r.ok] == []
            assert [r.ok.payload.to_bytes() for r in tx.get(k(keys.ENGINE_INGEST, "main"), payload=os.urandom(limit), timeout=10)
                    if r.ok] == [b"ok"]
            assert asked == [limit]


class _Sizes:
    def __init__(self, got):
        self.got = got

    def __contains__(self, item):
        return any(n == len(item) for _, n in self.got)
