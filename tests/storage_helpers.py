"""What the storage tests share: planar episodes, byte flips, a small disk, offline recovery.

A full disk is a real one: a tmpfs of a few hundred KiB mounted on the Engine's data folder
(root only; the tests skip without it), filled with a file until writes fail.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess

import pytest

from slearn.services.engine.engine import Engine, EngineConfig
from slearn.services.engine.frames import record_at
from slearn.services.world import describe_world
from slearn.shared import schemas as S
from slearn.shared.channels import ChannelLayout

WORLD = describe_world("planar")
LAYOUT = ChannelLayout.from_list(WORLD["layout"])
GOAL = LAYOUT.offset("goal")


def episode(i: int, moves: int = 2, goal: bool = True, prefix: str = "t") -> dict:
    """A valid planar episode; a different ``i`` gives a different trail (a new sequence)."""
    states = [LAYOUT.sparse([3 + k, 40 + i % 300, 450 + k]) for k in range(moves)]
    states.append(LAYOUT.sparse([4, 41 + i % 300, 460] + ([GOAL] if goal else [])))
    return {"t": "episode", "id": f"{prefix}:{i}:{moves}", "worker": "w0", "progress": 0.0, "goal": goal,
            "states": [S.encode_state(LAYOUT, s) for s in states], "commands": bytes([4, 4, 0] * moves), "plans": []}


def ingest(engine: Engine, *eps) -> tuple[dict, bytes | None]:
    replies, pub = engine.ingest_batch([S.pack({"t": "batch", "episodes": list(eps)})])
    return S.unpack(replies[0], S.Limit.ACK), pub


def record_spans(path) -> list[tuple[int, int, dict]]:
    """(start, end, record) of every intact record of a journal segment, in order."""
    data, pos, out = path.read_bytes(), 0, []
    while (got := record_at(data, pos)) is not None:
        out.append((pos, got[1], got[0]))
        pos = got[1]
    return out


def flip(path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def offline(data_dir, tmp_path, name: str = "offline") -> Engine:
    """The library a copy of ``data_dir`` recovers to, by the Engine's own recovery (the copy is its own)."""
    copy = tmp_path / name
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(data_dir, copy, ignore=shutil.ignore_patterns("lock"))
    engine = Engine(WORLD, EngineConfig(data_dir=str(copy), snapshot_every=10**9))
    engine.close(save=False)
    return engine


@contextlib.contextmanager
def small_disk(path, size: str = "512k"):
    """A tmpfs of ``size`` mounted on ``path``: its ENOSPC is a real full disk."""
    path.mkdir(parents=True, exist_ok=True)
    try:
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], check=True,
                       capture_output=True)
    except (OSError, subprocess.CalledProcessError) as e:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {e}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(directory, name: str = "filler") -> None:
    """Write ``directory/name`` until the file system is full."""
    fd = os.open(directory / name, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        with contextlib.suppress(OSError):
            while os.write(fd, b"\0" * 4096):
                pass
    finally:
        os.close(fd)
