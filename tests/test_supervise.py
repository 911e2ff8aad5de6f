"""`slearn up` supervises what it started: crashes are restarted and counted, a service that
keeps failing stops the run with the reason, and a run folder is continued only when asked.

Each test runs the real `slearn up` (planar worlds, a router on a free loopback port) and
kills its services as a crash would, with SIGKILL; the services are found as the children
of that `slearn up` process. Every wait is bounded.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from slearn.services.client.client import ProtocolClient
from slearn.services.common.cluster import free_port, wait_until
from slearn.services.common.zenoh_config import zenoh_config
from slearn.services.engine.engine import Engine, EngineConfig
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.metrics import read_jsonl
from test_engine import WORLD, episode

NS = "sup"


def argv_of(pid: int) -> bytes | None:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None


class Up:
    """One `slearn up` process, its run folder and a client session to its router."""

    def __init__(self, out: Path, *flags: str):
        self.out, self.port = out, free_port()
        self.stdout, self.stderr = out.parent / f"{out.name}.stdout", out.parent / f"{out.name}.stderr"
        with open(self.stdout, "w") as o, open(self.stderr, "w") as e:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "slearn.services.cli", "up", "--world", "planar", "--workers", "1",
                 "--port", str(self.port), "--namespace", NS, "--out", str(out), "--restart-backoff", "0.2", *flags],
                stdout=o, stderr=e, stdin=subprocess.DEVNULL)
        self._session = None

    def client(self) -> ProtocolClient:
        if self._session is None:
            self._session = zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{self.port}"]))
        return ProtocolClient(self._session, NS, timeout=3.0)

    def service(self, command: str) -> int | None:
        """The pid of this run's ``slearn <command> ...`` process (engine, world ...), if it runs."""
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit():
                continue
            try:
                stat = Path(entry.path, "stat").read_text()
                argv = Path(entry.path, "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == self.proc.pid and argv[2:4] == [b"slearn.services.cli", command.encode()]:
                return int(entry.name)
        return None

    def wait_for(self, predicate, what: str, timeout: float = 120.0):
        def holds():
            assert self.proc.poll() is None, f"slearn up exited:\n{self.output()}"
            try:
                return predicate()
            except RuntimeError:  # no answer yet
                return None

        return wait_until(holds, timeout, what, every=0.2)

    def rows(self) -> list[dict]:
        path = self.out / "metrics.jsonl"
        return read_jsonl(path) if path.exists() else []

    def moves(self) -> int:
        rows = self.rows()
        return rows[-1]["moves"] if rows else 0

    def crash(self, command: str) -> None:
        """SIGKILL a service, then wait until slearn up has started it again (another pid)."""
        pid = self.wait_for(lambda: self.service(command), command)
        os.kill(pid, signal.SIGKILL)
        self.wait_for(lambda: (self.service(command) or pid) != pid, f"{command} to be started again")

    def finish(self, timeout: float = 120.0) -> int:
        """Stop as a user does (SIGTERM), or wait for the run to end; its exit code."""
        if self._session is not None:
            self._session.close()
            self._session = None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout)

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def output(self) -> str:
        return self.stdout.read_text() + self.stderr.read_text()

    def close(self) -> None:
        """Stop the run if it still goes (SIGTERM, else SIGKILL), and any service it left."""
        if self._session is not None:
            self._session.close()
            self._session = None
        if self.proc.poll() is None:
            # Collected before the parent goes: an orphan is no child of it any more.
            left = {pid: argv_of(pid) for pid in
                    filter(None, (self.service(c) for c in ("world", "planner", "engine", "router")))}
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            for pid, argv in left.items():
                if argv and argv_of(pid) == argv:  # still that service, not a new process on its pid
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)


@pytest.fixture
def up(tmp_path):
    runs: list[Up] = []

    def start(*flags: str, out: Path | None = None) -> Up:
        runs.append(Up(out or tmp_path / "run", *flags))
        return runs[-1]

    yield start
    for run in runs:
        run.close()


def ingest_own(client: ProtocolClient, n: int) -> list[str]:
    """Episodes of the test's own, acknowledged by the Engine: their ids."""
    eps = [episode(200 + i) for i in range(n)]
    ack = client.get(keys.key(NS, keys.ENGINE_INGEST, keys.DEFAULT_ENGINE), {"t": "batch", "episodes": eps}, S.Limit.ACK)
    assert sorted(ack["ids"]) == sorted(e["id"] for e in eps), ack
    return ack["ids"]


def test_the_engine_killed_under_slearn_up_comes_back_with_every_acknowledged_episode(up):
    run = up("--minutes", "10")
    run.wait_for(run.rows, "the first metrics row")  # every service is up
    run.wait_for(lambda: run.client().engine_stats()["library"]["episodes"] >= 5, "the planner's first episodes")
    ours = ingest_own(run.client(), 4)
    before = run.client().engine_stats()["library"]  # answered after the acknowledged episodes were journaled
    run.crash("engine")
    run.wait_for(lambda: run.client().engine_stats(), "the engine to answer again")
    moves = run.moves()
    run.wait_for(lambda: run.moves() > moves + 200, "moves after the restart")
    assert run.finish() == 0, run.output()

    summary = run.summary()
    assert summary["restarts"] == {"router": 0, "engine": 1, "p0": 0, "w0": 0}
    assert summary["stopped_by"] == "user" and summary["failure"] is None
    assert [(e["service"], e["how"]) for e in summary["restart_events"]] == [("engine", "signal SIGKILL")]
    assert (run.out / "progress.png").stat().st_size > 1000
    out = run.output()
    assert "engine exited (signal SIGKILL) without being asked to: restart attempt 1" in out
    assert re.search(r"restarts 1$", out, re.M), "the progress line counts the restart"
    # Offline, with the Engine's own recovery: every episode acknowledged before the kill is there.
    engine = Engine(WORLD, EngineConfig(data_dir=str(run.out / "engine")))
    try:
        assert engine.library.counters.episodes >= before["episodes"]
        assert engine.library.version >= before["version"]
        replies, _ = engine.ingest_batch([S.pack({"t": "batch", "episodes": [episode(200 + i) for i in range(4)]})])
        assert S.unpack(replies[0], S.Limit.ACK)["duplicates"] == ours, "the library holds our episodes already"
    finally:
        engine.close()


def test_a_world_a_planner_and_the_router_killed_are_restarted_and_counted(up):
    run = up("--minutes", "10")
    run.wait_for(lambda: run.moves() > 100, "the first moves")
    client = run.client()
    driving = lambda: client.planner_stats("p0")["worlds"].get("w0", {}).get("alive")  # noqa: E731
    back = {"world": lambda: client.world_info("w0") and driving(), "planner": driving,
            "router": lambda: client.world_info("w0") and driving()}
    for command in ("world", "planner", "router"):
        run.crash(command)
        # Serving again before the next kill: a service that starts while the router is down
        # exits at once and is restarted once more (it would count twice), and a planner
        # whose question to a new World was lost with the router waits for that World to
        # come again.
        run.wait_for(back[command], f"{command} to serve again")
    moves = run.moves()
    run.wait_for(lambda: run.moves() > moves + 200, "moves after the restarts")  # all of them talk again
    assert run.finish() == 0, run.output()
    summary = run.summary()
    assert summary["restarts"] == {"router": 1, "engine": 0, "p0": 1, "w0": 1}
    assert {e["service"]: e["how"] for e in summary["restart_events"]} == dict.fromkeys(
        ["w0", "p0", "router"], "signal SIGKILL")
    rows = run.rows()
    assert all(a["moves"] <= b["moves"] for a, b in zip(rows, rows[1:])), "a restarted planner's moves add on"


def test_an_engine_whose_data_folder_became_unusable_stops_the_run_with_the_reason(up):
    run = up("--minutes", "10", "--max-restarts", "2")
    run.wait_for(lambda: run.moves() > 100, "the first moves")
    data = run.out / "engine"
    data.rename(run.out / "engine-moved")
    data.write_text("not a folder")
    os.kill(run.service("engine"), signal.SIGKILL)
    assert run.proc.wait(120) == 1, run.output()
    summary = run.summary()
    assert summary["stopped_by"] == "failure" and summary["restarts"]["engine"] == 2
    assert summary["failure"].startswith("engine keeps failing: it exited (exit code 1) after 2 restarts")
    assert [e["attempt"] for e in summary["restart_events"]] == [1, 2, 3]
    assert summary["moves"] > 100 and (run.out / "progress.png").stat().st_size > 1000
    assert "slearn up stopped the run: engine keeps failing" in run.output()


def test_a_service_that_cannot_start_stops_the_run_at_once_with_the_reason(up, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "engine").write_text("not a folder")
    run = up("--moves", "100", out=out)
    assert run.proc.wait(120) == 1, run.output()
    summary = run.summary()
    assert summary["stopped_by"] == "failure" and summary["moves"] == 0
    assert summary["failure"].startswith("a service did not start: engine exited with 1")
    assert "Traceback" not in run.stderr.read_text(), "slearn up itself ends without a traceback"


def test_a_second_run_in_the_same_folder_is_refused_unless_resumed(up):
    first = up("--moves", "300")
    assert first.proc.wait(180) == 0, first.output()
    s1, rows1 = first.summary(), first.rows()
    metrics = (first.out / "metrics.jsonl").read_bytes()

    again = up("--moves", "300")
    assert again.proc.wait(60) == 2
    assert "holds a run already" in again.output() and "--resume" in again.output()
    assert (first.out / "metrics.jsonl").read_bytes() == metrics and first.summary() == s1, "nothing touched"

    resumed = up("--moves", "300", "--resume")
    assert resumed.proc.wait(180) == 0, resumed.output()
    s2, rows = resumed.summary(), resumed.rows()
    assert s2["resumed"] and s2["sessions"] == 2 and s2["moves_before"] == rows1[-1]["moves"]
    assert s2["moves"] >= s2["moves_before"] + 300
    assert rows[: len(rows1)] == rows1 and len(rows) > len(rows1)  # appended, moves going on
    assert all(a["moves"] <= b["moves"] and a["seconds"] <= b["seconds"] for a, b in zip(rows, rows[1:]))
    # The Engine came back on its library: the second start found the sequences of the first run.
    starts = [int(n) for n in re.findall(r"engine main up: (\d+) sequences", (first.out / "logs" / "engine.log").read_text())]
    assert len(starts) == 2 and starts[0] == 0 and starts[1] > 0


def test_slearn_up_killed_leaves_no_service_behind(up):
    run = up("--minutes", "10")
    run.wait_for(lambda: run.moves() > 100, "the first moves")
    services = {c: run.service(c) for c in ("world", "planner", "engine", "router")}
    assert all(services.values()), services
    argv = {pid: argv_of(pid) for pid in services.values()}
    run.proc.kill()  # as an OOM killer or kill -9 would: slearn up stops nothing itself
    run.proc.wait(10)

    def alive(pid: int) -> bool:
        if argv_of(pid) != argv[pid]:  # gone, or its pid reused by another process
            return False
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            return False
        return state != "Z"  # a zombie has exited; only its parent's wait is missing

    wait_until(lambda: not any(alive(p) for p in services.values()), 60.0,
               "every service to stop after its starter died", every=0.2)
