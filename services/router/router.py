"""`slearn router`: an embedded Zenoh router, a zenoh session in ``router`` mode.

Nothing but routing: every other part connects to it. It accepts the same config files
as ``zenohd`` (deploy/zenoh/router.json5), so what runs here runs in production.

    slearn router --listen tcp/127.0.0.1:7447
    slearn router --config deploy/zenoh/router-local.json5          # this machine only
    slearn router --config deploy/zenoh/acl/router-acl.json5        # TLS, passwords, the ACL

At start it warns when it listens beyond loopback and lets in whoever connects there
(no password dictionary, no client certificate), or lets them do anything (no ACL).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import sys
import threading

from slearn.services.common.lifecycle import stop_event
from slearn.services.common.connect import split_endpoint
from slearn.services.common.zenoh_config import DEFAULT_ENDPOINT, add_zenoh_arguments, zenoh_config

log = logging.getLogger("slearn.router")


def add_arguments(p) -> None:
    add_zenoh_arguments(p, default_mode="router")


def _local(endpoint: str) -> bool:
    proto, host, _ = split_endpoint(endpoint)
    if proto.startswith("unixsock"):
        return True
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: reachable from wherever it resolves
        return False


def exposure(conf) -> str | None:
    """What is open about a router that listens beyond loopback, or None."""
    get = lambda key: json.loads(conf.get_json(key))  # noqa: E731
    listen = get("listen/endpoints")
    if isinstance(listen, dict):  # per-mode lists
        listen = listen.get("router", [])
    wide = [ep for ep in listen if not _local(ep)]
    if not wide:
        return None
    passwords = bool(get("transport/auth/usrpwd/dictionary_file"))
    mtls = bool(get("transport/link/tls/enable_mtls"))
    open_ = [ep for ep in wide if not (passwords or (mtls and ep.startswith("tls/")))]
    if open_:
        return (f"listening on {', '.join(open_)} beyond loopback WITHOUT authentication: anyone who reaches it "
                "may read and write every key, the library included. Use deploy/zenoh/acl/router-acl.json5 "
                "(docs/security.md), or listen on 127.0.0.1 only.")
    if not get("access_control/enabled"):
        return (f"listening on {', '.join(wide)} beyond loopback with authentication but WITHOUT the ACL: every "
                "process that logs in may read and write every key, the library included (docs/security.md).")
    return None


def serve(conf, stop: threading.Event) -> None:
    import zenoh

    warning = exposure(conf)
    if warning:
        print(f"WARNING: router {warning}", file=sys.stderr, flush=True)
    with zenoh.open(conf) as session:
        log.info("router %s up, listening on %s", session.zid(), conf.get_json("listen/endpoints"))
        print(f"router {session.zid()} listening on {conf.get_json('listen/endpoints')}", flush=True)
        stop.wait()
    log.info("router stopped")


def router_config(args):
    """The session config of `slearn router ARGS`: loopback unless told otherwise."""
    if not args.listen and not args.zenoh_config:
        args.listen = [DEFAULT_ENDPOINT]
    return zenoh_config(args)


def main(args) -> int:
    conf = router_config(args)
    stop = stop_event()
    serve(conf, stop)
    return 0
