"""`slearn bench faults`: the real services as processes, one fault at a time; nothing acknowledged is lost.

One cluster (router, Engine, Planner p0, planar World w0, as processes on loopback) takes
eleven faults in turn: engine-kill, engine-stop, router-stop, world-stop, planner-kill,
disk-full, torn-tail, journal-corruption, snapshot-corruption, engine-regression and
twin-engine. Episodes go in through the Planner's own EpisodeSender in this process, which
records the id and content of every episode the Engine acknowledged, in the order it did;
the Planner and World add real traffic where the fault is about them. After each fault:

- ``lost``: acknowledged episodes missing from the library that the data folder recovers
  to OFFLINE (a copy loaded by the Engine's own recovery after the Engine stopped), less
  those the Engine itself reported lost (``reported_lost``) or that a restore of an older
  copy took away by nature (``lost_by_restore``);
- ``corrupted``: sequences (states and weights) of that offline library that differ from
  the library the Engine served just before it stopped, plus, where this sender was the
  only writer and nothing was reported lost, sequences that differ from an in-memory
  Engine recovered from the folder as it was before the fault and fed the acknowledged
  episodes in order (the sender keeps one batch in flight, so that order is the Engine's);
- ``crashed``: services that exited without the scenario stopping them;
- ``recovered``: ingest is acknowledged again, the Planner drives the World again, and
  its replica is synced at the Engine's version.

The whole run takes about 6 to 7 minutes on a loaded 2-core machine (the stops alone take
47 s; each fault also stops and starts the engine and the World); ``--only`` runs some.
The disk-full fault mounts a tmpfs (root only; skipped otherwise).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from slearn.services.common.cluster import Cluster
from slearn.services.engine.engine import Engine, EngineConfig
from slearn.services.planner.sender import EpisodeSender
from slearn.services.world import describe_world
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.channels import ChannelLayout

WORLD = describe_world("planar")
LAYOUT = ChannelLayout.from_list(WORLD["layout"])
STOPS = {"engine-stop": 20.0, "router-stop": 20.0, "world-stop": 7.0}
"""How long each SIGSTOP lasts (seconds); tests pass shorter ones, still past Zenoh's 10 s lease."""


def planar_episode(i: int, moves: int = 2, goal: bool = True, prefix: str = "t") -> dict:
    """A valid encoded planar episode; a different ``i`` gives a different trail (a new sequence)."""
    goal_ch = LAYOUT.offset("goal")
    states = [LAYOUT.sparse([3 + k, 40 + i % 300, 450 + k]) for k in range(moves)]
    states.append(LAYOUT.sparse([4, 41 + i % 300, 460] + ([goal_ch] if goal else [])))
    return {"t": "episode", "id": f"{prefix}:{i}:{moves}", "worker": "w0", "progress": 0.0, "goal": goal,
            "states": S.encode_states(LAYOUT, states), "commands": bytes([4, 4, 0] * moves), "plans": []}


def recover_copy(data_dir, copy) -> Engine:
    """The Engine a copy of ``data_dir`` recovers to, by the Engine's own recovery (the copy is its own)."""
    copy = Path(copy)
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(data_dir, copy, ignore=shutil.ignore_patterns("lock"))
    engine = Engine(WORLD, EngineConfig(data_dir=str(copy), snapshot_every=10**9))
    engine.close(save=False)
    return engine


def sequences(adds: list[dict]) -> dict:
    """Encoded sequences (a snapshot's ``sequences``) by id, in their wire form, to compare."""
    return {a["id"]: S.pack(a) for a in (S.unpack(S.pack(x), S.Limit.SNAPSHOT) for x in adds)}


def differing(a: list[dict], b: list[dict]) -> int:
    sa, sb = sequences(a), sequences(b)
    return sum(sa.get(k) != sb.get(k) for k in set(sa) | set(sb))


class RecordingSender(EpisodeSender):
    """The Planner's EpisodeSender, keeping the id and content of each acknowledged episode in order."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.acked: list[tuple[str, dict]] = []

    def _send(self, batch):
        done = super()._send(batch)
        if done:
            self.acked.extend((i, ep) for i, ep in batch if i in done)
        return done


class FaultSuite:
    """The cluster the faults hit, and the checks of the promises of docs/design.md ("Promises under faults")."""

    def __init__(self, root, stops: dict | None = None, log=print):
        self.root = Path(root)
        self.stops = {**STOPS, **(stops or {})}
        self.log = log
        self.data = self.root / "engine"
        self.cluster = Cluster(self.root, namespace="faults", world="planar")
        self.sent = 0
        self.excused: set[str] = set()  # acked ids the engine reported lost, or a restore took away
        self.sender: RecordingSender | None = None
        self.cluster.router()
        self.start_engine()
        self.cluster.planner("p0", "w0", seed=1)
        self.cluster.world("w0", seed=2)
        self.sender = RecordingSender(self.cluster.session, keys.key("faults", keys.ENGINE_INGEST, "main"), timeout=2.0)
        self.sender.start()

    # -- the services --------------------------------------------------------------------

    @property
    def client(self):
        return self.cluster.client(3.0)

    def start_engine(self, data: Path | None = None, name: str = "engine", wait: bool = True):
        settings = self.root / "engine.toml"
        settings.write_text("[engine]\nstorage_retry_s = 0.5\nsnapshot_every = 200\n")
        self.data = data or self.data
        proc = self.cluster.engine(name, "--settings", str(settings), data=self.data, wait=False)
        if wait:
            self.cluster.wait(lambda: self.client.engine_stats(), 60, "the engine")
        return proc

    def stop_engine(self, kill: bool = False) -> None:
        (self.cluster.kill if kill else self.cluster.stop)("engine")

    def pause(self, name: str, seconds: float) -> None:
        pid = self.cluster.procs[name].pid
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(seconds)
        finally:
            os.kill(pid, signal.SIGCONT)

    # -- traffic -------------------------------------------------------------------------

    def send(self, n: int, moves: int = 2) -> None:
        for _ in range(n):
            ep = planar_episode(self.sent, moves=moves, prefix="f")
            self.sent += 1
            self.sender.submit(ep["id"], ep)

    def settled(self, timeout: float = 90.0) -> None:
        self.cluster.wait(lambda: self.sender.pending() == 0, timeout, "every episode acknowledged")

    def world_moves(self) -> int:
        return self.client.world_info("w0")["counts"]["moves"]

    def synced(self):
        e, p = self.client.engine_stats()["library"], self.client.planner_stats("p0")
        return p["synced"] and p["version"] == e["version"] and p["library"] == e["sequences"] and p

    def recovered(self, timeout: float = 90.0) -> bool:
        """Ingest acknowledged again, the World driven again, the replica synced at the engine's version."""
        try:
            n = len(self.sender.acked)
            self.send(5)
            self.settled(timeout)
            moves = self.world_moves()
            self.cluster.wait(lambda: self.world_moves() > moves + 20, timeout, "the world driven again")
            self.cluster.wait(self.synced, timeout, "the replica synced")
            return len(self.sender.acked) >= n + 5
        except TimeoutError as e:
            self.log(f"not recovered: {e}")
            return False

    # -- the checks ----------------------------------------------------------------------

    def before(self) -> tuple[int, Path]:
        """Where the acknowledged list stands and a copy of the folder (the replay's start)."""
        self.settled()
        copy = self.root / f"before-{time.monotonic_ns()}"
        recover_copy(self.data, copy)
        return len(self.sender.acked), copy

    def quiet(self) -> None:
        """Stop the World and let the Planner drain: this process's sender is the only writer."""
        self.cluster.stop("w0")
        self.cluster.wait(lambda: self.client.planner_stats("p0")["pending_episodes"] == 0, 60, "the planner drained")

    def replayed(self, start: tuple[int, Path]) -> int:
        """Sequences the engine serves that differ from the folder before the fault plus the acked episodes in order."""
        self.settled()
        served = self.client.snapshot()["sequences"]
        replay = recover_copy(start[1], self.root / "replay")
        replay.ingest_batch([S.pack({"t": "batch", "episodes": [ep]}) for _, ep in self.sender.acked[start[0]:]])
        return differing(served, replay.sequences())

    def verify(self, name: str, start: tuple[int, Path], t0: float, recovered: bool, corrupted: int = 0,
               reported: set | None = None, lost_by_restore: set | None = None, extra: dict | None = None) -> dict:
        """Stop the engine with the World paused, check its folder offline, start everything again."""
        first, before = start
        crashed = [p.name for p in self.cluster.procs.values() if p.crashed()]
        acked = self.sender.acked[first:]
        self.settled()
        self.quiet()  # the library the engine served is then the one it saves
        served = self.client.snapshot()["sequences"]
        self.stop_engine()
        back = recover_copy(self.data, self.root / "offline")
        reported = (reported or set()) | set(back.storage.status["lost_episode_ids"])
        gone = lost_by_restore or set()
        missing = {i for i, _ in self.sender.acked if i not in back.seen}  # every fault so far: none may undo one
        self.excused |= reported | gone
        corrupted += differing(served, back.sequences())
        shutil.rmtree(before, ignore_errors=True)
        self.start_engine()
        self.cluster.world("w0", seed=2)
        result = {"name": name, "acknowledged": len(acked), "lost": len(missing - self.excused),
                  "corrupted": corrupted, "crashed": crashed, "recovered": recovered,
                  "seconds": round(time.monotonic() - t0, 1)}
        if reported:
            result["reported_lost"] = len(reported & missing)
        if gone:
            result["lost_by_restore"] = len(gone & missing)
        result.update(extra or {})
        self.log(json.dumps(result))
        return result

    def close(self) -> None:
        if self.sender is not None:
            self.sender.stop(drain_s=0)
        self.cluster.close()

    # -- the faults ----------------------------------------------------------------------

    def engine_kill(self) -> dict:
        self.quiet()
        start, t0 = self.before(), time.monotonic()
        self.send(200, moves=6)
        self.cluster.wait(lambda: len(self.sender.acked) > start[0] + 20, 60, "ingest under way")
        self.stop_engine(kill=True)  # mid-ingest: the sender has episodes in flight
        self.start_engine()
        corrupted = self.replayed(start)
        self.cluster.world("w0", seed=2)
        return self.verify("engine-kill", start, t0, self.recovered(), corrupted)

    def engine_stop(self) -> dict:
        start, t0 = self.before(), time.monotonic()
        self.send(20)
        self.pause_during("engine", lambda: self.send(40))
        return self.verify("engine-stop", start, t0, self.recovered())

    def pause_during(self, name: str, work) -> None:
        pid = self.cluster.procs[name].pid
        os.kill(pid, signal.SIGSTOP)
        try:
            work()
            time.sleep(self.stops[f"{name}-stop"])
        finally:
            os.kill(pid, signal.SIGCONT)

    def router_stop(self) -> dict:
        start, t0 = self.before(), time.monotonic()
        self.send(20)
        self.pause_during("router", lambda: self.send(20))
        return self.verify("router-stop", start, t0, self.recovered())

    def world_stop(self) -> dict:
        start, t0 = self.before(), time.monotonic()
        self.send(20)
        self.pause("w0", self.stops["world-stop"])
        return self.verify("world-stop", start, t0, self.recovered())

    def planner_kill(self) -> dict:
        start, t0 = self.before(), time.monotonic()
        self.send(20)
        self.cluster.kill("p0")
        self.cluster.planner("p0", "w0", seed=1)
        return self.verify("planner-kill", start, t0, self.recovered())

    def disk_full(self) -> dict:
        start, t0 = self.before(), time.monotonic()
        tmp = self.root / "small"
        tmp.mkdir(exist_ok=True)
        try:
            subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(tmp)], check=True, capture_output=True)
        except (OSError, subprocess.CalledProcessError) as e:
            return {"name": "disk-full", "skipped": f"cannot mount a tmpfs (needs root): {e}"}
        home, old = tmp / "engine", self.data
        try:
            self.stop_engine()
            shutil.copytree(old, home, ignore=shutil.ignore_patterns("lock"))
            self.start_engine(home)
            self.send(20)
            self.settled()
            fill(tmp)
            self.send(100, moves=10)
            self.cluster.wait(lambda: not self.client.engine_stats()["storage"]["ok"], 60, "a storage error")
            refused = self.sender.counts.get("retry.storage", 0)
            (tmp / "filler").unlink()
            self.settled()
            ok = self.recovered()
            result = self.verify("disk-full", start, t0, ok, extra={"refused_while_full": refused})
            self.stop_engine()
            shutil.rmtree(old)
            shutil.copytree(home, old, ignore=shutil.ignore_patterns("lock"))
        finally:
            if self.cluster.procs["engine"].alive():
                self.stop_engine()
            self.data = old
            subprocess.run(["umount", "-l", str(tmp)], check=False)
            if not self.cluster.procs["engine"].alive():
                self.start_engine()
        return result

    def damage(self, name: str, hurt) -> dict:
        """Ingest, stop the engine (killed: no snapshot at exit), ``hurt(folder)``, start it again."""
        self.quiet()
        start, t0 = self.before(), time.monotonic()
        self.send(60, moves=3)
        self.settled()
        self.stop_engine(kill=name != "snapshot-corruption")
        hurt(self.data)
        self.start_engine()
        st = self.client.engine_stats()["storage"]
        reported = {i for i in st["lost_episode_ids"] if i != "unreadable"}
        extra = {"reported_records": st["lost_records"], "quarantined": len(st["quarantined"]),
                 "unfinished_tails": st.get("unfinished_tails", 0)}
        # A lost record changes what later changes apply to: the replay holds only without one.
        corrupted = 0 if st["lost_records"] else self.replayed(start)
        self.cluster.world("w0", seed=2)
        return self.verify(name, start, t0, self.recovered(), corrupted, reported=reported, extra=extra)

    def torn_tail(self) -> dict:
        def tear(data):
            segment = sorted(data.glob("journal-*.wal"))[-1]
            from slearn.services.engine.frames import frame

            record = frame({"n": 10**9, "t": "episode", "id": "torn:0", "changes": [], "version": 0})
            with open(segment, "ab") as f:  # a record the engine was killed while writing
                f.write(record[: len(record) * 2 // 3])
        return self.damage("torn-tail", tear)

    def journal_corruption(self) -> dict:
        def flip_record(data):
            segment = sorted(data.glob("journal-*.wal"))[-1]
            spans = record_spans(segment)
            # A record the newest snapshot does not cover: its loss is real (snapshots are named by LSN).
            covered = max((int(p.stem.split("-")[1]) for p in data.glob("snapshot-*.snap")), default=-1)
            changed = [s for s in spans if s[2].get("t") == "episode" and s[2]["changes"] and s[2]["n"] >= covered]
            a, b, _ = changed[len(changed) // 2]
            flip(segment, a + (b - a) * 3 // 4)
        return self.damage("journal-corruption", flip_record)

    def snapshot_corruption(self) -> dict:
        def flip_snapshot(data):
            newest = sorted(data.glob("snapshot-*.snap"))[-1]
            flip(newest, newest.stat().st_size // 2)
        return self.damage("snapshot-corruption", flip_snapshot)

    def engine_regression(self) -> dict:
        start, t0 = self.before(), time.monotonic()
        older = self.root / "older"
        self.stop_engine()
        shutil.rmtree(older, ignore_errors=True)
        shutil.copytree(self.data, older, ignore=shutil.ignore_patterns("lock"))
        self.start_engine()
        at_copy = len(self.sender.acked)
        self.send(40)
        self.settled()
        version = self.client.engine_stats()["library"]["version"]
        self.cluster.wait(lambda: (p := self.synced()) and p["version"] >= version, 60, "the replica ahead")
        resyncs = self.client.planner_stats("p0")["replica"].get("resyncs", 0)
        self.stop_engine(kill=True)
        shutil.rmtree(self.data)
        shutil.copytree(older, self.data)
        self.start_engine()
        gone = {i for i, _ in self.sender.acked[at_copy:]}
        ok = self.recovered()
        resynced = self.client.planner_stats("p0")["replica"].get("resyncs", 0) - resyncs
        return self.verify("engine-regression", start, t0, ok and resynced >= 1, lost_by_restore=gone,
                           extra={"replica_resyncs": resynced})

    def twin_engine(self) -> dict:
        start, t0 = self.before(), time.monotonic()
        twin = self.cluster.add("twin", "engine", ["engine", "--world", "planar", "--data", str(self.root / "twin"),
                                                   *self.cluster.service_flags()], wait=False)
        twin.stopping = True  # its exit is what is wanted
        self.send(20)
        code = twin.proc.wait(60)
        refused = code != 0 and "another engine with this id is already alive" in twin.log_text()
        one = self.client.alive("engine") == ["main"]
        return self.verify("twin-engine", start, t0, self.recovered() and refused and one,
                           extra={"twin_exit_code": code})


def record_spans(path: Path) -> list[tuple[int, int, dict]]:
    """(start, end, record) of every intact record of a journal segment, in order."""
    from slearn.services.engine.frames import record_at

    data, pos, out = path.read_bytes(), 0, []
    while (got := record_at(data, pos)) is not None:
        out.append((pos, got[1], got[0]))
        pos = got[1]
    return out


def flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def fill(directory: Path, name: str = "filler") -> None:
    """Write ``directory/name`` until the file system is full."""
    fd = os.open(directory / name, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        with contextlib.suppress(OSError):
            while os.write(fd, b"\0" * 4096):
                pass
    finally:
        os.close(fd)


SCENARIOS = {
    "engine-kill": FaultSuite.engine_kill, "engine-stop": FaultSuite.engine_stop,
    "router-stop": FaultSuite.router_stop, "world-stop": FaultSuite.world_stop,
    "planner-kill": FaultSuite.planner_kill, "disk-full": FaultSuite.disk_full,
    "torn-tail": FaultSuite.torn_tail, "journal-corruption": FaultSuite.journal_corruption,
    "snapshot-corruption": FaultSuite.snapshot_corruption, "engine-regression": FaultSuite.engine_regression,
    "twin-engine": FaultSuite.twin_engine,
}


def run(names, root, stops: dict | None = None, log=print) -> list[dict]:
    """Each named fault in turn on one cluster; a scenario that raises is reported as not recovered."""
    suite = FaultSuite(root, stops, log)
    out = []
    try:
        for name in names:
            t0 = time.monotonic()
            try:
                out.append(SCENARIOS[name](suite))
            except Exception as e:  # the report names the fault that broke the suite, and why
                out.append({"name": name, "recovered": False, "error": f"{type(e).__name__}: {e}"[:500],
                            "crashed": [p.name for p in suite.cluster.procs.values() if p.crashed()],
                            "seconds": round(time.monotonic() - t0, 1)})
                break
    finally:
        suite.close()
    return out


def add_arguments(p) -> None:
    p.add_argument("--only", help=f"comma-separated faults to run (default: all): {','.join(SCENARIOS)}")
    p.add_argument("--json", action="store_true", help="print one line of JSON instead of a table")
    p.add_argument("--keep", help="keep the cluster's folder (logs, data) here instead of a temporary one")


def main(args) -> int:
    names = list(SCENARIOS) if not args.only else [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        raise SystemExit(f"unknown fault(s) {unknown}; choose from {', '.join(SCENARIOS)}")
    with contextlib.ExitStack() as stack:
        root = args.keep or stack.enter_context(tempfile.TemporaryDirectory(prefix="slearn-faults-"))
        results = run(names, root, log=(lambda *_: None) if args.json else print)
    if args.json:
        print(json.dumps({"faults": results}))
    else:
        for r in results:
            print(f"{r['name']:20s} acknowledged {r.get('acknowledged', 0):4d}  lost {r.get('lost', '-')}  "
                  f"corrupted {r.get('corrupted', '-')}  crashed {r['crashed'] if 'crashed' in r else '-'}  "
                  f"recovered {r['recovered'] if 'recovered' in r else '-'}  {r.get('seconds', 0)} s")
    ok = all(r.get("skipped") or (r["lost"] == 0 and r["corrupted"] == 0 and not r["crashed"] and r["recovered"])
             for r in results if "error" not in r) and not any("error" in r for r in results)
    return 0 if ok else 1
