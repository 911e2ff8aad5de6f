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
- runs the pool's curriculum, Eq. 2 over every World's moves in the order their episodes
  are ingested, journaled with them (``curriculum``; docs/design.md says why here);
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

import numpy as np

from slearn.services.engine.epochs import Epochs
from slearn.services.engine.frames import unpack_body
from slearn.services.engine.storage import Storage
from slearn.shared import schemas as S
from slearn.shared.channels import ChannelLayout, WireStates
from slearn.shared.curriculum import Curriculum, CurriculumConfig
from slearn.shared.goals import GoalSet, flag_goal
from slearn.shared.index import background_index
from slearn.shared.library import LibraryConfig, SequenceLibrary
from slearn.shared.plans import SELECT_RULES, GoalView, select_plan

log = logging.getLogger("slearn.engine")
MAX_BATCH_EPISODES = 256
"""Most episodes one ingest request may carry."""
MAX_SINCE = 5000
"""Most changes one catch-up reply carries (ask again from its ``to`` while ``more``)."""
_WEIGHTS = ("weight", "successes", "failures")
"""The fields of a sequence's add that change while it is stored (set anew in every frozen copy)."""


@dataclass
class EngineConfig:
    """The Engine's knobs (the library's own rules are in ``library``)."""

    id: str = "main"
    data_dir: str | None = "runs/engine"
    """Journal and snapshots live here; None keeps the library in memory only."""
    snapshot_every: int = 2000
    """Journal records between two snapshots, at least."""
    snapshot_journal_ratio: float = 1.0
    """A snapshot is also not due before the journal written since the last one is this many
    times that snapshot's size: writing snapshots then costs at most as many bytes as the
    journal, however large the library grows, and a restart reads at most as much journal as
    snapshot (0: every ``snapshot_every`` records)."""
    fsync: bool = True
    """fsync the journal before acknowledging (off only for benchmarks)."""
    history: int = 100_000
    """Library changes kept for replicas that missed some."""
    snapshot_page: int = 500
    """Sequences per page of a snapshot download."""
    dedup: int = 200_000
    """How many recent episode ids are remembered to drop retries."""
    storage_retry_s: float = 5.0
    """Seconds between two tries of a journal or snapshot write that failed (a full disk)."""
    library: LibraryConfig = field(default_factory=LibraryConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    """Eq. 2 of the pool's curriculum (the [curriculum] settings every service shares)."""


class Engine:
    """The library, its journal, the catch-up history and the request handlers."""

    def __init__(self, world: dict[str, Any], config: EngineConfig | None = None, background_snapshots: bool = False):
        """``background_snapshots``: a thread of their own writes the snapshots' files, and the
        caller's :meth:`tick` takes them (the service's mode); off, a due snapshot is written
        within the ingest batch that made it due."""
        self.config = cfg = config or EngineConfig()
        self.world = world
        self.layout = ChannelLayout.from_list(world["layout"])
        self.n_actuators = int(world["n_actuators"])
        self.n_magnitudes = int(world["n_magnitudes"])
        # A World counts executed moves; commands can be up to twice as many, because a careless
        # World holds a command and executes it with the next one (services/world/arm.py).
        self.max_commands = 2 * int(world.get("max_moves", 10))
        self.library = SequenceLibrary(self.layout.size, cfg.library, index_factory=background_index)
        self.curriculum = Curriculum(cfg.curriculum)
        """The pool's Eq. 2: one update per move of every ingested episode, in ingest order."""
        self.history: deque[tuple[int, dict]] = deque(maxlen=cfg.history)
        self.seen: OrderedDict[str, None] = OrderedDict()
        self.errors: dict[str, int] = {}
        self.counts = {"episodes": 0, "duplicates": 0, "batches": 0, "matches": 0, "snapshots_served": 0}
        self.started = time.time()
        self._views: OrderedDict[str, GoalView] = OrderedDict()
        self._frozen: tuple[int, int, list[tuple[bytes, bytes, bytes]]] | None = None  # version, next_id, items
        self._encoded: dict[int, dict | tuple[int, bytes]] = {}
        """Each sequence of the last frozen copy (and each trail ingested packed since) as the
        add that rebuilds it, encoded (a trail ingested since) or packed without its weight
        fields (``schemas.packed_map``): the next copy encodes and packs only the others, and
        adds the weights of the moment."""
        self._tails: dict[tuple, bytes] = {}  # the weight fields packed, per (weight, successes, failures)
        self.default_goals = flag_goal(self.layout.offset("goal")) if "goal" in self.layout else None
        self.epochs = Epochs()
        """The library's history: replicas whose (epoch, version) it does not hold reload."""
        self.storage = (Storage(cfg, self.layout, self.n_actuators, self.n_magnitudes, background_snapshots)
                        if cfg.data_dir else None)
        self.library_id = self.storage.library_id if self.storage else uuid.uuid4().hex
        """The library's identity, kept with its files: replicas resync when it changes."""
        if self.storage:
            state, snapshot_now = self.storage.recover()
            self._install(state)
            self.epochs = self.storage.epochs
            for key, found in (("journal.lost", state.lost_records),
                               ("journal.damaged", len(self.storage.status["damaged_files"]))):
                if found:
                    self.errors[key] = found
            if snapshot_now:
                self.write_snapshot()  # so the damage is not found, and a new epoch opened, on every start
        else:
            self.epochs.begin(0)

    # -- persistence (services/engine/storage.py: durable, then visible) -------------------

    def _install(self, state) -> None:
        self.library, self.seen, self.history = state.library, state.seen, state.history
        self.curriculum = state.curriculum
        self._views.clear()
        self._frozen, self._encoded = None, {}

    def tick(self) -> None:
        """Called by the service every few hundred ms: retry failed storage, finish a snapshot
        written in the background, take a due one."""
        if self.storage:
            self.storage.retry()
            self.storage.snapshot_poll()
            if self.storage.snapshot_due():
                self.write_snapshot()

    def _snapshot_doc(self) -> dict[str, Any]:
        return {
            "v": S.VERSION,
            "layout": self.layout.to_list(),
            "version": self.library.version,
            "next_id": self.library.next_id,
            "sequences": S.Packed(self._frozen_copy()),
            "counters": vars(self.library.counters),
            "episode_ids": list(self.seen),
            "curriculum": self.curriculum.state(),
        }

    def write_snapshot(self) -> Path | None:
        """Snapshot the committed library (None when there is no folder, the write failed, or it
        is being written in the background)."""
        return self.storage.snapshot(self._snapshot_doc()) if self.storage else None

    def close(self, save: bool = True) -> bool:
        """Commit, snapshot (when ``save`` and the disk allows), release the folder; whether all is saved."""
        return self.storage.close(self._snapshot_doc if save else None) if self.storage else False

    def _remember(self, episode_id: str) -> None:
        self.seen[episode_id] = None
        while len(self.seen) > self.config.dedup:
            self.seen.popitem(last=False)

    def _error(self, kind: str, err: S.ProtocolError, quiet: bool = False) -> bytes:
        key = f"{kind}.{err.code}"
        self.errors[key] = self.errors.get(key, 0) + 1
        (log.debug if quiet else log.warning)("rejected %s request: %s", kind, err)
        return S.error_reply(err)

    # -- ingest -------------------------------------------------------------------------

    def ingest_batch(self, payloads: list[bytes]) -> tuple[list[bytes], bytes | None]:
        """Apply a batch of ingest requests, commit it to the journal; then the replies and the publication.

        A request holds one episode (``"t": "episode"``) or several (``"t": "batch"``); a bad
        episode inside a batch is rejected alone, the others are applied. Nothing of the
        batch is answered, published or served before its journal records are durable; when
        the write fails every request gets ``storage`` and memory goes back to the disk's state.
        """
        if self.storage and not self.storage.ok:
            why = S.ProtocolError("storage", f"the engine cannot write its journal ({self.storage.status['error']}); "
                                  "send it again later")
            return [self._error("ingest", why, quiet=True) for _ in payloads], None
        v0 = self.library.version
        try:
            replies, published = self._apply_requests(payloads)
            if self.storage:
                self.storage.commit()  # durable before any acknowledgement leaves
        except OSError as e:
            self._install(self.storage.failed(e))
            return self.ingest_batch(payloads)
        except Exception:
            if self.storage:  # a bug mid-batch: its half-applied changes go with it
                self._install(self.storage.rolled_back())
            raise
        self.counts["batches"] += 1
        if self.storage and not self.storage.background and self.storage.snapshot_due():
            # (in the background mode the service's tick takes it, once the replies are sent)
            self.write_snapshot()
        pub = None
        if published:
            pub = S.pack({"t": "changes", "library": self.library_id, "epoch": self.epochs.current, "from": v0,
                          "to": self.library.version, "changes": published})
        return replies, pub

    def _apply_requests(self, payloads: list[bytes]) -> tuple[list[bytes], list[dict]]:
        replies: list[bytes] = []
        published: list[dict] = []
        for payload in payloads:
            try:
                msg = S.unpack(payload, S.Limit.EPISODE, "episode", "batch")
                batch = msg["t"] == "batch"
                items = S.field(msg, "episodes", list) if batch else [msg]
                if batch and not 1 <= len(items) <= MAX_BATCH_EPISODES:
                    raise S.ProtocolError("schema", f"a batch holds 1 to {MAX_BATCH_EPISODES} episodes")
            except S.ProtocolError as e:
                replies.append(self._error("ingest", e))
                continue
            acked, duplicates, rejected = [], [], []
            decoded = S.decode_episodes(items, self.layout, self.n_actuators, self.n_magnitudes, self.max_commands)
            for item, result in zip(items, decoded):
                try:
                    if isinstance(result, S.ProtocolError):
                        raise result
                    ep_id, episode = result
                    self._check_plans(episode)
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
                                       "version": self.library.version, "epoch": self.epochs.current}))
        return replies, published

    def _check_plans(self, episode) -> None:
        """Refuse plans that this library cannot have given: a sequence id it never allocated, or
        a position and horizon past the end of the sequence. A plan of a sequence removed since
        (ids are never reused) is the Planner's honest news: the library counts it as stale."""
        for i, po in enumerate(episode.plans):
            if po.seq_id >= self.library.next_id:
                raise S.ProtocolError("schema", f"plans[{i}] names sequence {po.seq_id}, which this library never "
                                      f"held (its ids run below {self.library.next_id})")
            seq = self.library.sequences.get(po.seq_id)
            if seq is not None and po.offset + po.expected > len(seq.commands):
                raise S.ProtocolError("schema", f"plans[{i}]: offset {po.offset} + expected {po.expected} runs past "
                                      f"the {len(seq.commands)} commands of sequence {po.seq_id}")

    def _ingest(self, ep_id: str, episode) -> list[dict]:
        made = self.library.ingest(episode)
        changes = [S.encode_change(c, self.layout) for c in made]
        for i, (change, enc) in enumerate(zip(made, changes)):
            self.history.append((self.library.version - len(changes) + 1 + i, enc))
            if (change["op"] == "add" and change["id"] in self.library.sequences
                    and isinstance(change["states"], WireStates) and change["states"].packed_rows() is not None):
                # add_of's fields in its order, the states as the index holds them: this
                # encoding is the sequence's in the frozen copy, as a recovered Engine makes it.
                self._encoded[change["id"]] = enc
        self._remember(ep_id)
        self.counts["episodes"] += 1
        moves = len(episode.states) - 1
        self.curriculum.update_episode(moves, episode.goal_reached)
        if self.storage:
            self.storage.append({"t": "episode", "id": ep_id, "changes": changes, "version": self.library.version,
                                 "moves": moves, "goal": bool(episode.goal_reached)})
        return changes

    # -- queries ------------------------------------------------------------------------

    def since(self, payload: bytes) -> bytes:
        """The changes after a replica's (epoch, version), or ``snapshot_needed`` when it must reload."""
        try:
            msg = S.unpack(payload, S.Limit.REQUEST, "since")
            version = S.integer(msg, "version", 0, 2**62)
            epoch = S.field(msg, "epoch", str, None)
        except S.ProtocolError as e:
            return self._error("since", e)
        now = self.library.version
        head = {"t": "changes", "library": self.library_id, "epoch": self.epochs.current, "from": version}
        if (version > now or (epoch is not None and not self.epochs.holds(epoch, version, now))
                or (version < now and (not self.history or self.history[0][0] > version + 1))):
            return S.pack({**head, "to": now, "snapshot_needed": True, "changes": []})
        changes = [enc for k, enc in self.history if k > version][:MAX_SINCE]
        return S.pack({**head, "to": version + len(changes), "changes": changes, "more": version + len(changes) < now})

    def _frozen_copy(self) -> list[tuple[bytes, bytes, bytes]]:
        """Every sequence, in id order, as the add change that rebuilds it with the weights of
        the moment, packed: (map head, the add's other fields, the weight fields), cached per
        library version. Each sequence's add is packed once in its life; a copy packs only the
        weight fields, and the snapshot file and pages take the add by reference."""
        if self._frozen is None or self._frozen[0] != self.library.version:
            lib, rows, encoded, items = self.library, None, {}, []
            tails = self._tails if len(self._tails) <= 4096 else {}
            for seq_id in sorted(lib.sequences):
                seq, enc = lib.sequences[seq_id], self._encoded.get(seq_id)
                if enc is None:  # new since the last copy: its states packed, as the index holds them
                    rows = lib.index.packed_rows() if rows is None else rows
                    enc = S.encode_change(lib.add_of(seq, rows), self.layout)
                if isinstance(enc, dict):
                    enc = S.packed_map({k: v for k, v in enc.items() if k not in _WEIGHTS})
                encoded[seq_id] = enc
                key = (seq.weight, seq.successes, seq.failures)
                tail = tails.get(key)
                if tail is None:
                    tail = tails[key] = S.packed_map(dict(zip(_WEIGHTS, (float(seq.weight), *key[1:]))))[1]
                items.append((S.map_head(enc[0] + len(_WEIGHTS)), enc[1], tail))
            self._frozen, self._encoded, self._tails = (lib.version, lib.next_id, items), encoded, tails
        return self._frozen[2]

    def sequences(self) -> list[dict]:
        """Every sequence as the add that rebuilds it with the weights of the moment, in id
        order: what a snapshot and its pages hold, unpacked (to compare libraries)."""
        return [unpack_body(b"".join(item)) for item in self._frozen_copy()]

    def snapshot(self, payload: bytes) -> bytes:
        """One page of a frozen copy of the library; ask with the same version for the next pages."""
        try:
            msg = S.unpack(payload, S.Limit.REQUEST, "snapshot")
            page = S.integer(msg, "page", 0, 2**31, 0)
            want = S.field(msg, "version", int, None)
        except S.ProtocolError as e:
            return self._error("snapshot", e)
        if want is not None and (self._frozen is None or self._frozen[0] != want):
            return S.pack({"t": "snapshot", "stale": True, "version": self.library.version})
        seqs = self._frozen_copy() if want is None else self._frozen[2]
        size = self.config.snapshot_page
        pages = max(1, -(-len(seqs) // size))
        if page >= pages:
            return self._error("snapshot", S.ProtocolError(
                "schema", f"page {page} is past the last page of version {self._frozen[0]} (pages 0 to {pages - 1})"))
        self.counts["snapshots_served"] += page == 0
        return b"".join(S.pack_parts({
            "v": S.VERSION, "t": "snapshot", "version": self._frozen[0], "next_id": self._frozen[1],
            "page": page, "pages": pages, "sequences": S.Packed(seqs[page * size : (page + 1) * size]),
            "world": self.world, "library": self.library_id, "epoch": self.epochs.current,
        }))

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
            msg = S.unpack(payload, S.Limit.MATCH, "match")
            raw = S.field(msg, "states", (list, bytes))
            if not 1 <= S.states_count(self.layout, raw) <= self.library.config.max_length + 1:
                raise S.ProtocolError("schema", "states must hold 1 to N + 1 states, most recent last")
            recent = list(S.decode_states(self.layout, raw))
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
            "epoch": self.epochs.current,
            "storage": self.storage.stats() if self.storage else None,
            "uptime_s": round(time.time() - self.started, 1),
            "library": self.library.stats(),
            "requests": dict(self.counts),
            "errors": dict(self.errors),
            "errors_total": sum(self.errors.values()),
            "curriculum": self.curriculum_dict(),
            "world": self.world,
            "config": {k: v for k, v in asdict(self.config).items() if k != "library"},
            "library_config": asdict(self.config.library),
        }

    def curriculum_dict(self) -> dict[str, Any]:
        """The pool's curriculum: p, n_s of the last window, moves counted."""
        c = self.curriculum
        return {"p": c.p, "n_s": c.n_s, "moves": c.moves}

    def curriculum_message(self) -> bytes:
        """The publication on ``engine/<id>/curriculum`` (planners draw every start from its p)."""
        return S.pack({"t": "curriculum", "engine": self.config.id, **self.curriculum_dict()})

    def stats(self, payload: bytes) -> bytes:
        try:
            S.unpack(payload, S.Limit.REQUEST, "stats")
        except S.ProtocolError as e:
            return self._error("stats", e)
        return S.pack({"t": "stats", **self.stats_dict()})

