"""What the storage tests share: planar episodes, byte flips, a small disk, offline recovery.

A full disk is a real one: a tmpfs of a few hundred KiB mounted on the Engine's data folder
(root only; the tests skip without it), filled with a file until writes fail.
"""

from __future__ import annotations

import contextlib
import subprocess

import pytest

from slearn.services.bench import faults
from slearn.services.engine.engine import Engine
from slearn.shared import schemas as S

WORLD, LAYOUT = faults.WORLD, faults.LAYOUT
GOAL = LAYOUT.offset("goal")
episode, flip, fill, record_spans = faults.planar_episode, faults.flip, faults.fill, faults.record_spans


def ingest(engine: Engine, *eps) -> tuple[dict, bytes | None]:
    replies, pub = engine.ingest_batch([S.pack({"t": "batch", "episodes": list(eps)})])
    return S.unpack(replies[0], S.Limit.ACK), pub


def offline(data_dir, tmp_path, name: str = "offline") -> Engine:
    """The library a copy of ``data_dir`` recovers to, by the Engine's own recovery (the copy is its own)."""
    return faults.recover_copy(data_dir, tmp_path / name)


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
