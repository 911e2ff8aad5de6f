"""The S-Learning Engine (section II.A.4): the one writer of the shared sequence library.

This is the Engine without Zenoh: it takes request payloads (bytes) and returns reply
payloads, so the service (``service.py``) is a thin loop around it and tests and the
capacity benchmark drive it directly. It

- ingests episodes from every Planner (pooling: one library for all workers), applies the
  library's rules, journals the changes and only then acknowledges (``ingest_batch``);
  episode ids make a retried episode a no-op;
- keeps the last ``history`` changes so a replica that missed some catches up (``since``)
  and serves a frozen, paged copy of the whole library to a replica that starts (``snapshot``);
- answers match queries for any client (``match``) and stats (``stats``);
- counts every malformed request by kind and code; none of them touches the library.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections import OrderedDict, deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from slearn.services.engine.journal import Journal
from slearn.shared import schemas as S
from slearn.shared.channels import ChannelLayout
from slearn.shared.goals import GoalSet, flag_goal
from slearn.shared.library import LibraryConfig, SequenceLibrary
from slearn.shared.plans import SELECT_RULES, GoalView, select_plan

log = logging.getLogger("slearn.engine")
MAX_BATCH_EPISODES = 256
"""Most episodes one ingest request may carry."""
MAX_SINCE = 5000
"""Most changes one catch-up reply carries (ask again from its ``to`` while ``more``)."""


@dataclass
class EngineConfig:
    """The Engine's knobs (the library's own rules are in ``library``)."""

    id: str = "main"
    data_dir: str | None = "runs/engine"
    """Journal and snapshots live here; None keeps the library in memory only."""
    snapshot_every: int = 2000
    """Journal records between two snapshots."""
    fsync: bool = True
    """fsync the journal before acknowledging (off only for benchmarks)."""
    history: int = 100_000
    """Library changes kept for replicas that missed some."""
    snapshot_page: int = 500
    """Sequences per page of a snapshot download."""
    dedup: int = 200_000
    """How many recent episode ids are remembered to drop retries."""
    library: LibraryConfig = field(default_factory=LibraryConfig)


class Engine:
    """The library, its journal, the catch-up history and the request handlers."""

    def __init__(self, world: dict[str, Any], config: EngineConfig | None = None):
        self.config = cfg = config or EngineConfig()
        self.world = world
        self.layout = ChannelLayout.from_list(world["layout"])
        self.n_actuators = int(world["n_actuators"])
        self.n_magnitudes = int(world["n_magnitudes"])
        # A World counts executed moves; commands can be up to twice as many, because a careless
        # World holds a command and executes it with the next one (services/world/arm.py).
        self.max_commands = 2 * int(world.get("max_moves", 10))
        self.library = SequenceLibrary(self.layout.size, cfg.library)
        self.history: deque[tuple[int, dict]] = deque(maxlen=cfg.history)
        self.seen: OrderedDict[str, None] = OrderedDict()
        self.errors: dict[str, int] = {}
        self.counts = {"episodes": 0, "duplicates": 0, "batches": 0, "matches": 0, "snapshots_served": 0}
        self.started = time.time()
        self._views: OrderedDict[str, GoalView] = OrderedDict()
        self._frozen: tuple[int, int, list[dict]] | None = None  # version, next_id, encoded adds
        self.default_goals = flag_goal(self.layout.offset("goal")) if "goal" in self.layout else None
        self.journal = Journal(cfg.data_dir, cfg.fsync) if cfg.data_dir else None
        self.library_id = self.journal.library_id() if self.journal else uuid.uuid4().hex
        """The library's identity, kept with its files: replicas resync when it changes."""
        if self.journal:
            self._recover()

    # -- persistence --------------------------------------------------------------------

    def _recover(self) -> None:
        snap, records = self.journal.load()
        if snap is not None:
            if snap.get("layout") != self.layout.to_list():
                raise SystemExit(f"{self.config.data_dir}: the stored library is for another world layout")
            for enc in snap["sequences"]:
                self.library.apply(S.decode_change(enc, self.layout, self.n_actuators, self.n_magnitudes))
            self.library.next_id = max(self.library.next_id, int(snap["next_id"]))
            self.library.version = int(snap["version"])
            for k, v in snap.get("counters", {}).items():
                setattr(self.library.counters, k, int(v))
            for i in snap.get("episode_ids", []):
                self.seen[i] = None
        for rec in records:
            for enc in rec["changes"]:
                self.library.apply(S.decode_change(enc, self.layout, self.n_actuators, self.n_magnitudes))
                self.history.append((self.library.version, enc))
            self.library.counters.episodes += 1
            self._remember(rec["id"])
        self.journal.open_segment(self.library.version)
        if snap is not None or records:
            log.info("recovered %d sequences (version %d): snapshot %s + %d journal records",
                     len(self.library), self.library.version, "yes" if snap else "no", len(records))

    def _snapshot_doc(self) -> dict[str, Any]:
        return {
            "v": S.VERSION,
            "layout": self.layout.to_list(),
            "version": self.library.version,
            "next_id": self.library.next_id,
            "sequences": self._frozen_copy(),
            "counters": vars(self.library.counters),
            "episode_ids": list(self.seen),
        }

    def write_snapshot(self) -> Path | None:
        if not self.journal:
            return None
        path = self.journal.write_snapshot(self._snapshot_doc(), self.library.version)
        log.info("snapshot %s: %d sequences", path.name, len(self.library))
        return path

    def close(self) -> None:
        if self.journal:
            if self.journal.records_since_snapshot:
                self.write_snapshot()
            self.journal.close()

    def _remember(self, episode_id: str) -> None:
        self.seen[episode_id] = None
        while len(self.seen) > self.config.dedup:
            self.seen.popitem(last=False)

    def _error(self, kind: str, err: S.ProtocolError) -> bytes:
        key = f"{kind}.{err.code}"
        self.errors[key] = self.errors.get(key, 0) + 1
        log.warning("rejected %s request: %s", kind, err)
        return S.error_reply(err)

    # -- ingest -------------------------------------------------------------------------

    def ingest_batch(self, payloads: list[bytes]) -> tuple[list[bytes], bytes | None]:
        """Apply a batch of ingest requests; journal and commit; then the replies and the publication.

        A request holds one episode (``"t": "episode"``) or several (``"t": "batch"``); a bad
        episode inside a batch is rejected alone, the others are applied.
        """
        replies: list[bytes] = []
        published: list[dict] = []
        v0 = self.library.version
        for payload in payloads:
            try:
                msg = S.unpack(payload, S.Limit.EPISODE)
                batch = msg.get("t") == "batch"
                items = S.field(msg, "episodes", list) if batch else [msg]
                if batch and not 1 <= len(items) <= MAX_BATCH_EPISODES:
                    raise S.ProtocolError("schema", f"a batch holds 1 to {MAX_BATCH_EPISODES} episodes")
            except S.ProtocolError as e:
                replies.append(self._error("ingest", e))
                continue
            acked, duplicates, rejected = [], [], []
            for item in items:
                try:
                    if not isinstance(item, dict):
                        raise S.ProtocolError("schema", "an episode must be a map")
                    ep_id, episode = S.decode_episode(item, self.layout, self.n_actuators, self.n_magnitudes,
                                                      self.max_commands)
                except S.ProtocolError as e:
                    if not batch:
                        replies.append(self._error("ingest", e))
                        break
                    self._error("ingest", e)
                    rejected.append([item.get("id") if isinstance(item, dict) else None, e.code, e.message])
                    continue
                if ep_id in self.seen:
                    self.counts["duplicates"] += 1
                    duplicates.append(ep_id)
                    continue
                published.extend(self._ingest(ep_id, episode))
                acked.append(ep_id)
            else:
                replies.append(S.pack({"t": "ack", "ids": acked, "duplicates": duplicates, "rejected": rejected,
                                       "version": self.library.version}))
        if self.journal:
            self.journal.commit()  # durable before any acknowledgement leaves
            if self.journal.records_since_snapshot >= self.config.snapshot_every:
                self.write_snapshot()
        self.counts["batches"] += 1
        pub = None
        if published:
            pub = S.pack({"t": "changes", "library": self.library_id, "from": v0, "to": self.library.version,
                          "changes": published})
        return replies, pub

    def _ingest(self, ep_id: str, episode) -> list[dict]:
        changes = [S.encode_change(c, self.layout) for c in self.library.ingest(episode)]
        for i, enc in enumerate(changes):
            self.history.append((self.library.version - len(changes) + 1 + i, enc))
        self._remember(ep_id)
        self.counts["episodes"] += 1
        if self.journal:
            self.journal.append({"id": ep_id, "changes": changes, "version": self.library.version})
        return changes

    # -- queries ------------------------------------------------------------------------

    def since(self, payload: bytes) -> bytes:
        try:
            msg = S.unpack(payload, S.Limit.REQUEST)
            version = S.integer(msg, "version", 0, 2**62)
        except S.ProtocolError as e:
            return self._error("since", e)
        now = self.library.version
        if version > now:
            return self._error("since", S.ProtocolError("schema", f"version {version} is ahead of the library ({now})"))
        if version < now and (not self.history or self.history[0][0] > version + 1):
            return S.pack({"t": "changes", "library": self.library_id, "from": version, "to": now,
                           "snapshot_needed": True, "changes": []})
        changes = [enc for k, enc in self.history if k > version][:MAX_SINCE]
        return S.pack({"t": "changes", "library": self.library_id, "from": version, "to": version + len(changes),
                       "changes": changes, "more": version + len(changes) < now})

    def _frozen_copy(self) -> list[dict]:
        if self._frozen is None or self._frozen[0] != self.library.version:
            snap = self.library.snapshot(packed=True)
            adds = [S.encode_change(a, self.layout) for a in snap["sequences"]]
            self._frozen = (self.library.version, self.library.next_id, adds)
        return self._frozen[2]

    def snapshot(self, payload: bytes) -> bytes:
        """One page of a frozen copy of the library; ask with the same version for the next pages."""
        try:
            msg = S.unpack(payload, S.Limit.REQUEST)
            page = S.integer(msg, "page", 0, 2**31, 0)
            want = S.field(msg, "version", int, None)
        except S.ProtocolError as e:
            return self._error("snapshot", e)
        if want is not None and (self._frozen is None or self._frozen[0] != want):
            return S.pack({"t": "snapshot", "stale": True, "version": self.library.version})
        seqs = self._frozen_copy() if want is None else self._frozen[2]
        size = self.config.snapshot_page
        pages = max(1, -(-len(seqs) // size))
        self.counts["snapshots_served"] += page == 0
        return S.pack({
            "t": "snapshot", "version": self._frozen[0], "next_id": self._frozen[1],
            "page": page, "pages": pages, "sequences": seqs[page * size : (page + 1) * size],
            "world": self.world, "library": self.library_id,
        })

    def _view(self, goals: GoalSet) -> GoalView:
        fp = goals.fingerprint
        view = self._views.pop(fp, None) or GoalView(self.library, goals)
        self._views[fp] = view
        while len(self._views) > 8:
            self._views.popitem(last=False)
        return view

    def match(self, payload: bytes) -> bytes:
        """The best plan for the given most recent state(s) under the given goals."""
        try:
            msg = S.unpack(payload, S.Limit.MATCH)
            raw = S.field(msg, "states", list)
            if not 1 <= len(raw) <= self.library.config.max_length + 1:
                raise S.ProtocolError("schema", "states must hold 1 to N + 1 states, most recent last")
            recent = [S.decode_state(self.layout, s, f"states[{i}]") for i, s in enumerate(raw)]
            goals_raw = S.field(msg, "goals", list, None)
            try:
                goals = GoalSet.from_list(goals_raw, self.layout.size) if goals_raw is not None else self.default_goals
            except ValueError as e:
                raise S.ProtocolError("schema", f"goals: {e}") from None
            if goals is None:
                raise S.ProtocolError("schema", "this world has no goal flag: give goals")
            select = S.field(msg, "select", str, "length")
            if select not in SELECT_RULES:
                raise S.ProtocolError("schema", f"select must be one of {SELECT_RULES}")
            threshold = S.number(msg, "threshold", self.library.config.threshold, 1.0, self.library.config.threshold)
        except S.ProtocolError as e:
            return self._error("match", e)
        self.counts["matches"] += 1
        plan = select_plan(self.library, self._view(goals), recent, select, history=len(recent), threshold=threshold)
        body = None
        if plan is not None:
            body = {"seq_id": plan.seq_id, "offset": plan.offset, "commands": S.encode_command(plan.commands.reshape(-1)),
                    "expected": plan.expected, "similarity": plan.similarity, "weight": plan.weight}
        return S.pack({"t": "plan", "plan": body, "candidates": plan.candidates if plan else 0,
                       "version": self.library.version})

    def stats_dict(self) -> dict[str, Any]:
        return {
            "engine": self.config.id,
            "library_id": self.library_id,
            "uptime_s": round(time.time() - self.started, 1),
            "library": self.library.stats(),
            "requests": dict(self.counts),
            "errors": dict(self.errors),
            "errors_total": sum(self.errors.values()),
            "world": self.world,
            "config": {k: v for k, v in asdict(self.config).items() if k != "library"},
            "library_config": asdict(self.config.library),
        }

    def stats(self, payload: bytes) -> bytes:
        try:
            S.unpack(payload, S.Limit.REQUEST)
        except S.ProtocolError as e:
            return self._error("stats", e)
        return S.pack({"t": "stats", **self.stats_dict()})

