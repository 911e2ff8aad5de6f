"""How a service process learns that it must stop: a signal, or its starter gone.

Every service runs until its stop event is set. SIGINT and SIGTERM set it (the orderly
shutdown `slearn up` and `slearn down` ask for). A service started by another slearn
process (`slearn up`, an experiment, a test) also stops when that process is gone, killed
or crashed without stopping its children: its starter puts its own pid in the environment
(:data:`PARENT_ENV`, set by :class:`~slearn.services.common.cluster.ServiceProcess`), and
a watcher thread sets the event once the service's parent is no longer that process. So a
SIGKILLed supervisor leaves no services behind to hold ports and files.
"""

from __future__ import annotations

import logging
import os
import signal
import threading

log = logging.getLogger("slearn.lifecycle")
PARENT_ENV = "SLEARN_PARENT_PID"
WATCH_EVERY = 1.0
"""Seconds between two checks of the parent."""


def stop_event() -> threading.Event:
    """The service's stop event, set by SIGINT, SIGTERM or the starter's death."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    parent = os.environ.get(PARENT_ENV)
    if parent and parent.isdigit():
        threading.Thread(target=_watch_parent, args=(int(parent), stop), name="parent-watch", daemon=True).start()
    return stop


def _watch_parent(parent: int, stop: threading.Event) -> None:
    while not stop.wait(WATCH_EVERY):
        if os.getppid() != parent:
            log.warning("the process that started this service (pid %d) is gone: stopping", parent)
            print(f"starter (pid {parent}) gone: stopping", flush=True)
            stop.set()
            return
