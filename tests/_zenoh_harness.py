"""What the deploy, security and fuzz tests share: free ports, config files made from the
committed ones, certificates, service processes and polling.

Every router and service runs in its own process (``python -m slearn.services.cli ...``), started
and stopped here; sessions in the test process are opened only after those processes are
started (nothing forks a process holding a session) and are always closed.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import zenoh

from slearn.services.common.processes import free_port, wait_until  # noqa: F401 (free_port: for the tests)

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
ZENOH = DEPLOY / "zenoh"


def wait_for(predicate, timeout: float = 10.0, every: float = 0.02, what: str = "condition"):
    """Poll ``predicate`` until it returns something true; its value, or AssertionError."""
    try:
        return wait_until(predicate, timeout, what, every)
    except TimeoutError as e:
        raise AssertionError(str(e)) from None


def config_file(src: str | Path, out: Path, **overrides) -> Path:
    """A committed zenoh config with ``overrides`` (``"a/b/c": value``) written to ``out``.

    The file is loaded by zenoh itself (so it must parse), changed with ``insert_json5``
    (test ports and certificate paths) and saved as JSON, which zenoh reads back.
    """
    conf = zenoh.Config.from_file(str(src))
    for key, value in overrides.items():
        conf.insert_json5(key, json.dumps(value))
    out.write_text(str(conf))
    return out


def client_conf(endpoint: str, file: str | Path | None = None, **overrides) -> zenoh.Config:
    """A client-mode config for this process, connecting to ``endpoint`` only."""
    conf = zenoh.Config.from_file(str(file)) if file else zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "0")
    conf.insert_json5("listen/endpoints", "[]")
    for key, value in overrides.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def make_certs(out: Path, names: list[str]) -> Path:
    """A CA, the router's certificate and one client certificate per name (make-certs.sh)."""
    env = {**os.environ, "SLEARN_CERT_NAMES": " ".join(names), "SLEARN_CERT_DAYS": "2"}
    subprocess.run(["sh", str(ZENOH / "tls" / "make-certs.sh"), str(out), "localhost", "127.0.0.1"],
                   check=True, env=env, capture_output=True)
    return out


def tls_paths(certs: Path, name: str | None = None, listen: bool = False) -> dict:
    """insert_json5 overrides that point a committed TLS config at the test's certificates."""
    t = "transport/link/tls/"
    out = {t + "root_ca_certificate": str(certs / "ca.pem")}
    if listen:
        out |= {t + "listen_certificate": str(certs / "router.pem"), t + "listen_private_key": str(certs / "router-key.pem"),
                t + "connect_certificate": str(certs / "router.pem"), t + "connect_private_key": str(certs / "router-key.pem")}
    if name:
        out |= {t + "connect_certificate": str(certs / f"{name}.pem"), t + "connect_private_key": str(certs / f"{name}-key.pem")}
    return out


class Service:
    """One ``slearn`` command in its own process, its output in a log file."""

    def __init__(self, log: Path, *args: str, ready: str, timeout: float = 30.0):
        self.log = log
        self.args = args
        env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
        with open(log, "wb") as out:
            self.proc = subprocess.Popen([sys.executable, "-m", "slearn.services.cli", *args], cwd=REPO, env=env,
                                         stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            self.wait_output(ready, timeout)
        except BaseException:
            self.stop()
            raise

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_output(self, pattern: str, timeout: float = 30.0) -> re.Match:
        def seen():
            m = re.search(pattern, self.output())
            if m is None and self.proc.poll() is not None:
                raise AssertionError(f"{' '.join(self.args[:1])} exited ({self.proc.returncode}):\n{self.output()[-3000:]}")
            return m

        return wait_for(seen, timeout, 0.05, f"{pattern!r} from {' '.join(self.args)}")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 15.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def router(tmp: Path, config: Path | None, endpoint: str, name: str = "router", *extra: str) -> Service:
    """`slearn router [--config FILE] --listen ENDPOINT ...`, up when it says it listens."""
    args = ["router", "--listen", endpoint, *(["--config", str(config)] if config else []), *extra]
    return Service(tmp / f"{name}.log", *args, ready=r"router \S+ listening")


def until_received(send, received: list, marker, timeout: float = 10.0) -> None:
    """Send ``marker`` (again and again) until it shows up in ``received``: the route is up."""
    def arrived():
        if marker in received:
            return True
        send(marker)
        return False

    wait_for(arrived, timeout, 0.05, f"{marker!r} to arrive")


def random_episode(world, seed: int, moves: int = 3):
    """A short episode of random commands in ``world`` (a valid Episode, ending in the goal)."""
    import numpy as np

    from slearn.shared.episode import Episode

    obs, _ = world.reset(seed=seed)
    states, cmds = [world.layout.from_dense(obs)], []
    rng = np.random.default_rng(seed)
    for _ in range(moves):
        c = rng.integers(0, world.n_magnitudes, world.n_actuators)
        obs, *_ = world.step(c)
        states.append(world.layout.from_dense(obs))
        cmds.append(c)
    return Episode(states, np.array(cmds), True, [], "w0", 0.0)
