"""A small client of the slearn protocol: what `slearn status`, `slearn query` and tests use.

Everything here is a Zenoh query or a liveliness lookup against ``slearn/<namespace>/...``
(docs/protocol.md); a client written from that page alone does the same.
"""

from __future__ import annotations

from typing import Any

from slearn.shared import keys
from slearn.shared import schemas as S


class ProtocolClient:
    """Queries the Engine, the Planners and the Worlds of one namespace."""

    def __init__(self, session, ns: str = keys.DEFAULT_NAMESPACE, engine: str = keys.DEFAULT_ENGINE,
                 timeout: float = 5.0):
        self.session, self.ns, self.engine, self.timeout = session, ns, engine, timeout

    def get(self, key: str, msg: dict | None, limit: int) -> dict[str, Any]:
        """One reply of at most ``limit`` bytes (a ``schemas.Limit``) as a map; raises
        RuntimeError on an error reply or no reply."""
        payload = S.pack(msg or {})
        for reply in self.session.get(key, payload=payload, timeout=self.timeout):
            if reply.ok is None:
                raw = reply.err.payload.to_bytes()
                try:
                    err = S.unpack(raw, S.Limit.ERROR)
                except S.ProtocolError:  # zenoh's own error, e.g. a service too busy to answer in time
                    raise RuntimeError(f"{key}: {raw[:200].decode(errors='replace')}") from None
                raise RuntimeError(f"{key}: {err.get('code')}: {err.get('error')}")
            return S.unpack(reply.ok.payload.to_bytes(), limit)
        raise RuntimeError(f"{key}: no reply within {self.timeout} s")

    def alive(self, part: str) -> list[str]:
        topic = {"world": keys.WORLD_ALIVE, "planner": keys.PLANNER_ALIVE, "engine": keys.ENGINE_ALIVE}[part]
        found = []
        for reply in self.session.liveliness().get(keys.key(self.ns, topic), timeout=self.timeout):
            if reply.ok is not None:
                found.append(keys.id_of(str(reply.ok.key_expr)))
        return sorted(found)

    def _engine_key(self, topic: str) -> str:
        return keys.key(self.ns, topic, self.engine)

    def engine_stats(self) -> dict[str, Any]:
        return self.get(self._engine_key(keys.ENGINE_STATS), {"t": "stats"}, S.Limit.STATS)

    def planner_stats(self, pid: str) -> dict[str, Any]:
        return self.get(keys.key(self.ns, keys.PLANNER_STATS, pid), {}, S.Limit.STATS)

    def world_info(self, wid: str) -> dict[str, Any]:
        return self.get(keys.key(self.ns, keys.WORLD_INFO, wid), {}, S.Limit.INFO)

    def match(self, layout, states, goals: list[dict] | None = None, select: str = "length") -> dict[str, Any]:
        msg: dict[str, Any] = {"t": "match", "states": [S.encode_state(layout, s) for s in states], "select": select}
        if goals is not None:
            msg["goals"] = goals
        return self.get(self._engine_key(keys.ENGINE_MATCH), msg, S.Limit.PLAN)

    @staticmethod
    def since_request(version: int, epoch: str | None = None) -> dict[str, Any]:
        """The question for the library changes after ``version`` of ``epoch``."""
        return {"t": "since", "version": version, **({"epoch": epoch} if epoch else {})}

    def since(self, version: int, epoch: str | None = None) -> dict[str, Any]:
        """The library changes after ``version`` of ``epoch`` (some of them while ``more``)."""
        return self.get(self._engine_key(keys.ENGINE_SINCE), self.since_request(version, epoch), S.Limit.CHANGES)

    def snapshot(self, tries: int = 5) -> dict[str, Any]:
        """The whole library: every page of one frozen version, joined into one page.

        Raises RuntimeError when the library moved on under ``tries`` downloads (a page of an
        old version is answered ``stale``), ProtocolError on a malformed page.
        """
        key = self._engine_key(keys.ENGINE_SNAPSHOT)
        for _ in range(tries):
            first = self.get(key, {"t": "snapshot", "page": 0}, S.Limit.SNAPSHOT)
            seqs = list(S.field(first, "sequences", list))
            for page in range(1, S.integer(first, "pages", 1, 2**31)):
                nxt = self.get(key, {"t": "snapshot", "page": page, "version": first.get("version")}, S.Limit.SNAPSHOT)
                if nxt.get("stale"):
                    break
                seqs.extend(S.field(nxt, "sequences", list))
            else:
                return {**first, "sequences": seqs, "pages": 1, "page": 0}
        raise RuntimeError(f"the library kept changing under {tries} snapshot downloads")
