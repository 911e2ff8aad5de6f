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

    def get(self, key: str, msg: dict | None = None, kind: str = "changes") -> dict[str, Any]:
        """One reply as a map; raises RuntimeError on an error reply or no reply."""
        payload = S.pack(msg or {})
        for reply in self.session.get(key, payload=payload, timeout=self.timeout):
            if reply.ok is None:
                raw = reply.err.payload.to_bytes()
                try:
                    err = S.unpack(raw, "query")
                except S.ProtocolError:  # zenoh's own error, e.g. a service too busy to answer in time
                    raise RuntimeError(f"{key}: {raw[:200].decode(errors='replace')}") from None
                raise RuntimeError(f"{key}: {err.get('code')}: {err.get('error')}")
            return S.unpack(reply.ok.payload.to_bytes(), kind)
        raise RuntimeError(f"{key}: no reply within {self.timeout} s")

    def alive(self, part: str) -> list[str]:
        topic = {"world": keys.WORLD_ALIVE, "planner": keys.PLANNER_ALIVE, "engine": keys.ENGINE_ALIVE}[part]
        found = []
        for reply in self.session.liveliness().get(keys.key(self.ns, topic), timeout=self.timeout):
            if reply.ok is not None:
                found.append(keys.id_of(str(reply.ok.key_expr)))
        return sorted(found)

    def engine_stats(self) -> dict[str, Any]:
        return self.get(keys.key(self.ns, keys.ENGINE_STATS, self.engine), {"t": "stats"})

    def planner_stats(self, pid: str) -> dict[str, Any]:
        return self.get(keys.key(self.ns, keys.PLANNER_STATS, pid), {})

    def world_info(self, wid: str) -> dict[str, Any]:
        return self.get(keys.key(self.ns, keys.WORLD_INFO, wid), {})

    def match(self, layout, states, goals: list[dict] | None = None, select: str = "length") -> dict[str, Any]:
        msg: dict[str, Any] = {"t": "match", "states": [S.encode_state(layout, s) for s in states], "select": select}
        if goals is not None:
            msg["goals"] = goals
        return self.get(keys.key(self.ns, keys.ENGINE_MATCH, self.engine), msg)

    def snapshot(self) -> dict[str, Any]:
        """The whole library: every page of one frozen version."""
        key = keys.key(self.ns, keys.ENGINE_SNAPSHOT, self.engine)
        for _ in range(5):
            first = self.get(key, {"t": "snapshot", "page": 0})
            seqs = list(first["sequences"])
            for page in range(1, int(first["pages"])):
                nxt = self.get(key, {"t": "snapshot", "page": page, "version": first["version"]})
                if nxt.get("stale"):
                    break
                seqs.extend(nxt["sequences"])
            else:
                return {**first, "sequences": seqs, "pages": 1, "page": 0}
        raise RuntimeError("the library kept changing under five snapshot downloads")
