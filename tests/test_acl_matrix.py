"""Every cell of the access matrix that opens docs/security.md, tried on a real router.

The matrix comes from the generated ACL alone (deploy/zenoh/acl/acl_matrix.py); here the
committed router-mtls-acl.json5 runs as a router process on loopback, and one session per
identity (its own certificate) tries every operation on every key of the matrix. A
privileged observer, a session with the router-link certificate (which may do anything),
stands on the other side of each cell: it subscribes to and answers on every key, so a put
or a query that the router lets through reaches it; it puts and asks on every key, so a
subscription or a queryable that the router accepted hears it. Denied cells are judged
after a marker that the identity may send: the router handles one link's messages in
order, so once the marker arrived, whatever went before it would have arrived too. Queries
are the exception: on a loaded machine a query to a key that several queryables answer
(the engine and the observer) reached the observer after a later marker, so the query cells
also wait until no query has reached the observer for ``QUIET`` seconds.

A real engine runs behind the router for the puts, queries and queryables; every query
on `engine/main/ingest` carries a valid episode, and at the end its library holds exactly
the episodes of the identities allowed to send them. The tokens are tried before the
engine starts, whose own token would hide a forged one on `engine/main/alive`.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import queue
import threading
import time

import pytest
import zenoh

from _zenoh_harness import ZENOH, client_conf, config_file, free_port, service, wait_for
from test_security import planar_episode
from slearn.shared import keys
from slearn.shared import schemas as S


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ZENOH / "acl" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


make_acl = _load("make_acl")
M = make_acl.acl_matrix
SECTION = make_acl.access_control()
KEYS = M.matrix_keys()
EXPECTED = M.matrix(SECTION)
INGEST = keys.key(keys.DEFAULT_NAMESPACE, keys.ENGINE_INGEST, keys.DEFAULT_ENGINE)
QUIET = 1.0  # an identity that may receive nothing at all: how long nothing must arrive
T = "transport/link/tls/"
# Several queryables answer on one key (the observer, the engine, the identity): ask every one
# of them (zenoh's default target, BEST_MATCHING, may pick the engine alone) and keep every
# reply (not zenoh's default of the latest one per key).
ALL = {"consolidation": zenoh.ConsolidationMode.NONE, "target": zenoh.QueryTarget.ALL}


def test_every_identity_that_may_put_is_told_of_the_subscribers():
    """A Publisher sends only to subscribers it knows of: the ACL passes those on with every put."""
    for (who, key), ops in EXPECTED.items():
        if "put" in ops:
            assert M.publishers_are_told(SECTION, who, key), (who, key)


def test_the_documented_matrix_is_the_generated_one():
    doc = make_acl.SECURITY_DOC.read_text()
    assert M.with_matrix(doc, SECTION) == doc, "docs/security.md's matrix is stale: run make_acl.py write"
    assert M.markdown(SECTION) in doc
    # Each operation is judged by the messages it needs: if one is missing, it is denied.
    assert EXPECTED[("world-w0", keys.key("default", keys.WORLD_STATE, "w0"))] == ("put",)
    assert EXPECTED[("operator", keys.key("default", keys.PLANNER_GOALS, "p0"))] == ("put",)
    assert all(not ops for (who, key), ops in EXPECTED.items() if who == "client" and set(ops) - {"get", "subscribe"})


# -- the router, the engine and the sessions ------------------------------------------------


def start(log, *args: str, ready: str):
    """A `slearn` service process (the only place this file starts one)."""
    return service(log, *args, ready=ready)


class Net:
    """One router, an observer with every right, one session per identity of the matrix."""

    def __init__(self, tmp):
        self.tmp = tmp
        self.certs = make_acl.provision.write_certificates(tmp / "tls", make_acl.identities(), ("localhost", "127.0.0.1"),
                                                           days=2)
        self.ep = f"tls/127.0.0.1:{free_port()}"
        listen = {T + "listen_certificate": self.certs / "router.pem", T + "listen_private_key": self.certs / "router-key.pem"}
        conf = config_file(ZENOH / "acl" / "router-mtls-acl.json5", tmp / "router.json",
                           **{k: str(v) for k, v in (self.paths("router-link") | listen).items()})
        self.procs = [start(tmp / "router.log", "router", "--config", str(conf), "--listen", self.ep,
                            ready=r"router \S+ listening")]
        self.sessions: dict[str, zenoh.Session] = {}
        self.heard: list[tuple[str, bytes]] = []  # what the observer's subscribers got
        self.asked: list[tuple[str, bytes]] = []  # what the observer's queryables were asked
        self.queries: queue.Queue = queue.Queue()
        self.marks = itertools.count()
        try:
            self.observer = zenoh.open(self.conf("router-link"))
            for who in M.COLUMNS:
                self.sessions[who] = zenoh.open(self.conf(who))
            self.observed = [self.observer.declare_subscriber(key, lambda s: self.heard.append(
                (str(s.key_expr), s.payload.to_bytes()))) for key in KEYS]
            self.observed += [self.observer.declare_queryable(key, self.queries.put) for key in KEYS]
            threading.Thread(target=self._serve, args=(self.queries, self.asked, b"observer"), daemon=True).start()
            # The observer declared in order on its one link: once the router routes a query
            # to its last queryable, it knows all of them.
            last, ask = KEYS[-1], self.sessions["router-link"]
            wait_for(lambda: any(r.ok and r.ok.payload.to_bytes() == b"observer:" + last.encode()
                                 for r in ask.get(last, timeout=2, **ALL)), what="the observer's declarations")
        except BaseException:
            self.close()
            raise

    def paths(self, who: str) -> dict:
        return {T + "root_ca_certificate": self.certs / "ca.pem", T + "connect_certificate": self.certs / f"{who}.pem",
                T + "connect_private_key": self.certs / f"{who}-key.pem"}

    def conf(self, who: str) -> zenoh.Config:
        return client_conf(self.ep, ZENOH / "tls" / "client-mtls.json5", **{k: str(v) for k, v in self.paths(who).items()})

    @staticmethod
    def _serve(queries: queue.Queue, log: list, name: bytes) -> None:
        """Answer queries off the callbacks' thread: a reply is a zenoh call."""
        while (q := queries.get()) is not None:
            log.append((str(q.key_expr), q.payload.to_bytes() if q.payload else b""))
            q.reply(q.key_expr, name + b":" + str(q.key_expr).encode())
            q.drop()

    def start_engine(self) -> None:
        cfg = config_file(ZENOH / "tls" / "client-mtls.json5", self.tmp / "engine.json",
                          **{k: str(v) for k, v in self.paths("engine-main").items()}, **{"connect/endpoints": [self.ep]})
        self.procs.append(start(self.tmp / "engine.log", "engine", "--config", str(cfg), "--world", "planar", "--memory",
                                ready="engine main up"))

    def sync(self, who: str) -> None:
        """Return once the router has passed on everything ``who`` sent before (see the docstring)."""
        mark = f"mark:{who}:{next(self.marks)}".encode()
        s = self.sessions[who]
        puts = [key for key in KEYS if "put" in EXPECTED[(who, key)]]
        if puts:
            s.put(puts[0], mark)
            wait_for(lambda: any(p == mark for _, p in self.heard), what=f"{who}'s marker")
        else:
            gets = [key for key in KEYS if "get" in EXPECTED[(who, key)]]
            list(s.get(gets[0], payload=mark, timeout=10, **ALL))
            wait_for(lambda: any(p == mark for _, p in self.asked), what=f"{who}'s marker")

    def library(self) -> tuple[int, int]:
        stats_key = keys.key(keys.DEFAULT_NAMESPACE, keys.ENGINE_STATS, keys.DEFAULT_ENGINE)
        (reply,) = [r for r in self.sessions["client"].get(stats_key, payload=S.pack({"t": "stats"}), timeout=10, **ALL)
                    if r.ok and not r.ok.payload.to_bytes().startswith(b"observer:")]
        lib = S.unpack(reply.ok.payload.to_bytes(), S.Limit.STATS)["library"]
        return lib["version"], lib["episodes"]

    def close(self) -> None:
        self.queries.put(None)
        for s in [*self.sessions.values(), getattr(self, "observer", None)]:
            if s is not None:
                s.close()
        for p in reversed(self.procs):
            p.stop()


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    n = Net(tmp_path_factory.mktemp("matrix"))
    yield n
    n.close()


# -- one operation for one identity on every key --------------------------------------------


def tokens(net: Net, who: str) -> set[str]:
    held = [net.sessions[who].liveliness().declare_token(key) for key in KEYS]
    net.sync(who)
    alive = {str(r.ok.key_expr) for r in net.observer.liveliness().get("slearn/default/**", timeout=10) if r.ok}
    for t in held:
        t.undeclare()
    net.sync(who)
    wait_for(lambda: not [r for r in net.observer.liveliness().get("slearn/default/**", timeout=10) if r.ok],
             what=f"{who}'s tokens to go")
    return alive & set(KEYS)


def puts(net: Net, who: str) -> set[str]:
    s = net.sessions[who]
    for key in KEYS:  # both ways a service publishes
        s.put(key, f"put:{who}".encode())
        pub = s.declare_publisher(key)
        pub.put(f"pub:{who}".encode())
        pub.undeclare()
    net.sync(who)
    return {key for key, p in net.heard if p in (f"put:{who}".encode(), f"pub:{who}".encode())}


def gets(net: Net, who: str, episode: bytes) -> set[str]:
    s = net.sessions[who]
    payload = {key: episode if key == INGEST else f"get:{who}".encode() for key in KEYS}
    pending = {key: s.get(key, payload=payload[key], timeout=10, **ALL) for key in KEYS}
    net.sync(who)
    settled(net.asked)
    reached = {key for key, p in net.asked if key in payload and p == payload[key]}
    # Only a query that reached the observer can be answered; wait for those answers only.
    return {key for key in reached
            if any(r.ok and r.ok.payload.to_bytes() == b"observer:" + key.encode() for r in pending[key])}


def settled(log: list, quiet: float = QUIET) -> None:
    """Return once ``log`` has not grown for ``quiet`` seconds."""
    n, since = len(log), time.monotonic()
    while time.monotonic() - since < quiet:
        time.sleep(0.05)
        if len(log) != n:
            n, since = len(log), time.monotonic()


def subscribes(net: Net, who: str) -> set[str]:
    got: list[tuple[str, bytes]] = []
    s = net.sessions[who]
    subs = [s.declare_subscriber(key, lambda x: got.append((str(x.key_expr), x.payload.to_bytes()))) for key in KEYS]
    net.sync(who)
    for key in KEYS:
        net.observer.put(key, f"sub:{who}".encode())
    can = [key for key in KEYS if "subscribe" in EXPECTED[(who, key)]]
    if can:  # after the observer's last put on a key it may hear, it would have heard the rest
        mark = f"mark:{who}:{next(net.marks)}".encode()
        net.observer.put(can[-1], mark)
        wait_for(lambda: (can[-1], mark) in got, what=f"the marker to {who}")
    else:
        time.sleep(QUIET)
    for sub in subs:
        sub.undeclare()
    return {key for key, p in got if p == f"sub:{who}".encode()}


def answers(net: Net, who: str) -> set[str]:
    s, asked, mine = net.sessions[who], [], queue.Queue()
    threading.Thread(target=Net._serve, args=(mine, asked, who.encode()), daemon=True).start()
    qs = [s.declare_queryable(key, mine.put) for key in KEYS]
    net.sync(who)
    try:
        pending = {key: net.observer.get(key, payload=b"ask", timeout=10, **ALL) for key in KEYS}
        return {key for key, replies in pending.items()
                if any(r.ok and r.ok.payload.to_bytes() == f"{who}:{key}".encode() for r in replies)}
    finally:
        for q in qs:
            q.undeclare()
        mine.put(None)


# -- the test -----------------------------------------------------------------------------


def test_every_cell_of_the_matrix_on_a_real_router(net):
    observed: dict[tuple[str, str], set[str]] = {(who, key): set() for who in M.COLUMNS for key in KEYS}

    def record(op: str, who: str, allowed: set[str]) -> None:
        for key in allowed:
            observed[(who, key)].add(op)

    for who in M.COLUMNS:
        record("token", who, tokens(net, who))
    net.start_engine()
    v0, episodes0 = net.library()
    for i, who in enumerate(M.COLUMNS):
        record("put", who, puts(net, who))
        record("get", who, gets(net, who, planar_episode(f"matrix:{who}", seed=100 + i)))
        record("subscribe", who, subscribes(net, who))
        record("answer", who, answers(net, who))
    wrong = {cell: {"expected": list(EXPECTED[cell]), "observed": sorted(observed[cell], key=list(M.OPS).index)}
             for cell in observed if set(EXPECTED[cell]) != observed[cell]}
    assert not wrong, "the router disagrees with the matrix:\n" + json.dumps({f"{w} {k}": v for (w, k), v in wrong.items()},
                                                                                 indent=1)
    # Every operation was seen allowed somewhere and denied somewhere: the test can tell.
    for op in M.OPS:
        assert any(op in ops for ops in observed.values()) and not all(op in ops for ops in observed.values()), op
    # The engine's library took the episodes of exactly the identities allowed to send one.
    senders = [who for who in M.COLUMNS if "get" in EXPECTED[(who, INGEST)]]
    assert "planner-p0" in senders and not {"world-w0", "client", "operator", "engine-main"} & set(senders)
    wait_for(lambda: net.library() == (v0 + len(senders), episodes0 + len(senders)), 20, 0.2,
             f"the library to hold the episodes of {senders} and nothing else")
    assert net.library() == (v0 + len(senders), episodes0 + len(senders))
