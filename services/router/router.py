"""`slearn router`: an embedded Zenoh router, a zenoh session in ``router`` mode.

Nothing but routing: every other part connects to it. It accepts the same config files
as ``zenohd`` (deploy/zenoh/router.json5), so what runs here runs in production.

    slearn router --listen tcp/127.0.0.1:7447
    slearn router --config deploy/zenoh/router.json5
"""

from __future__ import annotations

import logging
import signal
import threading

from slearn.services.common.zenoh_config import DEFAULT_ENDPOINT, add_zenoh_arguments, zenoh_config

log = logging.getLogger("slearn.router")


def add_arguments(p) -> None:
    add_zenoh_arguments(p, default_mode="router")


def serve(conf, stop: threading.Event) -> None:
    import zenoh

    with zenoh.open(conf) as session:
        log.info("router %s up, listening on %s", session.zid(), conf.get_json("listen/endpoints"))
        print(f"router {session.zid()} listening on {conf.get_json('listen/endpoints')}", flush=True)
        stop.wait()
    log.info("router stopped")


def main(args) -> int:
    if not args.listen and not args.zenoh_config:
        args.listen = [DEFAULT_ENDPOINT]
    conf = zenoh_config(args)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    serve(conf, stop)
    return 0
