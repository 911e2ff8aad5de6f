"""Starting real services for the tests: a router on a free port, services as processes.

Every service is `python -m slearn.services.cli ...` in its own process (services.common.processes);
the test process opens its own Zenoh session only after they are started, with multicast
scouting off and an explicit tcp/127.0.0.1 endpoint, and closes it.
"""

from __future__ import annotations

import contextlib

import zenoh

from slearn.services.client.client import ProtocolClient
from slearn.services.common.processes import ServiceProcess, free_port, port_open, wait_until
from slearn.services.common.zenoh_config import zenoh_config


class Services:
    """A router plus the services a test starts; ``close`` stops every one of them."""

    def __init__(self, tmp_path, namespace: str = "test"):
        self.tmp = tmp_path
        self.ns = namespace
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs: dict[str, ServiceProcess] = {}
        self.session = None
        self.start("router", "router", "--listen", self.endpoint, zenoh=False)
        wait_until(lambda: port_open(self.port), 20, "the router")

    def start(self, name: str, *args: str, zenoh: bool = True) -> ServiceProcess:
        flags = ["--connect", self.endpoint, "--namespace", self.ns] if zenoh else []
        proc = ServiceProcess(name, [*args, *flags], self.tmp / "logs" / f"{name}.log")
        self.procs[name] = proc
        return proc

    def engine(self, world: str = "planar", name: str = "engine", *extra: str) -> ServiceProcess:
        return self.start(name, "engine", "--world", world, "--data", str(self.tmp / "engine"), *extra)

    def world(self, wid: str, world: str = "planar", seed: int = 0) -> ServiceProcess:
        return self.start(wid, "world", "--id", wid, "--world", world, "--seed", str(seed))

    def planner(self, pid: str, worlds: str, world: str = "planar", *extra: str) -> ServiceProcess:
        return self.start(pid, "planner", "--id", pid, "--worlds", worlds, "--world", world, *extra)

    def client(self, timeout: float = 5.0) -> ProtocolClient:
        if self.session is None:
            self.session = zenoh.open(zenoh_config(mode="client", connect=[self.endpoint]))
        return ProtocolClient(self.session, self.ns, timeout=timeout)

    def wait(self, predicate, timeout: float = 60, what: str = "condition"):
        def check():
            for name, p in self.procs.items():
                if not p.alive() and not getattr(p, "expected_dead", False):
                    raise AssertionError(f"{name} died:\n{p.log_text()[-3000:]}")
            with contextlib.suppress(RuntimeError):
                return predicate()
            return None

        return wait_until(check, timeout, what, every=0.2)

    def kill(self, name: str) -> None:
        self.procs[name].expected_dead = True
        self.procs[name].kill()

    def stop(self, name: str) -> int:
        self.procs[name].expected_dead = True
        return self.procs[name].stop()

    def close(self) -> dict[str, int]:
        if self.session is not None:
            self.session.close()
            self.session = None
        codes = {}
        for name in reversed(list(self.procs)):
            if name != "router":
                codes[name] = self.procs[name].stop()
        codes["router"] = self.procs["router"].stop()
        return codes
