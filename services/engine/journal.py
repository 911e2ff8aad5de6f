"""Persistence of the S-Learning Engine's library: a checksummed journal plus snapshots.

The folder (``--data``) holds

- ``library.id``: the library's identity (made on first use, never changed);
- ``lock``: held (flock) by the one Engine that writes here;
- ``journal-<n>.wal``: journal segments, ``<n>`` the sequence number (LSN) of the first
  record; records are numbered 0, 1, 2 ... across segments with no gap;
- ``snapshot-<n>.snap``: the library after the first ``<n>`` records;
- ``quarantine/``: a copy of every file found damaged.

Records and snapshots carry checksums (services/engine/frames.py), so a reader can tell a
record from damage and find the next record after damage.

What is durable, and when (docs/operations.md says what an operator sees):

- :meth:`Journal.append` only buffers; :meth:`Journal.commit` writes the buffer and
  fsyncs it (group commit), and the Engine answers nothing before that returns. A failed
  write is cut back (``ftruncate``) to the last commit, so a segment only ever holds
  committed records plus, after a crash, one unfinished last record.
- Every start writes to a new segment: no file is ever truncated or rewritten once
  committed.
- A snapshot is written to a temporary file, fsynced, renamed into place, the folder
  fsynced, then read back and verified. Only then are files it makes redundant deleted:
  the newest two snapshots are kept and every segment holding a record the older one
  lacks, so a snapshot found damaged later falls back to the one before it plus the
  journal. Temporary files are removed on failure and on start.
- Reading (:meth:`Journal.read`) changes nothing on disk: it takes the newest snapshot
  that verifies, then every intact record after it, and reports what it could not read:
  an unfinished last record of a segment (a crash mid-write: never acknowledged) apart
  from damage (a bad record with more data after it, or a whole record that fails its
  CRC), and every LSN missing from the sequence.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import re
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from slearn.services.engine.frames import (frame, ids_in, pack_snapshot, read_snapshot_file, scan, snapshot_verifies,
                                           write_snapshot_file)

log = logging.getLogger("slearn.engine.journal")
_SEGMENT = re.compile(r"^journal-(\d{12})\.wal$")
_SNAPSHOT = re.compile(r"^snapshot-(\d{12})\.snap$")
_OLD_FORMAT = re.compile(r"^(journal-\d{12}\.log|snapshot-\d{12}\.msgpack)$")
KEEP_SNAPSHOTS = 2
PROBE_BYTES = 256 * 1024
"""What a storage probe writes: a write this large must succeed before ingest resumes."""


@dataclass
class SnapshotWrite:
    """A snapshot on its way to disk: packed, then written, then accounted (:meth:`Journal.snapshot_begin`)."""

    lsn: int
    """The records it holds: every one below this LSN."""
    path: Path
    parts: list[bytes]
    """The body, in the pieces to write in order (:func:`frames.pack_snapshot`)."""
    journal_bytes: int
    """The journal bytes committed since the snapshot before it, when it was packed."""
    error: OSError | None = None
    """Why writing it failed (None: written and verified, or not written yet)."""
    sequences: int = 0
    """How many sequences it holds (for the log)."""


@dataclass
class Stored:
    """What :meth:`Journal.read` found: the base snapshot, the intact records after it, the damage."""

    snapshot: dict | None = None
    snapshot_lsn: int = 0
    records: list[dict] = field(default_factory=list)
    next_lsn: int = 0
    """One past the highest LSN seen: new records are numbered from here."""
    lost: list[tuple[int, int | None]] = field(default_factory=list)
    """Missing LSN ranges [a, b); b None when the damage reaches the end and its size is unknown."""
    lost_ids: list[str] = field(default_factory=list)
    """Episode ids read from damaged records (unverified: the CRC failed)."""
    damaged: list[Path] = field(default_factory=list)
    unfinished: list[str] = field(default_factory=list)
    """Segments whose last record was cut short by a crash (never acknowledged: not a loss)."""
    snapshot_bytes: int = 0
    """Size of the base snapshot's file."""
    journal_bytes: int = 0
    """Size of the journal segments read after it."""

    @property
    def first_lost(self) -> int | None:
        return self.lost[0][0] if self.lost else None


class Journal:
    """The Engine's durable log; ``fsync=False`` trades durability for speed (benchmarks)."""

    def __init__(self, directory: str | Path, fsync: bool = True):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self._fd: int | None = None
        self._size = 0  # committed bytes of the open segment
        self._pending = bytearray()
        self._lock_fd: int | None = None
        self.next_lsn = 0
        self.committed_lsn = 0
        self.snapshot_lsn = 0
        self.snapshot_bytes = 0
        """Size of the newest snapshot."""
        self.bytes_since_snapshot = 0
        """Journal bytes committed after it."""
        self.broken: str | None = None

    def lock(self) -> None:
        """Take the folder for this Engine; SystemExit when another process writes it."""
        self._lock_fd = os.open(self.dir / "lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock_fd)
            self._lock_fd = None
            raise SystemExit(f"{self.dir} is in use by another engine process (its lock file is held)") from None

    def library_id(self) -> str:
        """The identity of the library kept in this folder (made on first use)."""
        path = self.dir / "library.id"
        if not path.exists():
            tmp = path.with_suffix(".tmp")
            tmp.write_text(uuid.uuid4().hex + "\n")
            os.replace(tmp, path)
            self._sync_dir()
        return path.read_text().strip()

    def _sync_dir(self) -> None:
        if self.fsync:
            fd = os.open(self.dir, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def _numbered(self, pattern) -> list[tuple[int, Path]]:
        return sorted((int(m.group(1)), p) for p in self.dir.iterdir() if (m := pattern.match(p.name)))

    # -- reading (changes nothing on disk) -------------------------------------------------

    def read(self) -> Stored:
        """The newest snapshot that verifies and every intact journal record after it."""
        old = [p.name for p in self.dir.iterdir() if _OLD_FORMAT.match(p.name)]
        if old:
            raise SystemExit(f"{self.dir} holds a library in the format before checksums ({old[0]}); "
                             "start a new folder (docs/operations.md)")
        out = Stored()
        for lsn, path in reversed(self._numbered(_SNAPSHOT)):
            doc = read_snapshot_file(path)
            if doc is not None and doc.get("lsn") == lsn:
                out.snapshot, out.snapshot_lsn, out.snapshot_bytes = doc, lsn, path.stat().st_size
                break
            log.error("snapshot %s fails its checksum: falling back to the one before it and the journal", path.name)
            out.damaged.append(path)
        segments = self._numbered(_SEGMENT)
        expected = out.snapshot_lsn
        for i, (first, path) in enumerate(segments):
            if i + 1 < len(segments) and segments[i + 1][0] <= out.snapshot_lsn:
                continue  # every record in it is in the snapshot
            data = path.read_bytes()
            out.journal_bytes += len(data)
            records, damage, unfinished = scan(data)
            if unfinished:
                out.unfinished.append(path.name)
            if damage:
                out.damaged.append(path)
                for a, b in damage:
                    log.error("journal %s: bytes %d-%d are damaged", path.name, a, b)
                    out.lost_ids += ids_in(data, a, b)
            if first > expected:  # records named by the file are not there
                out.lost.append((expected, first))
                expected = first
            for rec in records:
                n = rec["n"]
                if n < expected:
                    continue
                if n > expected:
                    out.lost.append((expected, n))
                out.records.append(rec)
                expected = n + 1
            if damage and damage[-1][1] == len(data) and i + 1 == len(segments):
                out.lost.append((expected, None))  # damage runs to the end of the newest segment
        out.next_lsn = max(expected, segments[-1][0] if segments else 0)
        return out

    def load(self) -> tuple[dict | None, list[dict]]:
        """The newest verified snapshot (or None) and the intact records after it (for tools)."""
        stored = self.read()
        return stored.snapshot, [r for r in stored.records if r.get("t") == "episode"]

    def quarantine(self, path: Path, move: bool = False) -> Path:
        """Keep a copy of a damaged file in ``quarantine/`` (moved when ``move``: a bad snapshot)."""
        qdir = self.dir / "quarantine"
        qdir.mkdir(exist_ok=True)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
        dest = qdir / f"{path.name}.{digest}"
        if not dest.exists():
            tmp = dest.with_name(dest.name + ".tmp")
            shutil.copyfile(path, tmp)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, dest)
        if move:
            path.unlink()
        self._sync_dir()
        return dest

    # -- writing ----------------------------------------------------------------------

    def start(self, stored: Stored) -> None:
        """Number new records after what :meth:`read` found; they go to a new segment; drop stale temp files."""
        for p in self.dir.glob("*.tmp"):
            p.unlink(missing_ok=True)
        self.next_lsn = self.committed_lsn = stored.next_lsn
        self.snapshot_lsn, self.snapshot_bytes = stored.snapshot_lsn, stored.snapshot_bytes
        self.bytes_since_snapshot = stored.journal_bytes

    def append(self, record: dict) -> int:
        """Buffer one record (numbered here); nothing is durable before :meth:`commit`."""
        n = self.next_lsn
        self._pending += frame({"n": n, **record})
        self.next_lsn += 1
        return n

    @property
    def records_since_snapshot(self) -> int:
        return self.committed_lsn - self.snapshot_lsn

    def commit(self) -> None:
        """Write every buffered record and fsync; on OSError the segment is cut back and it raises."""
        if not self._pending:
            return
        if self.broken:
            raise OSError(self.broken)
        if self._fd is None:
            path = self.dir / f"journal-{self.committed_lsn:012d}.wal"
            if path.exists() and path.stat().st_size:
                # Left by a crash before its first record was whole (read() numbered past every
                # intact record): it holds nothing, but appending after it would read as damage.
                log.warning("%s holds only an unfinished record: moved to quarantine/", path.name)
                self.quarantine(path, move=True)
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            self._size = os.fstat(self._fd).st_size
            self._sync_dir()
        try:
            view = memoryview(bytes(self._pending))
            while view:
                view = view[os.write(self._fd, view) :]
            if self.fsync:
                os.fsync(self._fd)
        except OSError:
            self._cut_back()
            raise
        self._size += len(self._pending)
        self.bytes_since_snapshot += len(self._pending)
        self._pending.clear()
        self.committed_lsn = self.next_lsn

    def _cut_back(self) -> None:
        try:
            os.ftruncate(self._fd, self._size)
            if self.fsync:
                os.fsync(self._fd)
        except OSError as e:
            # Whole records of the failed batch may stay on disk, numbered like the next ones:
            # writing on would give two records one LSN. Stop; a restart reads what is there.
            self.broken = f"the journal could not be cut back after a failed write ({e}): restart the engine"
            log.error("%s", self.broken)

    def discard(self) -> None:
        """Forget the buffered records (after a failed commit: none of them was acknowledged)."""
        self._pending.clear()
        self.next_lsn = self.committed_lsn

    def probe(self) -> None:
        """Raise OSError unless a write of PROBE_BYTES and an fsync succeed in the folder."""
        path = self.dir / "probe.tmp"
        try:
            with open(path, "wb") as f:
                f.write(b"\0" * PROBE_BYTES)
                f.flush()
                os.fsync(f.fileno())
        finally:
            path.unlink(missing_ok=True)

    def snapshot_begin(self, doc: dict) -> SnapshotWrite:
        """Pack a snapshot of the committed library.

        The packing reads the library, so it runs on the writer's thread; the files are then
        written by :meth:`snapshot_write` (on any thread) and accounted by :meth:`snapshot_done`
        (on the writer's thread again)."""
        lsn = self.committed_lsn
        path = self.dir / f"snapshot-{lsn:012d}.snap"
        return SnapshotWrite(lsn, path, pack_snapshot({**doc, "lsn": lsn}), self.bytes_since_snapshot)

    def snapshot_write(self, job: SnapshotWrite) -> None:
        """Write, fsync, rename and verify ``job``'s file; an OSError is kept in ``job.error``.

        It touches only that file and the folder's entry for it, so it may run on a thread of
        its own while the writer commits records to the journal."""
        tmp = job.path.with_name(job.path.name + ".tmp")
        try:
            write_snapshot_file(tmp, job.parts)
            os.replace(tmp, job.path)
            self._sync_dir()
            if not snapshot_verifies(job.path):
                raise OSError(f"snapshot {job.path.name} does not verify after writing it")
        except OSError as e:
            job.error = e
        finally:
            tmp.unlink(missing_ok=True)  # (gone after the rename; left by a failed write)
            job.parts = []

    def snapshot_done(self, job: SnapshotWrite) -> Path:
        """Account a written snapshot and delete the files it makes redundant; its OSError if it failed."""
        if job.error is not None:
            raise job.error
        # The next record starts a segment of its own (not before: a full disk may take records
        # in the open segment, and no new file). A segment may hold records on both sides of
        # the snapshot's LSN; reading skips those it holds.
        self._close_segment()
        self.snapshot_lsn, self.snapshot_bytes = job.lsn, job.path.stat().st_size
        self.bytes_since_snapshot -= job.journal_bytes  # what was committed while it was written stays counted
        snaps = self._numbered(_SNAPSHOT)
        keep_from = snaps[-KEEP_SNAPSHOTS][0] if len(snaps) >= KEEP_SNAPSHOTS else 0
        segments = self._numbered(_SEGMENT)
        for v, p in snaps[:-KEEP_SNAPSHOTS]:
            p.unlink(missing_ok=True)
        for i, (first, p) in enumerate(segments[:-1]):
            if segments[i + 1][0] <= keep_from:  # every record in it is in both kept snapshots
                p.unlink(missing_ok=True)
        self._sync_dir()
        return job.path

    def _close_segment(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def close(self) -> None:
        """Close the files (commit first: the Engine's clean shutdown does)."""
        self._close_segment()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
