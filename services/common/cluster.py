"""A local cluster: the router, the Engine, Planners and Worlds as processes on one machine.

The one place that starts slearn services, waits for them and stops them: `slearn up`, the
pipeline benchmark, the pooling experiment and the tests all go through it. Each service
runs as ``python -m slearn.services.cli ...`` (a fresh interpreter, like multiprocessing's
spawn, so no Zenoh session is ever forked), in a session of its own (Ctrl-C reaches only
the parent, which stops them in order), its output appended to a log file.

Services start in dependency order, each one ready before the next tier starts, ready being
what the service itself offers (docs/protocol.md):

- the router: its port accepts connections;
- the Engine: it answers its stats query;
- a Planner: it answers its stats query, its library replica synced with the Engine;
- a World: it answers its info query.

They stop in the reverse order: the Worlds, the Planners (they drain their episode queue),
the Engine (it writes its snapshot), the router. A whole tier gets SIGINT, the services'
clean shutdown, at once; what still runs after its grace period gets SIGKILL. Every process
keeps its name, command line and log, so it can be started again just as it was.

A :class:`Supervisor` keeps them running: a service that exits without being asked to is
started again after a backoff (``RestartPolicy``: 1 s doubling to 30 s; more than 5 restarts
of one service within 300 s and it gives up, the run stops with the reason).
"""

from __future__ import annotations

import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from slearn.services.common.lifecycle import PARENT_ENV
from slearn.shared import keys

log = logging.getLogger("slearn.cluster")

TIERS = ("router", "engine", "planner", "world")
GRACE = {"engine": 20.0}  # the Engine writes its whole library to disk before it exits
DEFAULT_GRACE = 10.0
READY_QUERY_S = 2.0  # a service that is up answers in milliseconds


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def wait_until(predicate, timeout: float, what: str, every: float = 0.05):
    """Poll ``predicate`` until it is true; its value, or TimeoutError naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(every)


def answered(query):
    """``query()``, or None while the service gives no answer yet (ProtocolClient's RuntimeError)."""
    try:
        return query()
    except ServiceDied:
        raise
    except RuntimeError:
        return None


# -- readiness: what a service offers to show it is up --------------------------------------


def listening(endpoint: str):
    """Ready when the TCP port of ``endpoint`` ("tcp/127.0.0.1:7447", "tls/...") accepts connections."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    return lambda proc: port_open(int(port), host)


def says(pattern: str):
    """Ready when the log shows ``pattern``: for a service this process cannot ask (TLS, an ACL user)."""
    return lambda proc: re.search(pattern, proc.log_text())


def exit_text(code: int | None) -> str:
    """An exit status in words: "exit code 1", "signal SIGKILL"."""
    if code is None:
        return "still running"
    if code >= 0:
        return f"exit code {code}"
    try:
        return f"signal {signal.Signals(-code).name}"
    except ValueError:
        return f"signal {-code}"


class ServiceDied(RuntimeError):
    """A service exited that nobody stopped."""

    def __init__(self, proc: ServiceProcess):
        super().__init__(f"{proc.name} exited with {proc.returncode}:\n{proc.log_tail(40)}")
        self.proc = proc


class ServiceProcess:
    """One `slearn` service in its own process: its name, command line, log and readiness.

    ``ready(proc)`` is true once the service serves; ``start`` may be called again after the
    process ended, and starts the same command line into the same log.
    """

    def __init__(self, name: str, args: list[str], log: str | Path, *, kind: str = "service", ready=None,
                 grace: float | None = None, env: dict | None = None, cwd: str | Path | None = None):
        self.name, self.kind = name, kind
        self.args = list(args)
        self.log_path = Path(log)
        self.ready = ready
        self.grace = GRACE.get(kind, DEFAULT_GRACE) if grace is None else grace
        self.env, self.cwd = env, cwd
        self.proc: subprocess.Popen | None = None
        self.stopping = False  # stop or kill was asked: its exit is no crash
        self.is_ready = False
        self._deadline = 0.0

    @property
    def argv(self) -> list[str]:
        return [sys.executable, "-m", "slearn.services.cli", *self.args]

    def start(self) -> ServiceProcess:
        if self.alive():
            raise RuntimeError(f"{self.name} is already running (pid {self.pid})")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as out:  # the child holds its own copy of the file
            self.proc = subprocess.Popen(
                self.argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=self.cwd,
                # PARENT_ENV: the service stops when this process is gone (services/common/lifecycle.py).
                env={**os.environ, "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid()), **(self.env or {})},
                start_new_session=True,
            )
        self.stopping = self.is_ready = False
        log.info("started %s (pid %d): slearn %s", self.name, self.pid, " ".join(self.args))
        return self

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def crashed(self) -> bool:
        return self.proc is not None and not self.stopping and self.proc.poll() is not None

    def check(self) -> None:
        if self.crashed():
            raise ServiceDied(self)

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def log_tail(self, lines: int = 10) -> str:
        """The last ``lines`` lines of the log (read from its end: a log of a long run is large)."""
        try:
            with open(self.log_path, "rb") as f:
                f.seek(max(0, f.seek(0, os.SEEK_END) - 200 * lines))
                text = f.read().decode(errors="replace")
        except FileNotFoundError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def wait_ready(self, timeout: float = 60.0) -> ServiceProcess:
        """Wait until ``ready`` holds; a service that dies or is not ready in time is stopped and raises."""
        def up():
            self.check()
            return self.ready is None or answered(lambda: self.ready(self))

        try:
            wait_until(up, timeout, f"{self.name} to be ready", every=0.1)
        except BaseException:
            self.stop()
            raise
        self.is_ready = True
        return self

    def interrupt(self) -> None:
        """SIGINT, the clean shutdown; ``finish`` waits for the exit."""
        self.stopping = True
        if self.alive():
            self.proc.send_signal(signal.SIGINT)
            self._deadline = time.monotonic() + self.grace

    def finish(self) -> int | None:
        """Wait for the exit asked by ``interrupt`` until the grace period ends, then SIGKILL; the exit code."""
        if self.proc is None:
            return None
        try:
            self.proc.wait(max(0.0, self._deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s: killed", self.name, self.grace)
            self.proc.kill()
            self.proc.wait()
        return self.proc.returncode

    def stop(self) -> int | None:
        """SIGINT, up to ``grace`` seconds, then SIGKILL; the exit code."""
        self.interrupt()
        return self.finish()

    def kill(self) -> None:
        """Die at once, as a crash would (SIGKILL)."""
        self.stopping = True
        if self.alive():
            self.proc.kill()
        if self.proc is not None:
            self.proc.wait()

    def __enter__(self) -> ServiceProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class Cluster:
    """The parts of the paper's Fig. 1 as processes on one machine, over a router of their own.

    A router on ``tcp/127.0.0.1:<port>`` (multicast scouting off everywhere), an Engine,
    Planners and Worlds in the ``namespace``; ``flags`` go to every service but the router
    (e.g. ``--settings FILE``). Starting a service waits until it is ready unless
    ``wait=False`` (then ``wait_ready`` waits for all of them at once, a tier started together).
    """

    def __init__(self, root: str | Path, *, namespace: str = keys.DEFAULT_NAMESPACE, world: str = "planar",
                 port: int = 0, flags=(), ready_timeout: float = 60.0):
        self.root = Path(root)
        self.ns = namespace
        self.world_kind = world
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.flags = list(flags)
        self.ready_timeout = ready_timeout
        self.procs: dict[str, ServiceProcess] = {}
        self._session = None

    # -- starting ------------------------------------------------------------------------

    def endpoint_of(self, kind: str) -> str:
        """The router endpoint a service of ``kind`` connects to (one router: always the same)."""
        return self.endpoint

    def service_flags(self, kind: str = "") -> list[str]:
        return ["--connect", self.endpoint_of(kind), "--namespace", self.ns, *self.flags]

    def add(self, name: str, kind: str, args: list[str], ready=None, wait: bool = True) -> ServiceProcess:
        """Start ``slearn <args>`` as ``name``; a stopped process of that name is replaced."""
        old = self.procs.get(name)
        if old is not None and old.alive():
            raise RuntimeError(f"{name} is already running (pid {old.pid})")
        proc = ServiceProcess(name, args, self.root / "logs" / f"{name}.log", kind=kind, ready=ready)
        self.procs[name] = proc
        proc.start()
        return proc.wait_ready(self.ready_timeout) if wait else proc

    def router(self, name: str = "router", *extra: str) -> ServiceProcess:
        return self.add(name, "router", ["router", "--listen", self.endpoint, *extra], listening(self.endpoint))

    def engine(self, name: str = "engine", *extra: str, world: str | None = None, data: str | Path | None = None,
               wait: bool = True) -> ServiceProcess:
        args = ["engine", "--world", world or self.world_kind, "--data", str(data or self.root / "engine"),
                *self.service_flags("engine"), *extra]
        return self.add(name, "engine", args, lambda p: self.client(READY_QUERY_S).engine_stats(), wait)

    def planner(self, pid: str, worlds: str = "all", *extra: str, world: str | None = None, seed: int | None = None,
                wait: bool = True, command: tuple[str, ...] = ("planner",)) -> ServiceProcess:
        """A Planner driving ``worlds`` ("all", or ids comma separated); ready once its replica synced.

        ``command`` is the `slearn` command that runs it (a bench runs a timed one)."""
        args = [*command, "--id", pid, "--world", world or self.world_kind, "--worlds", worlds,
                *([] if seed is None else ["--seed", str(seed)]), *self.service_flags("planner"), *extra]
        return self.add(pid, "planner", args, lambda p: self.client(READY_QUERY_S).planner_stats(pid)["synced"], wait)

    def world(self, wid: str, *extra: str, world: str | None = None, seed: int = 0,
              wait: bool = True, command: tuple[str, ...] = ("world",)) -> ServiceProcess:
        args = [*command, "--id", wid, "--world", world or self.world_kind, "--seed", str(seed),
                *self.service_flags("world"), *extra]
        return self.add(wid, "world", args, lambda p: self.client(READY_QUERY_S).world_info(wid), wait)

    def wait_ready(self) -> None:
        """Wait for every started service that is not ready yet, in the order they started."""
        deadline = time.monotonic() + self.ready_timeout
        for proc in list(self.procs.values()):
            if proc.alive() and not proc.is_ready:
                proc.wait_ready(max(deadline - time.monotonic(), 1.0))

    # -- watching ------------------------------------------------------------------------

    @property
    def session(self):
        """This process's own client session to the cluster's router, opened when first needed."""
        if self._session is None:
            import zenoh

            from slearn.services.common.zenoh_config import zenoh_config

            self._session = zenoh.open(zenoh_config(mode="client", connect=[self.endpoint]))
        return self._session

    def client(self, timeout: float = 5.0):
        from slearn.services.client.client import ProtocolClient

        return ProtocolClient(self.session, self.ns, timeout=timeout)

    def check(self) -> None:
        """Raise ServiceDied if a service exited that nobody stopped."""
        for proc in list(self.procs.values()):
            proc.check()

    def wait(self, predicate, timeout: float = 60.0, what: str = "condition", every: float = 0.2):
        """Poll ``predicate`` (a query without an answer yet counts as false) while every service lives."""
        def holds():
            self.check()
            return answered(predicate)

        return wait_until(holds, timeout, what, every)

    # -- stopping ------------------------------------------------------------------------

    def stop(self, name: str) -> int | None:
        return self.procs[name].stop()

    def kill(self, name: str) -> None:
        self.procs[name].kill()

    def close(self) -> dict[str, int | None]:
        """Stop everything, tier by tier in reverse dependency order; each process's exit code."""
        if self._session is not None:
            self._session.close()
            self._session = None
        rank = {kind: i for i, kind in enumerate(TIERS)}
        order = sorted(self.procs.values(), key=lambda p: -rank.get(p.kind, len(TIERS)))
        codes: dict[str, int | None] = {}
        for tier in dict.fromkeys(p.kind for p in order):
            group = [p for p in order if p.kind == tier]
            for proc in group:
                proc.interrupt()
            for proc in group:
                codes[proc.name] = proc.finish()
        return codes

    def __enter__(self) -> Cluster:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- supervision ------------------------------------------------------------------------------


@dataclass
class RestartPolicy:
    """When a Supervisor starts a crashed service again, and when it stops trying.

    The n-th restart of a service within ``window_s`` waits ``backoff_s * 2**(n-1)`` seconds,
    at most ``backoff_max_s`` (1, 2, 4, 8, 16 s by default); a service that crashes once more
    after ``max_restarts`` restarts within ``window_s`` keeps failing, and the Supervisor gives up.
    """

    backoff_s: float = 1.0
    """Wait before the first restart of a service."""
    backoff_max_s: float = 30.0
    """The longest wait: the backoff doubles up to this."""
    max_restarts: int = 5
    """Restarts of one service allowed within ``window_s``; one more crash stops the run."""
    window_s: float = 300.0
    """Restarts older than this are forgotten: a service that ran well since starts again at ``backoff_s``."""

    def delay(self, recent: int) -> float:
        """The wait before a restart when ``recent`` restarts of that service lie within the window."""
        return min(self.backoff_s * 2.0**recent, self.backoff_max_s)


class Supervisor:
    """Keeps a Cluster's services running, as Ray restarts a crashed actor.

    This is what lets the parts of the paper's Fig. 1 run unattended for hours: ``poll()``,
    called often by the run loop and never blocking, notices a service that exited without
    being asked to, logs it (its exit code or signal, the last lines of its log, the attempt)
    and, after the policy's backoff, starts it again with the same command line into the same
    log. The Engine comes back on its data folder (it recovers from its journal), a Planner
    resyncs its replica, a World rejoins by liveliness, and every client reconnects to a
    router started again on its port. Once a service keeps failing, ``failed`` holds why and
    nothing more is restarted: the caller stops the run. A stop asked through the Cluster
    (``close``, ``stop``, ``kill``) is no crash.
    """

    def __init__(self, cluster: Cluster, policy: RestartPolicy | None = None):
        self.cluster = cluster
        self.policy = policy or RestartPolicy()
        self.events: list[dict] = []
        """One entry per crash: service, exit status, attempt, the wait before its restart."""
        self.failed: str | None = None
        self._restarted: dict[str, list[float]] = {}  # name -> monotonic times of its restarts
        self._due: dict[str, float] = {}  # name -> when its restart is due

    @property
    def restarts(self) -> dict[str, int]:
        """Restarts so far of every service of the cluster."""
        return {name: len(self._restarted.get(name, ())) for name in self.cluster.procs}

    def poll(self) -> None:
        if self.failed:
            return
        now = time.monotonic()
        for name, proc in list(self.cluster.procs.items()):
            if name in self._due:
                if now >= self._due[name] and not proc.stopping:
                    del self._due[name]
                    proc.start()
                    self._restarted.setdefault(name, []).append(now)
                    log.warning("restarted %s (pid %d): restart %d", name, proc.pid, len(self._restarted[name]))
            elif proc.crashed():
                self._crashed(name, proc, now)
                if self.failed:
                    return

    def _crashed(self, name: str, proc: ServiceProcess, now: float) -> None:
        p = self.policy
        recent = [t for t in self._restarted.get(name, ()) if now - t <= p.window_s]
        how, tail = exit_text(proc.returncode), proc.log_tail()
        event = {"service": name, "exit": proc.returncode, "how": how, "attempt": len(recent) + 1,
                 "time": round(time.time(), 3)}
        self.events.append(event)
        if len(recent) >= p.max_restarts:
            event["gave_up"] = True
            self.failed = (f"{name} keeps failing: it exited ({how}) after {len(recent)} restarts within "
                           f"{p.window_s:.0f} s; the last lines of {proc.log_path}:\n{tail}")
            log.error("%s", self.failed)
            return
        event["delay_s"] = delay = p.delay(len(recent))
        self._due[name] = now + delay
        log.warning("%s exited (%s) without being asked to: restart attempt %d of %d within %.0f s, in %.1f s; "
                    "the last lines of %s:\n%s", name, how, len(recent) + 1, p.max_restarts, p.window_s, delay,
                    proc.log_path, tail)
