"""The on-disk formats of the S-Learning Engine's journal and snapshots, and how a reader
tells an intact record from damage and from an unfinished last record.

A journal record is framed ``"SLJ1" | u32 length | u32 crc32(body) | u32 crc32(the 12
bytes before) | body``, little-endian, the body a msgpack map whose first keys are ``n``
(its sequence number, LSN), ``t`` (``episode`` or ``epoch``) and, for an episode, ``id``. A
reader resynchronises after damage on the next offset where the magic and both CRCs hold.
A snapshot is ``"SLSNAP01" | u64 length | u32 crc32(body) | body`` (one msgpack map).
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Any

import msgpack

from slearn.shared.schemas import pack_parts

MAGIC = b"SLJ1"
_HEAD = struct.Struct("<4sIII")
SNAP_MAGIC = b"SLSNAP01"
_SNAP_HEAD = struct.Struct("<8sQI")


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack_body(data: bytes) -> Any:
    """A record's or snapshot's body (or an item of one) unpacked; msgpack's errors pass through."""
    return msgpack.unpackb(data, raw=False, strict_map_key=False)


def frame(record: dict) -> bytes:
    body = _pack(record)
    head = MAGIC + struct.pack("<II", len(body), zlib.crc32(body))
    return head + struct.pack("<I", zlib.crc32(head)) + body


def record_at(data: bytes, pos: int) -> tuple[dict, int] | None:
    """The intact record framed at ``pos`` and the offset after it, or None."""
    if data[pos : pos + 4] != MAGIC or pos + _HEAD.size > len(data):
        return None
    _, length, crc, head_crc = _HEAD.unpack_from(data, pos)
    end = pos + _HEAD.size + length
    if zlib.crc32(data[pos : pos + 12]) != head_crc or end > len(data):
        return None
    body = data[pos + _HEAD.size : end]
    if zlib.crc32(body) != crc:
        return None
    try:
        rec = unpack_body(body)
    except Exception:  # msgpack raises several types; a CRC-valid non-record is damage too
        return None
    return (rec, end) if isinstance(rec, dict) and isinstance(rec.get("n"), int) else None


def _next_record(data: bytes, pos: int) -> int | None:
    while (pos := data.find(MAGIC, pos)) >= 0:
        if record_at(data, pos):
            return pos
        pos += 1
    return None


def _unfinished(rest: bytes) -> bool:
    """Whether ``rest`` (the bytes after the last intact record) is a record cut short by a crash."""
    if not rest.strip(b"\0"):
        return True  # space the file system allocated before the data arrived
    if len(rest) < _HEAD.size:
        return rest[:4] == MAGIC[: len(rest)]
    _, length, _, head_crc = _HEAD.unpack_from(rest)
    return rest[:4] == MAGIC and zlib.crc32(rest[:12]) == head_crc and _HEAD.size + length > len(rest)


def scan(data: bytes) -> tuple[list[dict], list[tuple[int, int]], int]:
    """The intact records of a segment, its damaged byte ranges, and the length of an unfinished tail."""
    records, damage, pos = [], [], 0
    while pos < len(data):
        got = record_at(data, pos)
        if got:
            records.append(got[0])
            pos = got[1]
            continue
        nxt = _next_record(data, pos + 1)
        if nxt is None:
            if _unfinished(data[pos:]):
                return records, damage, len(data) - pos
            nxt = len(data)
        damage.append((pos, nxt))
        pos = nxt
    return records, damage, 0


def ids_in(data: bytes, start: int, end: int) -> list[str]:
    """Episode ids read, unchecked, from what looks like records in a damaged range (for the report).

    A record's map starts ``n, t, id``, so its id is near the start of its body and can be read
    even when the damage is further on.
    """
    ids, pos = [], start
    while pos >= 0:
        body = data[pos + _HEAD.size : min(end, pos + _HEAD.size + 64)]
        at = body.find(b"\xa2id")
        if at >= 0:
            unpacker = msgpack.Unpacker(raw=False)
            unpacker.feed(data[pos + _HEAD.size + at + 3 : min(end, pos + _HEAD.size + at + 3 + 260)])
            try:
                ep_id = unpacker.unpack()
            except Exception:  # garbage or cut short: no id to read there
                ep_id = None
            if isinstance(ep_id, str) and ep_id not in ids:
                ids.append(ep_id)
        pos = data.find(MAGIC, pos + 1, end)
    return ids


def pack_snapshot(doc: dict) -> list[bytes]:
    """A snapshot's body, ``doc`` as one msgpack map, in the pieces to write in order (a
    ``schemas.Packed`` value, the library's sequences, by reference: :func:`schemas.pack_parts`)."""
    return pack_parts(doc)


def write_snapshot_file(path: Path, parts: list[bytes]) -> None:
    """Write a packed snapshot (:func:`pack_snapshot`) with its head and fsync it."""
    crc = 0
    for part in parts:
        crc = zlib.crc32(part, crc)
    with open(path, "wb") as f:
        f.write(_SNAP_HEAD.pack(SNAP_MAGIC, sum(map(len, parts)), crc))
        f.writelines(parts)
        f.flush()
        os.fsync(f.fileno())


def _snapshot_body(path: Path) -> bytes | None:
    """The body of the snapshot in ``path`` if it is whole and its checksum holds, else None."""
    try:
        data = path.read_bytes()
        magic, length, crc = _SNAP_HEAD.unpack_from(data)
    except (OSError, struct.error):
        return None
    body = data[_SNAP_HEAD.size :]
    return body if magic == SNAP_MAGIC and length == len(body) and zlib.crc32(body) == crc else None


def snapshot_verifies(path: Path) -> bool:
    return _snapshot_body(path) is not None


def read_snapshot_file(path: Path) -> dict | None:
    """The snapshot in ``path`` if it verifies, else None."""
    body = _snapshot_body(path)
    try:
        doc = unpack_body(body) if body is not None else None
    except Exception:  # msgpack raises several types; a checksummed non-snapshot is damage too
        return None
    return doc if isinstance(doc, dict) else None
