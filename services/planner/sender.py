"""Delivers finished episodes to the Engine, in order, until each is settled.

The move loop must never wait on the Engine, so episodes go into a queue and
this thread sends them with ``engine/<id>/ingest`` queries. An episode leaves the queue only
when the Engine settled it: acknowledged it (the Engine journals it before answering), knew
it already (a duplicate), or gave a verdict on it (``schemas.VERDICTS``: the request itself
is malformed, so sending it again cannot help; logged and counted as ``rejected``). Anything
else is not a verdict and the same episodes are sent again with backoff: no engine, a Zenoh
timeout (a stalled engine), ``storage`` (the engine cannot write its journal, e.g. a full
disk), ``internal``, ``version``. The Engine's episode-id check makes a retry that did land
harmless. A verdict on a whole batch (too large) sends smaller batches, down to one episode,
so only the episode that is itself too large is dropped.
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


def error_of(payload: bytes) -> tuple[str, str]:
    """The (code, message) of an error reply: the Engine's own map, or what Zenoh said (code ``zenoh``)."""
    try:
        msg = S.unpack(payload, S.Limit.ERROR)
        return str(msg.get("code")), str(msg.get("error"))
    except S.ProtocolError:
        return "zenoh", payload[:200].decode(errors="replace")


class EpisodeSender:
    """A background thread that sends episodes in order and retries until each is settled."""

    def __init__(self, session, key: str, timeout: float = 5.0):
        self.session = session
        self.key = key
        self.timeout = timeout
        self._q: collections.deque[tuple[str, dict]] = collections.deque()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="episode-sender", daemon=True)
        self.counts = {"sent": 0, "acked": 0, "duplicates": 0, "rejected": 0, "retries": 0, "dropped_overflow": 0}
        """Besides these, ``retry.<code>`` counts the answers that made it send again, by code."""
        self.last_version = 0
        self.batch = BATCH
        self._failing: str | None = None  # the code of the current run of failures (logged once)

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
                batch = [self._q[i] for i in range(min(self.batch, len(self._q)))]
            done = self._send(batch)
            if done is None:
                self.counts["retries"] += 1
                with self._cv:
                    self._cv.wait(backoff)
                backoff = min(backoff * 2, 5.0)
                continue
            backoff = 0.2
            with self._cv:
                while self._q and self._q[0][0] in done:
                    done.discard(self._q.popleft()[0])

    def _retry(self, code: str, message: str) -> None:
        key = f"retry.{code}"
        self.counts[key] = self.counts.get(key, 0) + 1
        if self._failing != code:
            log.warning("the engine cannot take episodes now (%s: %s); %d pending, sending again with backoff",
                        code, message, len(self._q))
            self._failing = code

    def _send(self, batch: list[tuple[str, dict]]) -> set[str] | None:
        """Send one batch; the ids settled (acknowledged, duplicate or rejected), or None to send it again."""
        self.counts["sent"] += len(batch)
        payload = S.pack({"t": "batch", "episodes": [ep for _, ep in batch]})
        try:
            replies = list(self.session.get(self.key, payload=payload, timeout=self.timeout))
        except Exception as e:  # the session is closing
            return self._retry("session", str(e))
        if not replies:
            return self._retry("no-engine", "no engine answered")
        reply = replies[0]
        if reply.ok is None:
            code, message = error_of(reply.err.payload.to_bytes())
            if code not in S.VERDICTS:
                return self._retry(code, message)
            if len(batch) > 1:
                self.batch = max(1, len(batch) // 2)
                log.warning("the engine refused a batch of %d episodes as a whole (%s: %s); sending %d at a time",
                            len(batch), code, message, self.batch)
                return set()
            self.counts["rejected"] += 1
            log.error("engine rejected episode %s: %s: %s", batch[0][0], code, message)
            return {batch[0][0]}
        try:
            ack = S.unpack(reply.ok.payload.to_bytes(), S.Limit.ACK)
            if ack.get("t") != "ack":
                raise S.ProtocolError("schema", "not an ack")
            acked, dups = S.field(ack, "ids", list), S.field(ack, "duplicates", list)
            rejected = [r for r in S.field(ack, "rejected", list) if isinstance(r, list) and r]
        except S.ProtocolError as e:
            return self._retry("bad-ack", str(e))
        self.counts["acked"] += len(acked)
        self.counts["duplicates"] += len(dups)
        self.counts["rejected"] += len(rejected)
        for r in rejected:
            log.error("engine rejected episode %s: %s", r[0], r[1:])
        if self._failing is not None:
            log.warning("the engine takes episodes again (after %s)", self._failing)
            self._failing = None
        self.last_version = int(ack.get("version", 0))
        self.batch = min(BATCH, self.batch * 2)
        return set(acked) | set(dups) | {r[0] for r in rejected}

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
