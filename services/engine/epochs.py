"""The library's epochs: whether a replica's (epoch, version) is a prefix of the Engine's history.

A version number alone does not name a state of the S-Learning Engine's library: an Engine
restored from an older copy of its folder, or one that found journal records damaged,
counts versions again from a lower point, and the same number then stands for another
library. So every start of an Engine opens a new *epoch* (a random id), journaled with the
version it starts at, and the chain ``[(epoch, start version), ...]`` is kept in every
snapshot. Every change batch, catch-up reply and snapshot page carries the current epoch.

A replica that holds version ``v`` of epoch ``e`` holds a prefix of the current history
exactly when ``e`` is in the chain and ``start(e) <= v <= end(e)``, ``end(e)`` being the
start of the epoch after ``e`` (the current version for the current epoch):

- a plain restart recovers every published change, so the new epoch starts where the old
  one ended and replicas carry on (one ``since`` question, no download);
- a restore from an older copy recovers to a version below what replicas saw: theirs is
  past the end of their epoch, so they reload the library;
- when records were lost, the new epoch starts at the version right before the first
  loss, so every replica that saw a lost change reloads, and those that did not carry on.
"""

from __future__ import annotations

import uuid

MAX_EPOCHS = 1000
"""Epochs remembered; a replica of an older one reloads the library (always safe)."""


class Epochs:
    """The chain of epochs of one library, oldest first."""

    def __init__(self, chain=()):
        self.chain: list[tuple[str, int]] = [(str(e), int(s)) for e, s in chain]

    @property
    def current(self) -> str | None:
        return self.chain[-1][0] if self.chain else None

    def add(self, epoch: str, start: int) -> None:
        self.chain.append((epoch, int(start)))
        del self.chain[:-MAX_EPOCHS]

    def begin(self, start: int) -> str:
        """Open a new epoch at version ``start``; its id."""
        epoch = uuid.uuid4().hex[:16]
        self.add(epoch, start)
        return epoch

    def holds(self, epoch: str, version: int, now: int) -> bool:
        """Whether version ``version`` of ``epoch`` is a state of the current history (now: its version)."""
        for i, (e, start) in enumerate(self.chain):
            if e == epoch:
                end = self.chain[i + 1][1] if i + 1 < len(self.chain) else now
                return start <= version <= end
        return False

    def to_list(self) -> list[list]:
        return [[e, s] for e, s in self.chain]
