"""Rebuilding the S-Learning Engine's library from what its folder holds (section II.A.4).

:meth:`Journal.read` gives the newest snapshot that verifies and every intact journal
record after it, with the LSNs it could not read; :func:`rebuild` replays them into a
library, the set of episode ids already applied, the catch-up history and the chain of
epochs. Records after a loss are replayed too (each is a proven-intact acknowledged
episode), but from the first loss on the versions no longer match what replicas saw:
``good_version`` is the version right before it, where the Engine opens its new epoch
(services/engine/epochs.py).
"""

from __future__ import annotations

import logging
from collections import OrderedDict, deque
from dataclasses import dataclass, field

from slearn.services.engine.epochs import Epochs
from slearn.services.engine.journal import Stored
from slearn.shared import schemas as S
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


def rebuild(stored: Stored, layout, n_actuators: int, n_magnitudes: int, config) -> Rebuilt:
    """Replay the snapshot and the intact records of ``stored`` (config: the EngineConfig)."""
    lib = SequenceLibrary(layout.size, config.library)
    out = Rebuilt(lib, OrderedDict(), deque(maxlen=config.history), Epochs())
    snap = stored.snapshot
    if snap is not None:
        if snap.get("layout") != layout.to_list():
            raise SystemExit(f"{config.data_dir}: the stored library is for another world layout")
        for enc in snap["sequences"]:
            lib.apply(S.decode_change(enc, layout, n_actuators, n_magnitudes))
        lib.next_id = max(lib.next_id, int(snap["next_id"]))
        lib.version = int(snap["version"])
        for k, v in snap.get("counters", {}).items():
            if hasattr(lib.counters, k):
                setattr(lib.counters, k, int(v))
        for i in snap.get("episode_ids", []):
            out.seen[i] = None
        out.epochs = Epochs(snap.get("epochs", []))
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
        if out.good_version is None and lib.version != rec.get("version"):
            log.error("journal record %d ends at version %d, not %s: the history differs from here",
                      rec["n"], lib.version, rec.get("version"))
            out.good_version = before
    while len(out.seen) > config.dedup:
        out.seen.popitem(last=False)
    if first_lost is not None and out.good_version is None:
        out.good_version = lib.version  # the loss is at the end
    out.lost_records += sum((b - a) if b is not None else 1 for a, b in stored.lost)
    out.lost_ids = stored.lost_ids + out.lost_ids
    return out
