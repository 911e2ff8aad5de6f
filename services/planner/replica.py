"""A Planner's local replica of the Engine's library, so that a move never waits on the Engine.

The Planner matches against this replica on every move; the Engine, the only writer,
publishes every change with the library version before and after it. The replica

- starts from a paged snapshot (``engine/<id>/snapshot``), buffering the changes that
  arrive meanwhile and applying those newer than the snapshot;
- applies each published batch whose ``from`` equals its version, skips what it has, and
  on a gap asks for the missing changes (``engine/<id>/since``), falling back to a fresh
  snapshot when the Engine no longer holds them or its version went backwards;
- on a batch of another epoch (the Engine restarted, lost data, or was restored from an
  older copy: services/engine/epochs.py) asks ``since`` with its own epoch and version: the
  Engine answers the changes when the replica's history is a prefix of its own (the replica
  then takes on the new epoch), else ``snapshot_needed`` and the replica reloads.

It is driven from the Planner's main thread: Zenoh callbacks only enqueue the payloads.
"""

from __future__ import annotations

import logging
from typing import Any

from slearn.services.client.client import ProtocolClient
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.channels import ChannelLayout
from slearn.shared.index import background_index
from slearn.shared.library import LibraryConfig, SequenceLibrary

log = logging.getLogger("slearn.planner.replica")
MAX_BUFFER = 10_000


class LibraryReplica:
    """A SequenceLibrary kept equal to the Engine's by replaying its changes."""

    def __init__(self, world: dict[str, Any], session, ns: str, engine_id: str = keys.DEFAULT_ENGINE,
                 config: LibraryConfig | None = None, timeout: float = 5.0):
        self.world = world
        self.layout = ChannelLayout.from_list(world["layout"])
        self.n_actuators, self.n_magnitudes = int(world["n_actuators"]), int(world["n_magnitudes"])
        self.config = config or LibraryConfig()
        self.engine = ProtocolClient(session, ns, engine_id, timeout)
        self.since_key = keys.key(ns, keys.ENGINE_SINCE, engine_id)
        self.library = SequenceLibrary(self.layout.size, self.config, index_factory=background_index)
        self.synced = False
        self.library_id: str | None = None
        """The Engine's library identity: a new one (data lost, another engine) forces a resync."""
        self.epoch: str | None = None
        """The Engine's epoch this replica's history belongs to (docs/protocol.md)."""
        self.generation = 0
        """Bumped on every snapshot load: holders of ``library`` must pick up the new object."""
        self.buffer: list[dict] = []
        self.counts = {"snapshots": 0, "batches": 0, "changes": 0, "gaps": 0, "resyncs": 0, "bad": 0, "epochs": 0}

    def _decode(self, enc) -> dict:
        return S.decode_change(enc, self.layout, self.n_actuators, self.n_magnitudes)

    # -- requests to the engine (blocking; never from a Zenoh callback) ------------------

    def sync(self) -> bool:
        """Load a snapshot (all pages of one frozen version); True when in sync."""
        try:
            snap = self.engine.snapshot(tries=1)
            if snap.get("world", {}).get("layout") != self.world["layout"]:
                raise SystemExit("the engine stores another world layout than this planner's worlds")
            lib = SequenceLibrary.from_snapshot(
                S.decode_snapshot(snap, self.layout, self.n_actuators, self.n_magnitudes), self.layout.size, self.config,
                index_factory=background_index)
        except (RuntimeError, S.ProtocolError) as e:
            log.info("no snapshot this time: %s", e)
            return False
        self.library = lib
        self.library_id = snap.get("library")
        self.epoch = snap.get("epoch")
        self.generation += 1
        self.synced = True
        self.counts["snapshots"] += 1
        buffered, self.buffer = self.buffer, []
        for msg in buffered:
            self._apply_batch(msg)
        log.info("replica synced: %d sequences at version %d", len(lib), lib.version)
        return True

    # -- published changes -------------------------------------------------------------

    def _valid_batch(self, msg: dict) -> bool:
        """Whether a change batch or catch-up reply has its versions and changes (else counted)."""
        try:
            S.integer(msg, "from", 0, 2**62)
            S.integer(msg, "to", 0, 2**62)
            S.field(msg, "changes", list)
            return True
        except S.ProtocolError as e:
            self.counts["bad"] += 1
            log.warning("bad library change batch: %s", e)
            return False

    def on_changes(self, payload: bytes) -> None:
        try:
            msg = S.unpack(payload, S.Limit.CHANGES, "changes")
        except S.ProtocolError as e:
            self.counts["bad"] += 1
            log.warning("bad library change batch: %s", e)
            return
        if not self._valid_batch(msg):
            return
        if not self.synced:
            self.buffer = (self.buffer + [msg])[-MAX_BUFFER:]
            return
        self._apply_batch(msg)

    def _apply_batch(self, msg: dict) -> None:
        v0, v1, changes = int(msg["from"]), int(msg["to"]), msg["changes"]
        if v1 - v0 != len(changes):
            self.counts["bad"] += 1
            return
        if msg.get("library") != self.library_id:
            self._resync("the engine serves another library now")
            return
        if msg.get("epoch") != self.epoch:
            self.counts["epochs"] += 1
            if not self.catch_up() or msg.get("epoch") != self.epoch:
                return  # no engine to ask, or another epoch again: the next batch or question settles it
        if v1 <= self.library.version:
            return  # already have it
        if v0 > self.library.version:
            self.counts["gaps"] += 1
            if not self.catch_up() or v1 <= self.library.version:
                return
        lib = self.library
        for enc in changes[lib.version - v0 :]:
            lib.apply(self._decode(enc))
            self.counts["changes"] += 1
        self.counts["batches"] += 1

    def catch_up(self) -> bool:
        """Ask for the changes after our version until none are left (blocking)."""
        while True:
            try:
                reply = self.engine.since(self.library.version, self.epoch)
            except (RuntimeError, S.ProtocolError) as e:
                log.info("no catch-up this time: %s", e)
                return False  # no engine right now: keep what we have, ask again later
            step = self.apply_since(reply)
            if step != "more":
                return step == "done"

    def since_request(self) -> dict:
        return self.engine.since_request(self.library.version, self.epoch)

    def apply_since_async(self, reply: dict) -> bool:
        """Apply a catch-up reply that may be older than our version; False when it resynced."""
        if reply.get("snapshot_needed"):
            self._resync("the engine no longer holds the missing changes")
            return False
        if not self._valid_batch(reply):
            return False
        generation = self.generation
        self._apply_batch(reply)
        return self.generation == generation

    def apply_since(self, reply: dict) -> str:
        """Apply one catch-up reply: "done", "more" (ask again) or "resynced"/"failed"."""
        if reply.get("snapshot_needed"):
            return "resynced" if self._resync("the engine no longer holds the missing changes") else "failed"
        if not self._valid_batch(reply):
            return "failed"
        if reply.get("library") != self.library_id or reply.get("from") != self.library.version:
            return "resynced" if self._resync("catch-up answered from another version") else "failed"
        self.epoch = reply.get("epoch")  # asked with our epoch: the engine holds our history in its own
        for enc in reply["changes"]:
            self.library.apply(self._decode(enc))
            self.counts["changes"] += 1
        return "more" if reply.get("more") else "done"

    def _resync(self, why: str) -> bool:
        log.warning("replica resync: %s", why)
        self.counts["resyncs"] += 1
        self.synced = False
        return self.sync()
