"""Service processes: start `slearn <service>` as its own interpreter, watch it, stop it.

What `slearn up` and the tests use. Each service runs as ``python -m slearn.services.cli ...``
(a fresh interpreter, like multiprocessing's spawn, so no Zenoh session is ever forked),
its output goes to a log file, and stopping sends SIGINT (the services' clean shutdown:
the Engine writes its snapshot, Planners drain their episode queue), then SIGKILL after a
grace period.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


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


class ServiceProcess:
    """One `slearn` service in its own process, logging to ``log``."""

    def __init__(self, name: str, args: list[str], log: str | Path, env: dict | None = None):
        self.name = name
        self.args = list(args)
        self.log_path = Path(log)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "slearn.services.cli", *self.args],
            stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
            start_new_session=True,  # Ctrl-C reaches `slearn up`, which stops them in order
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def kill(self) -> None:
        """Die at once, as a crash would (SIGKILL)."""
        if self.alive():
            self.proc.kill()
        self.proc.wait()
        self._log.close()

    def stop(self, grace: float = 10.0) -> int:
        """SIGINT, wait ``grace`` seconds, then SIGKILL; the exit code."""
        if self.alive():
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


def zenoh_flags(endpoint: str, namespace: str | None = None) -> list[str]:
    flags = ["--connect", endpoint]
    return flags + (["--namespace", namespace] if namespace else [])
