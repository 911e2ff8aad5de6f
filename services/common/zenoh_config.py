"""The Zenoh flags every service takes, and the session config built from them.

The pair of zenoh-python's examples (``add_config_arguments`` / ``get_config_from_args``
in their ``common.py``) under our names: :func:`add_zenoh_arguments` adds ``--config FILE``
(JSON5, zenoh's own format, e.g. deploy/zenoh/*.json5), ``--mode``, ``--connect``,
``--listen``, the credentials, ``--lowlatency`` and our ``--namespace``; :func:`zenoh_config` builds the
config from the file with the flags on top. Multicast scouting is off unless the file
turns it on: every endpoint is explicit, so tests and the embedded default never find a
stranger's router on the LAN. Without a file, of two peers that learn of each other only
one dials (``PEER_AUTOCONNECT``).
"""

from __future__ import annotations

import argparse
import json
import os

from slearn.shared.keys import DEFAULT_NAMESPACE, check_id

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
PEER_AUTOCONNECT = {"peer": {"to_router": "always", "to_peer": "greater-zid"}}
"""A peer's gossip autoconnect: every router, and of two peers only one dials the other."""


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
    add_lowlatency_argument(g)
    g.add_argument("--namespace", default=DEFAULT_NAMESPACE,
                   help=f"experiment namespace: keys are slearn/<namespace>/... (default: {DEFAULT_NAMESPACE})")
    p.set_defaults(_default_mode=default_mode)


def add_lowlatency_argument(p) -> None:
    p.add_argument("--lowlatency", action="store_true",
                   help="zenoh's low-latency unicast transport: no batching and no priorities (docs/deploy.md)")


def zenoh_config(args: argparse.Namespace | None = None, *, connect_timeout_ms: int | None = None,
                 overrides: dict | None = None, **flags):
    """A ``zenoh.Config`` from the parsed flags.

    Without parsed flags, keywords stand for them, named as ``args`` names them (``mode``,
    ``connect``, ``listen``, ``zenoh_config``, ``user``, ``password_file``): the test
    harness and `slearn up` open their own sessions that way. ``connect_timeout_ms=0`` makes
    opening a session fail at once when no router takes it (a test of a refused login must
    not wait for retries); ``overrides`` (``{"a/b/c": value}``) are set last, over the file
    and the flags.
    """
    import zenoh

    if args is None:
        parser = argparse.ArgumentParser()
        add_zenoh_arguments(parser)
        args = parser.parse_args([])
        for name, value in flags.items():
            if not hasattr(args, name) or name.startswith("_"):
                raise TypeError(f"zenoh_config() takes no flag {name!r}")
            setattr(args, name, value)
    file = args.zenoh_config
    conf = zenoh.Config.from_file(str(file)) if file else zenoh.Config()
    if not file:
        conf.insert_json5("scouting/multicast/enabled", "false")
    mode = args.mode or (None if file else args._default_mode)
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    client = (mode or json.loads(conf.get_json("mode"))) == "client"
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(args.connect)))
    elif not file and client:
        conf.insert_json5("connect/endpoints", json.dumps([DEFAULT_ENDPOINT]))
    if args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(args.listen)))
    elif not file and client:
        conf.insert_json5("listen/endpoints", "[]")
    elif not file and mode == "peer":
        # Zenoh's default for a peer is every interface; without a file, a peer stays on this
        # machine (a free port on loopback) unless --listen says otherwise.
        conf.insert_json5("listen/endpoints", json.dumps([LOOPBACK_ANY_PORT]))
    if not file and mode == "peer":
        # Two peers that learn of each other dial each other at once unless one of them
        # leaves it to the other. On the default transport zenoh keeps one of the two links;
        # on the low-latency one both were closed ("Batch len is invalid") in 4 starts of 21,
        # no link came back, and the router does not carry traffic between two peers, so
        # a World and its Planner never heard of each other (docs/deploy.md). With
        # "greater-zid" only the peer with the greater zenoh id dials.
        conf.insert_json5("scouting/gossip/autoconnect_strategy", json.dumps(PEER_AUTOCONNECT))
    if args.user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(args.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(_password(args)))
    if args.lowlatency:
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")  # zenoh's low-latency transport has no priorities
    if connect_timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
    for key, value in (overrides or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def _password(args) -> str:
    if args.password_file:
        with open(args.password_file) as f:
            password = f.read().strip()
    else:
        password = os.environ.get("SLEARN_ZENOH_PASSWORD")
    if not password:
        raise SystemExit("--user needs --password-file FILE or SLEARN_ZENOH_PASSWORD")
    return password


def namespace(args) -> str:
    return check_id(args.namespace, "namespace")
