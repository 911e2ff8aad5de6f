"""Delivers finished episodes to the Engine, in order, until each is acknowledged.

The move loop must never wait on the Engine, so episodes go into a queue and
this thread sends them with ``engine/<id>/ingest`` queries. An episode is dropped from the
queue only when the Engine acknowledged it (the Engine journals it before answering) or
rejected it as malformed; when the Engine is down or slow the same episode is retried
with backoff, and the Engine's episode-id check makes a retry that did land harmless.
"""

from __future__ import annotations

import collections
import logging
import threading

from slearn.shared import schemas as S

log = logging.getLogger("slearn.planner.sender")
MAX_PENDING = 20_000
BATCH = 64
"""Episodes per ingest query (the Engine journals a batch with one fsync)."""


class EpisodeSender:
    """A background thread that sends episodes one by one and retries until acknowledged."""

    def __init__(self, session, key: str, timeout: float = 5.0):
        self.session = session
        self.key = key
        self.timeout = timeout
        self._q: collections.deque[tuple[str, dict]] = collections.deque()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="episode-sender", daemon=True)
        self.counts = {"sent": 0, "acked": 0, "duplicates": 0, "rejected": 0, "retries": 0, "dropped_overflow": 0}
        self.last_version = 0

    def start(self) -> None:
        self._thread.start()

    def pending(self) -> int:
        return len(self._q)

    def submit(self, episode_id: str, episode: dict) -> None:
        """Queue an encoded episode (``schemas.encode_episode``) for delivery."""
        with self._cv:
            if len(self._q) >= MAX_PENDING:
                self._q.popleft()
                self.counts["dropped_overflow"] += 1
            self._q.append((episode_id, episode))
            self._cv.notify()

    def _run(self) -> None:
        backoff = 0.2
        while True:
            with self._cv:
                while not self._q and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                batch = [self._q[i] for i in range(min(BATCH, len(self._q)))]
            done = self._send(batch)
            if done:
                with self._cv:
                    while self._q and self._q[0][0] in done:
                        done.discard(self._q.popleft()[0])
                backoff = 0.2
            else:
                self.counts["retries"] += 1
                with self._cv:
                    self._cv.wait(backoff)
                backoff = min(backoff * 2, 5.0)

    def _send(self, batch: list[tuple[str, dict]]) -> set[str]:
        """Send one batch; return the ids settled (acknowledged, duplicate or rejected)."""
        self.counts["sent"] += len(batch)
        payload = S.pack({"t": "batch", "episodes": [ep for _, ep in batch]})
        try:
            replies = list(self.session.get(self.key, payload=payload, timeout=self.timeout))
        except Exception as e:  # session closing
            log.debug("ingest query failed: %s", e)
            return set()
        for reply in replies:
            if reply.ok is None:
                # The whole request was refused (e.g. too large): settle it rather than retry forever.
                self.counts["rejected"] += len(batch)
                log.error("engine rejected a batch of %d episodes: %s", len(batch), reply.err.payload.to_bytes()[:200])
                return {i for i, _ in batch}
            ack = S.unpack(reply.ok.payload.to_bytes(), S.Limit.ACK)
            if ack.get("t") != "ack":
                continue
            acked, dups, rejected = ack.get("ids", []), ack.get("duplicates", []), ack.get("rejected", [])
            self.counts["acked"] += len(acked)
            self.counts["duplicates"] += len(dups)
            self.counts["rejected"] += len(rejected)
            for r in rejected:
                log.error("engine rejected episode %s: %s", r[0], r[1:])
            self.last_version = int(ack.get("version", 0))
            return set(acked) | set(dups) | {r[0] for r in rejected}
        return set()

    def stop(self, drain_s: float = 3.0) -> None:
        """Give the queue ``drain_s`` seconds to empty, then stop."""
        import time

        deadline = time.monotonic() + drain_s
        while self._q and time.monotonic() < deadline and self._thread.is_alive():
            time.sleep(0.05)
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout=self.timeout + 1)
