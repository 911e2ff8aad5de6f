"""What the deploy, security and fuzz tests share: config files made from the committed
ones, certificates, routers on their own config, and polling.

Every router and service is a ServiceProcess of services.common.cluster (its own process,
``python -m slearn.services.cli ...``); client configs are services.common.zenoh_config's.
Sessions in the test process are always closed.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import zenoh

from slearn.services.common.cluster import ServiceProcess, free_port, listening, says, wait_until  # noqa: F401
from slearn.services.common.zenoh_config import zenoh_config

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
    out.write_text(str(zenoh_config(zenoh_config=str(src), overrides=overrides)))
    return out


def client_conf(endpoint: str, file: str | Path | None = None, **overrides) -> zenoh.Config:
    """A client-mode config for this process, connecting to ``endpoint`` only, failing at once if refused."""
    return zenoh_config(mode="client", connect=[endpoint], zenoh_config=str(file) if file else None, connect_timeout_ms=0,
                        overrides=overrides)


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


def service(log: Path, *args: str, ready: str, timeout: float = 30.0) -> ServiceProcess:
    """`slearn <args>` in its own process, up when its log shows ``ready``: for a service on a
    TLS or ACL config, which this process's plain client could not ask whether it is up."""
    return ServiceProcess(log.stem, args, log, ready=says(ready), cwd=REPO).start().wait_ready(timeout)


def router(tmp: Path, config: Path | None, endpoint: str, name: str = "router", *extra: str) -> ServiceProcess:
    """`slearn router [--config FILE] --listen ENDPOINT ...`, up when its port takes connections."""
    args = ["router", "--listen", endpoint, *(["--config", str(config)] if config else []), *extra]
    return ServiceProcess(name, args, tmp / f"{name}.log", kind="router", ready=listening(endpoint),
                          cwd=REPO).start().wait_ready(30)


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
    # The Engine checks a goal claim against the last state: this trail ends at the goal flag.
    states[-1] = world.layout.sparse([*states[-1], world.layout.offset("goal")])
    return Episode(states, np.array(cmds), True, [], "w0", 0.0)
