"""The Zenoh flags every service takes, and the session config built from them.

Like zenoh-python's examples: a config from ``--config FILE`` (JSON5, zenoh's own format,
e.g. deploy/zenoh/*.json5) plus ``--mode``, ``--connect``, ``--listen`` on top, and our
``--namespace``. Multicast scouting is off unless the file turns it on: every endpoint is
explicit, so tests and the embedded default never find a stranger's router on the LAN.
"""

from __future__ import annotations

import argparse
import json

from slearn.shared.keys import DEFAULT_NAMESPACE, check_id

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def add_zenoh_arguments(p: argparse.ArgumentParser, default_mode: str = "client") -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument("--config", dest="zenoh_config", metavar="FILE", help="zenoh config file (JSON5)")
    g.add_argument("--mode", choices=("client", "peer", "router"), default=None,
                   help=f"zenoh session mode (default: {default_mode}, or the config file's)")
    g.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default: {DEFAULT_ENDPOINT} in client mode)")
    g.add_argument("--listen", "-l", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable")
    g.add_argument("--user", help="zenoh user name for user/password authentication (docs/security.md)")
    g.add_argument("--password-file", metavar="FILE",
                   help="file holding that user's password (or set SLEARN_ZENOH_PASSWORD)")
    g.add_argument("--namespace", default=DEFAULT_NAMESPACE,
                   help=f"experiment namespace: keys are slearn/<namespace>/... (default: {DEFAULT_NAMESPACE})")
    p.set_defaults(_default_mode=default_mode)


def zenoh_config(args=None, *, mode: str | None = None, connect=(), listen=(), file=None,
                 user: str | None = None, password: str | None = None, connect_timeout_ms: int | None = None,
                 overrides: dict | None = None):
    """A ``zenoh.Config`` from parsed flags (or keywords, for tests and `slearn up`).

    ``connect_timeout_ms=0`` makes opening a session fail at once when no router takes it
    (a test of a refused login must not wait for retries); ``overrides`` (``{"a/b/c": value}``)
    are set last, over the file and the flags.
    """
    import os

    import zenoh

    if args is not None:
        file = args.zenoh_config
        mode = args.mode or (None if file else args._default_mode)
        connect, listen = args.connect, args.listen
        user = getattr(args, "user", None)
        if user:
            pw_file = getattr(args, "password_file", None)
            password = open(pw_file).read().strip() if pw_file else os.environ.get("SLEARN_ZENOH_PASSWORD")
            if not password:
                raise SystemExit("--user needs --password-file FILE or SLEARN_ZENOH_PASSWORD")
    conf = zenoh.Config.from_file(str(file)) if file else zenoh.Config()
    if not file:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    effective_mode = mode or json.loads(conf.get_json("mode"))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    elif not file and effective_mode == "client":
        conf.insert_json5("connect/endpoints", json.dumps([DEFAULT_ENDPOINT]))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif not file and effective_mode == "client":
        conf.insert_json5("listen/endpoints", "[]")
    if user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if connect_timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
    for key, value in (overrides or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def namespace(args) -> str:
    return check_id(args.namespace, "namespace")
