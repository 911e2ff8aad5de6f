"""The S-Learning Engine's library kept on disk (section II.A.4): recovery, commits, a failing disk.

Write-ahead, in this order (docs/operations.md shows what an operator sees at each fault):

1. A batch of episodes is applied to the library in memory and each episode's changes are
   appended to the journal's buffer. Nothing of it is visible yet: the Engine's one worker
   thread answers no query, sends no reply and publishes nothing until step 2 is done.
2. The journal writes the buffer and fsyncs it (:meth:`Storage.commit`).
3. Only then are the episodes acknowledged and their changes published.

When step 2 fails (a full disk, an I/O error), nothing of the batch was acknowledged: its
buffered records are dropped, the segment cut back to its last commit, and the library in
memory rebuilt from the folder (:meth:`Storage.failed`), so memory is again exactly what is
durable; every ingest request is then answered ``storage`` (a planner keeps its episodes and
sends them again) while reads are served, and every ``storage_retry_s`` a probe write decides
whether the disk takes data again. Rebuilding costs a recovery, which is rare, and it keeps
one code path, the library's own rules, for every change (no undo log to get wrong).

Recovery (:func:`rebuild`) replays the newest snapshot that verifies and every intact record
after it. Records after a loss are replayed too (each is a proven-intact acknowledged
episode), but from the first loss on the versions no longer match what replicas saw, so the
run's epoch starts at the version right before it (services/engine/epochs.py).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from slearn.services.engine.epochs import Epochs
from slearn.services.engine.journal import Journal, Stored
from slearn.shared import schemas as S
from slearn.shared.curriculum import Curriculum
from slearn.shared.index import background_index
from slearn.shared.library import SequenceLibrary

log = logging.getLogger("slearn.engine")


@dataclass
class Rebuilt:
    """The Engine's state as the folder holds it."""

    library: SequenceLibrary
    seen: OrderedDict
    history: deque
    epochs: Epochs
    good_version: int | None = None
    """The version before the first lost record (None: nothing lost)."""
    lost_records: int = 0
    """Acknowledged records that could not be read back (at least 1 where the count is unknown)."""
    lost_ids: list[str] = field(default_factory=list)
    curriculum: Curriculum = field(default_factory=Curriculum)
    """The pool's Eq. 2 after the snapshot's state and every replayed episode's moves."""


def rebuild(stored: Stored, layout, n_actuators: int, n_magnitudes: int, config) -> Rebuilt:
    """Replay the snapshot and the intact records of ``stored`` (config: the EngineConfig)."""
    snap = stored.snapshot
    if snap is None:
        lib = SequenceLibrary(layout.size, config.library, index_factory=background_index)
    else:
        if snap.get("layout") != layout.to_list():
            raise SystemExit(f"{config.data_dir}: the stored library is for another world layout")
        lib = SequenceLibrary.from_snapshot(S.decode_snapshot(snap, layout, n_actuators, n_magnitudes), layout.size,
                                            config.library, index_factory=background_index)
    out = Rebuilt(lib, OrderedDict(), deque(maxlen=config.history), Epochs())
    if snap is not None:
        for i in snap.get("episode_ids", []):
            out.seen[i] = None
        out.epochs = Epochs(snap.get("epochs", []))
    out.curriculum = restore_curriculum(snap, config.curriculum)
    first_lost = stored.first_lost
    for rec in stored.records:
        if first_lost is not None and out.good_version is None and rec["n"] > first_lost:
            out.good_version = lib.version
        if rec.get("t") == "epoch":
            if out.good_version is None:  # an epoch after a loss describes a history that is gone
                out.epochs.add(str(rec["epoch"]), int(rec["start"]))
            continue
        before = lib.version
        try:
            changes = [S.decode_change(enc, layout, n_actuators, n_magnitudes) for enc in rec["changes"]]
            if any(c["op"] == "add" and c["id"] < lib.next_id for c in changes):
                raise S.ProtocolError("schema", "it adds a sequence id already used")
        except (S.ProtocolError, KeyError, TypeError) as e:
            log.error("journal record %d (episode %s) is intact but cannot be applied: %s", rec["n"], rec.get("id"), e)
            out.lost_records += 1
            out.lost_ids.append(str(rec.get("id")))
            out.good_version = before if out.good_version is None else out.good_version
            continue
        for enc, change in zip(rec["changes"], changes):
            lib.apply(change)
            out.history.append((lib.version, enc))
        lib.counters.episodes += 1
        out.seen[rec["id"]] = None
        if isinstance(rec.get("moves"), int) and rec["moves"] >= 0:  # records written before the pool's curriculum lack it
            out.curriculum.update_episode(rec["moves"], rec.get("goal") is True)
        if out.good_version is None and lib.version != rec.get("version"):
            log.error("journal record %d ends at version %d, not %s: the history differs from here",
                      rec["n"], lib.version, rec.get("version"))
            out.good_version = before
    while len(out.seen) > config.dedup:
        out.seen.popitem(last=False)
    if first_lost is not None and out.good_version is None:
        out.good_version = lib.version  # the loss is at the end
    out.lost_records += sum((b - a) if b is not None else 1 for a, b in stored.lost)
    out.lost_ids = [i for i in stored.lost_ids if i not in out.seen] + out.lost_ids
    return out


def restore_curriculum(snap: dict | None, config) -> Curriculum:
    """The pool's curriculum a snapshot holds; a fresh one when it holds none or a malformed one."""
    try:
        return Curriculum.restore(config, None if snap is None else snap.get("curriculum"))
    except ValueError as e:
        log.error("the snapshot's curriculum is unreadable (%s): the pool's p starts again at %s", e,
                  config.p_start)
        return Curriculum(config)


class Storage:
    """The Engine's journal and snapshots, its epochs, and what to do when the disk fails."""

    def __init__(self, config, layout, n_actuators: int, n_magnitudes: int, background: bool = False):
        self.config = config
        self.background = background
        """Snapshots are written by a thread of their own (the service's mode): the writer
        thread only packs them. Off, :meth:`snapshot` writes the file before it returns."""
        self._writing = None  # (SnapshotWrite, its thread) while one is being written
        self._decode = (layout, n_actuators, n_magnitudes)
        self.journal = Journal(config.data_dir, config.fsync)
        self.journal.lock()
        self.library_id = self.journal.library_id()
        self.epochs = Epochs()
        self.status: dict[str, Any] = {"ok": True, "error": None, "failures": 0, "retries": 0,
                                       "snapshot_failures": 0, "lost_records": 0, "lost_episode_ids": [],
                                       "damaged_files": [], "quarantined": [], "unfinished_tails": 0}
        """What `stats` shows under ``storage``; ``ok`` False while ingest is refused."""
        self._retry_at = self._snapshot_retry_at = 0.0
        self._to_quarantine: list[Path] = []
        self._epoch_record: dict = {}
        self._epoch_lsn = -1

    @property
    def ok(self) -> bool:
        return self.status["ok"]

    def _load(self, stored: Stored) -> Rebuilt:
        return rebuild(stored, *self._decode, self.config)

    def recover(self) -> tuple[Rebuilt, bool]:
        """The state the folder holds, this run's epoch opened; and whether to snapshot at once (damage)."""
        stored = self.journal.read()
        state = self._load(stored)
        self.epochs = state.epochs
        st = self.status
        st["unfinished_tails"] = len(stored.unfinished)
        if stored.unfinished:
            log.warning("journal %s: an unfinished last record (a crash while writing it; never acknowledged) "
                        "is ignored", ", ".join(stored.unfinished))
        self._to_quarantine = list(stored.damaged)
        damaged = bool(state.lost_records or stored.damaged)
        if damaged:
            st["lost_records"], st["lost_episode_ids"] = state.lost_records, state.lost_ids[:100]
            st["damaged_files"] = [p.name for p in stored.damaged]
            ids = f"episode ids {', '.join(state.lost_ids)}" if state.lost_ids else "their episode ids are unreadable"
            names = ", ".join(p.name for p in stored.damaged) or "none"
            if state.lost_records:
                log.error("DATA LOST: %d acknowledged journal record(s) could not be read back (%s); damaged: %s "
                          "(copies in %s); replicas that saw a lost change will reload the library",
                          state.lost_records, ids, names, self.journal.dir / "quarantine")
            else:  # the damage was in bytes another file also holds: nothing is gone
                log.error("damaged: %s (copies in %s); every acknowledged record was read back from the other files",
                          names, self.journal.dir / "quarantine")
        start = state.good_version if state.good_version is not None else state.library.version
        epoch = self.epochs.begin(start)
        self.journal.start(stored)
        self._epoch_record = {"t": "epoch", "epoch": epoch, "start": start, "version": state.library.version}
        self._epoch_lsn = self.journal.append(self._epoch_record)
        try:
            self._quarantine()
            self.journal.commit()
        except OSError as e:
            self.failed(e, reload=False)
        if stored.snapshot is not None or stored.records:
            log.info("recovered %d sequences (version %d, epoch %s from %d): snapshot %s + %d journal records",
                     len(state.library), state.library.version, epoch, start, "yes" if stored.snapshot else "no",
                     len(stored.records))
        return state, damaged and self.ok

    def _quarantine(self) -> None:
        while self._to_quarantine:
            path = self._to_quarantine[0]
            if path.exists():
                dest = self.journal.quarantine(path, move=path.suffix == ".snap")
                self.status["quarantined"].append(dest.name)
                log.error("damaged %s: a copy is kept as %s", path.name, dest)
            self._to_quarantine.pop(0)

    def append(self, record: dict) -> None:
        self.journal.append(record)

    def commit(self) -> None:
        """Make every appended record durable; OSError when the disk refuses (then call :meth:`failed`)."""
        self.journal.commit()

    def failed(self, err: OSError, reload: bool = True) -> Rebuilt | None:
        """A write failed: forget what it held, refuse ingest until a retry succeeds; the disk's state."""
        st = self.status
        if st["ok"]:
            log.error("STORAGE FAILED (%s: %s): refusing episodes (code 'storage'; planners keep them and send "
                      "them again) and serving reads; retrying every %.0f s", type(err).__name__, err,
                      self.config.storage_retry_s)
        st.update(ok=False, error=f"{type(err).__name__}: {err}", failures=st["failures"] + 1)
        self._retry_at = time.monotonic() + self.config.storage_retry_s
        return self.rolled_back() if reload else None

    def rolled_back(self) -> Rebuilt:
        """Drop the records not committed and read the committed state back (a failed write, a bug mid-batch)."""
        self.journal.discard()
        if self.journal.committed_lsn <= self._epoch_lsn:  # this run's epoch is not on disk yet
            self._epoch_lsn = self.journal.append(self._epoch_record)
        try:
            stored = self.journal.read()
        except OSError as e:  # memory holds changes the disk does not: only a restart is safe now
            log.critical("STORAGE: cannot read the folder back (%s); exiting so a restart recovers from disk", e)
            os._exit(70)
        if stored.lost or stored.damaged or stored.next_lsn != self.journal.committed_lsn:
            self.status.update(ok=False, fatal=True,
                               error="the data folder no longer holds what this engine wrote: restart the engine")
            log.error("STORAGE: %s", self.status["error"])
        return self._load(stored)

    def retry(self) -> None:
        """After a failure: once ``storage_retry_s`` passed, probe the disk; accept ingest again if it takes data."""
        now = time.monotonic()
        if self.ok or self.status.get("fatal") or now < self._retry_at:
            return
        try:
            self.journal.probe()
            self._quarantine()
            self.journal.commit()
        except OSError as e:
            self.status["retries"] += 1
            self.status["error"] = f"{type(e).__name__}: {e}"
            self._retry_at = now + self.config.storage_retry_s
            return
        self.status.update(ok=True, error=None)
        log.warning("storage is writable again: accepting episodes")

    def snapshot_due(self) -> bool:
        j = self.journal
        return (self.ok and self._writing is None and j.records_since_snapshot >= self.config.snapshot_every
                and j.bytes_since_snapshot >= self.config.snapshot_journal_ratio * j.snapshot_bytes
                and time.monotonic() >= self._snapshot_retry_at)

    def snapshot(self, doc: dict, wait: bool = False) -> Path | None:
        """Snapshot the committed library; a failure is logged and retried later (the journal holds it all).

        ``doc`` is packed here; in the background mode (unless ``wait``) the file is then written
        by a thread of its own and this returns None at once (:meth:`snapshot_poll` finishes it)."""
        try:
            job = self.journal.snapshot_begin({**doc, "epochs": self.epochs.to_list()})
        except OSError as e:
            return self._snapshot_failed(e)
        job.sequences = len(doc.get("sequences", ()))
        if wait or not self.background:
            self.journal.snapshot_write(job)
            return self._snapshot_finished(job)
        writer = threading.Thread(target=self.journal.snapshot_write, args=(job,), name="snapshot-writer", daemon=True)
        self._writing = (job, writer)
        writer.start()
        return None

    def snapshot_poll(self, wait: bool = False) -> Path | None:
        """Finish the snapshot written in the background once it is on disk (``wait``: wait for it)."""
        if self._writing is None:
            return None
        job, writer = self._writing
        if wait:
            writer.join()
        if writer.is_alive():
            return None
        self._writing = None
        return self._snapshot_finished(job)

    def _snapshot_finished(self, job) -> Path | None:
        try:
            path = self.journal.snapshot_done(job)
        except OSError as e:
            return self._snapshot_failed(e)
        log.info("snapshot %s: %d sequences", path.name, job.sequences)
        return path

    def _snapshot_failed(self, e: OSError) -> None:
        self.status["snapshot_failures"] += 1
        self._snapshot_retry_at = time.monotonic() + self.config.storage_retry_s
        log.error("snapshot failed (%s: %s); the journal still holds every episode; retrying in %.0f s",
                  type(e).__name__, e, self.config.storage_retry_s)

    def close(self, save: Callable[[], dict] | None) -> bool:
        """Commit and snapshot (``save`` builds the snapshot; None: as a crash leaves it); whether all is saved."""
        self.snapshot_poll(wait=True)
        saved = False
        if save is not None and self.ok:
            try:
                self.journal.commit()
                saved = not self.journal.records_since_snapshot or self.snapshot(save(), wait=True) is not None
            except OSError as e:
                log.error("could not commit at exit (%s)", e)
        if save is not None and not saved:
            log.error("library not saved as a snapshot at exit; the journal holds every acknowledged episode")
        self.journal.close()
        return saved

    def stats(self) -> dict[str, Any]:
        return {**self.status, "lsn": self.journal.committed_lsn, "records_since_snapshot":
                self.journal.records_since_snapshot}
