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
import sys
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


SWITCH_INTERVAL_S = 0.0005
"""The interpreter's thread switch interval in a service whose one thread computes while
Zenoh's threads deliver (Python's default is 5 ms)."""


def quick_callbacks() -> None:
    """Bound how long a Zenoh callback waits for the interpreter lock.

    A message that arrives while the service's thread computes (a Planner planning for one
    of its Worlds when another's state comes, the Engine applying a batch) waits in Zenoh's
    callback for the lock, and every later message of the session waits behind it: up to
    the switch interval each time. :data:`SWITCH_INTERVAL_S` makes that wait 0.5 ms.
    """
    sys.setswitchinterval(SWITCH_INTERVAL_S)


def _watch_parent(parent: int, stop: threading.Event) -> None:
    while not stop.wait(WATCH_EVERY):
        if os.getppid() != parent:
            log.warning("the process that started this service (pid %d) is gone: stopping", parent)
            print(f"starter (pid {parent}) gone: stopping", flush=True)
            stop.set()
            return
