"""Persistence of the S-Learning Engine's library: an append-only journal plus snapshots.

Every ingested episode that changed the library is written as one journal record (its id
and the encoded library changes) *before* the Engine acknowledges it, and the journal is
flushed and fsync'ed once per batch (group commit). A snapshot (the whole library as
changes) is written to a temporary file, fsync'ed and renamed into place every
``snapshot_every`` records and at shutdown; a new journal segment starts with it and older
segments and snapshots are deleted. On start the newest snapshot is loaded and the
journal records after it are replayed, so a killed Engine comes back with every episode
it acknowledged. A torn record at the end of a segment (a crash mid-write) fails its CRC
and is cut off.

Record framing: ``u32 length | u32 crc32 | msgpack`` (little-endian).
"""

from __future__ import annotations

import logging
import os
import re
import struct
import uuid
import zlib
from pathlib import Path
from typing import Any, Iterator

import msgpack

log = logging.getLogger("slearn.engine.journal")
_HEADER = struct.Struct("<II")
_SEGMENT = re.compile(r"^journal-(\d{12})\.log$")
_SNAPSHOT = re.compile(r"^snapshot-(\d{12})\.msgpack$")


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _unpack(data: bytes) -> Any:
    return msgpack.unpackb(data, raw=False, strict_map_key=False)


class Journal:
    """The Engine's durable log; ``fsync=False`` trades durability for speed (benchmarks)."""

    def __init__(self, directory: str | Path, fsync: bool = True):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self._f = None
        self.records_since_snapshot = 0

    def library_id(self) -> str:
        """The identity of the library kept in this folder (made on first use)."""
        path = self.dir / "library.id"
        if not path.exists():
            tmp = path.with_suffix(".tmp")
            tmp.write_text(uuid.uuid4().hex + "\n")
            os.replace(tmp, path)
        return path.read_text().strip()

    # -- reading on start ----------------------------------------------------------------

    def _numbered(self, pattern) -> list[tuple[int, Path]]:
        out = []
        for p in self.dir.iterdir():
            m = pattern.match(p.name)
            if m:
                out.append((int(m.group(1)), p))
        return sorted(out)

    def load(self) -> tuple[dict | None, list[dict]]:
        """The newest snapshot (or None) and the journal records written after it."""
        snaps = self._numbered(_SNAPSHOT)
        snapshot = None
        if snaps:
            with open(snaps[-1][1], "rb") as f:
                snapshot = _unpack(f.read())
        base = snaps[-1][0] if snaps else -1
        records = []
        for start, path in self._numbered(_SEGMENT):
            if start < base:
                continue
            records.extend(self._read_segment(path))
        self.records_since_snapshot = len(records)
        return snapshot, records

    def _read_segment(self, path: Path) -> Iterator[dict]:
        good = 0
        with open(path, "rb") as f:
            data = f.read()
        pos = 0
        while pos + _HEADER.size <= len(data):
            length, crc = _HEADER.unpack_from(data, pos)
            body = data[pos + _HEADER.size : pos + _HEADER.size + length]
            if len(body) < length or zlib.crc32(body) != crc:
                break
            yield _unpack(body)
            pos += _HEADER.size + length
            good = pos
        if good < len(data):
            log.warning("journal %s: cutting a torn tail of %d bytes", path.name, len(data) - good)
            with open(path, "r+b") as f:
                f.truncate(good)

    # -- writing ---------------------------------------------------------------------

    def open_segment(self, version: int) -> None:
        self.close()
        path = self.dir / f"journal-{version:012d}.log"
        self._f = open(path, "ab")

    def append(self, record: dict) -> None:
        if self._f is None:
            raise RuntimeError("journal segment not open")
        body = _pack(record)
        self._f.write(_HEADER.pack(len(body), zlib.crc32(body)) + body)
        self.records_since_snapshot += 1

    def commit(self) -> None:
        """Make every appended record durable (one fsync per batch)."""
        if self._f is None:
            return
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def write_snapshot(self, snapshot: dict, version: int) -> Path:
        """Write a snapshot atomically, start a new segment, drop what it supersedes."""
        path = self.dir / f"snapshot-{version:012d}.msgpack"
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            f.write(_pack(snapshot))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        self.commit()
        self.open_segment(version)
        for v, p in self._numbered(_SNAPSHOT):
            if v < version:
                p.unlink(missing_ok=True)
        for v, p in self._numbered(_SEGMENT):
            if v < version:
                p.unlink(missing_ok=True)
        self.records_since_snapshot = 0
        return path

    def close(self) -> None:
        if self._f is not None:
            self.commit()
            self._f.close()
            self._f = None
