"""The weighted sequence library of the S-Learning Engine (sections II.A.4 and II.B).

A *sequence* is a trail of at most N events (state, command), N = 7 by default, followed by
the state it ended in: a goal state (kind ``success``) or, for a plan that failed, whatever
state the plan left the World in (kind ``failure``). Every stored state sits in the
similarity index (Eq. 1), one index row per state; the rows of a sequence are consecutive.

The rules, as the paper states them and as this module decides where it is silent:

- **Append a success.** When an episode reaches the goal, its last N events (the trail
  leading up to the goal) are appended, unless the library already holds them: the trail is
  *redundant* when some stored success sequence has a suffix with the same number of events,
  the same commands and every state matching the trail's state at the same step
  (sigma >= ``duplicate_threshold``). Anything else is "significantly different" and stored:
  another command, another length (carelessness made it shorter), or a state that Eq. 1 does
  not match.
- **Reinforce** a sequence by ``reinforce`` (up to ``max_weight``) when a plan built on it
  reaches the goal as predicted (at or before the expected move).
- **Weaken** it by ``weaken`` when the goal does not come; once its weight falls below
  ``floor`` it is removed (with the failure records that predicted its failures). The
  weakening is additive, not a halving: a prototype that halved weights emptied its library
  again and again, whereas here a sequence that succeeds more than
  weaken / (reinforce + weaken) of the time (20% with the defaults) grows stronger.
- **Append a failure.** The events of a failed plan are appended as a ``failure`` sequence
  whose ``source`` is the sequence the plan came from, "allowing future prediction of the
  same failure": plan selection demotes a candidate when the current state matches a stored
  failure of that same candidate. A failure identical to a stored one (same source, offset,
  commands, matching states) only counts.

Every mutation is returned as a list of *changes* (plain dicts, see :meth:`ingest`), and
:meth:`apply` replays them, so a replica in another process stays identical to the Engine's
library (the engine is the only writer).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from slearn.shared.channels import WireStates
from slearn.shared.episode import Episode
from slearn.shared.growable import Growable
from slearn.shared.similarity import DEFAULT_THRESHOLD, overlap_matches

SUCCESS = "success"
FAILURE = "failure"
SEQUENCE_KINDS = (SUCCESS, FAILURE)
KIND_CODE = {SUCCESS: 0, FAILURE: 1}


@dataclass
class LibraryConfig:
    """The sequence library's rules; defaults from the paper where it gives them."""

    max_length: int = 7
    """N, the most events (state, command) a sequence holds (the paper's N = 7)."""
    threshold: float = DEFAULT_THRESHOLD
    """Eq. 1 threshold for a match (the paper's 0.93)."""
    duplicate_threshold: float = DEFAULT_THRESHOLD
    """Eq. 1 threshold under which a trail's state counts as different from a stored one."""
    initial_weight: float = 1.0
    """Weight of a newly appended sequence."""
    reinforce: float = 1.0
    """Added to a sequence's weight when its plan reaches the goal as predicted."""
    weaken: float = 0.25
    """Taken from a sequence's weight when its plan does not reach the goal."""
    max_weight: float = 10.0
    """Reinforcement stops here, so an old favourite can still be weakened away."""
    floor: float = 0.25
    """A sequence whose weight falls below this is removed (after 4 straight failures when new)."""
    store_failures: bool = True
    """Append the events of failed plans, so the same failure can be predicted."""

    def __post_init__(self):
        if not 1 <= self.max_length < 1024:
            raise ValueError("max_length must be in [1, 1024)")


@dataclass
class Sequence:
    """One stored trail: ``len(rows) == len(commands) + 1`` index rows."""

    id: int
    kind: str
    rows: np.ndarray
    commands: np.ndarray
    weight: float
    successes: int = 0
    failures: int = 0
    source: int = -1
    source_offset: int = 0
    worker: str = ""


@dataclass
class LibraryCounters:
    episodes: int = 0
    appended_success: int = 0
    appended_failure: int = 0
    redundant_success: int = 0
    redundant_failure: int = 0
    reinforced: int = 0
    weakened: int = 0
    pruned: int = 0
    stale_outcomes: int = 0
    """Plan outcomes for a sequence that had been removed meanwhile."""


def position_key(seq_id, position):
    """One int64 for (sequence id, position in it): positions are below 2**10."""
    return np.asarray(seq_id, dtype=np.int64) * 1024 + position


def suffix_key(kind_code: int, commands) -> int:
    """One int for (kind, the commands left after a row): equal trails have equal keys."""
    return hash((kind_code, np.ascontiguousarray(commands, dtype=np.int64).tobytes()))


def suffix_keys(kind_code: int, commands) -> list[int]:
    """``suffix_key(kind_code, commands[pos:])`` for each position, from one copy of the bytes."""
    c = np.ascontiguousarray(commands, dtype=np.int64)
    b, width = c.tobytes(), c.itemsize * (c.size // max(len(c), 1))
    return [hash((kind_code, b[pos * width :])) for pos in range(len(c))]


_STEPS = np.arange(1024)
"""0, 1, 2, ...: the positions of a sequence's rows (below 2**10 in a valid sequence)."""


class SequenceLibrary:
    """The one shared, weighted sequence library (section II.A.4)."""

    def __init__(self, n_channels: int, config: LibraryConfig | None = None, index_factory: Callable | None = None):
        if index_factory is None:
            from slearn.shared.index import SimilarityIndex as index_factory

        self.n_channels = n_channels
        self.config = config or LibraryConfig()
        self.index = index_factory(n_channels, self.config.threshold)
        self.sequences: dict[int, Sequence] = {}
        self.next_id = 0
        self.version = 0
        """Number of changes applied so far: replicas compare it to find gaps."""
        self.counters = LibraryCounters()
        # Per index row: owning sequence, position in it, events left after it, popcount.
        self.row_seq = Growable(np.int64)
        self.row_pos = Growable(np.int16)
        self.row_left = Growable(np.int16)
        self.row_kind = Growable(np.int8)
        self.row_nnz = Growable(np.int32)
        # Per sequence id (ids are dense): weight (nan once removed); for failure records, the
        # key (source id, source position) of the position their first state stands for.
        self.seq_weight = Growable(np.float64)
        self.seq_failure_key = Growable(np.int64)
        self._failures_of: dict[int, set[int]] = {}
        # For plan selection that does not look at every candidate (plans.select_plan_fast):
        # the ids of sequences whose weight changed, in order (readers keep their place;
        # ``weight_log_epoch`` counts restarts of the log), and per row the failure-record
        # rows whose key (seq_failure_key + position) names it, as linked lists.
        self.weight_log = Growable(np.int64)
        self.weight_log_epoch = 0
        self.row_pred_head = Growable(np.int64)
        self.row_pred_next = Growable(np.int64)
        self._pred_pending: dict[int, list[int]] = {}
        self.longest = 0
        """Most rows of any sequence ever added."""
        self._by_suffix: dict[int, tuple[int, ...]] | None = None
        """The writer's (``ingest``'s) map from a (kind, commands after a row) key to the rows
        that have those commands left: the redundancy test's candidates without an index query.
        Built on the first ingest, so replicas, which never ingest, do not hold it."""

    # -- reading -------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.sequences)

    @property
    def n_states(self) -> int:
        return len(self.index)

    def state(self, row: int) -> np.ndarray:
        packed = self.index.packed_rows()[row]
        return np.flatnonzero(np.unpackbits(packed, count=self.n_channels))

    def states_of(self, seq: Sequence) -> list[np.ndarray]:
        return [self.state(int(r)) for r in seq.rows]

    def rows_match(self, state: np.ndarray, rows, threshold: float | None = None) -> np.ndarray:
        """Eq. 1 between ``state`` and each of the stored ``rows``: whether they match at
        ``threshold`` (the library's when None)."""
        rows = np.asarray(rows, dtype=np.int64)
        shared = self.index.overlaps(state, rows)
        m = np.minimum(self.row_nnz.view[rows], len(state)).astype(np.int64)
        return overlap_matches(shared, m, self.config.threshold if threshold is None else threshold)

    def stats(self) -> dict[str, Any]:
        kinds = {k: 0 for k in SEQUENCE_KINDS}
        for s in self.sequences.values():
            kinds[s.kind] += 1
        weights = [s.weight for s in self.sequences.values() if s.kind == SUCCESS]
        return {
            "sequences": len(self.sequences),
            "success_sequences": kinds[SUCCESS],
            "failure_sequences": kinds[FAILURE],
            "states": self.n_states,
            "version": self.version,
            "mean_weight": float(np.mean(weights)) if weights else 0.0,
            **vars(self.counters),
        }

    # -- the rules ---------------------------------------------------------------------

    def ingest(self, episode: Episode) -> list[dict[str, Any]]:
        """Apply one episode's plan outcomes and trails; return the changes made."""
        cfg = self.config
        changes: list[dict[str, Any]] = []
        self.counters.episodes += 1
        for po in episode.plans:
            seq = self.sequences.get(po.seq_id)
            if seq is None:
                self.counters.stale_outcomes += 1
                continue
            if po.success:
                self.counters.reinforced += 1
                weight = min(seq.weight + cfg.reinforce, cfg.max_weight)
                changes.append(self._weight_change(seq, weight, seq.successes + 1, seq.failures))
                continue
            self.counters.weakened += 1
            weight = seq.weight - cfg.weaken
            changes.append(self._weight_change(seq, weight, seq.successes, seq.failures + 1))
            if weight < cfg.floor:
                changes.extend(self._remove_with_failures(seq.id))
                self.counters.pruned += 1
                continue
            if cfg.store_failures and po.end > po.start:
                lo = max(po.start, po.end - cfg.max_length)
                states, commands = episode.states[lo : po.end + 1], episode.commands[lo : po.end]
                if self._redundant(states, commands, FAILURE, source=(po.seq_id, po.offset + lo - po.start)):
                    self.counters.redundant_failure += 1
                else:
                    self.counters.appended_failure += 1
                    changes.append(
                        self._add_change(FAILURE, states, commands, episode.worker, po.seq_id, po.offset + lo - po.start)
                    )
        if episode.goal_reached and episode.moves > 0:
            lo = max(0, episode.moves - cfg.max_length)
            states, commands = episode.states[lo:], episode.commands[lo:]
            if self._redundant(states, commands, SUCCESS):
                self.counters.redundant_success += 1
            else:
                self.counters.appended_success += 1
                changes.append(self._add_change(SUCCESS, states, commands, episode.worker))
        return changes

    def _redundant(self, states, commands, kind: str, source: tuple[int, int] | None = None) -> bool:
        """Whether a stored ``kind`` sequence has a suffix equal to this trail (see module doc).

        The candidates are the rows with the same kind and the same commands left after them
        (:meth:`_suffixes`); every state of the trail must then match the row's at its step.
        A sequence's rows are consecutive, so step k of every candidate is its row + k: each
        state of the trail is compared with all the candidates still in at once.
        """
        rows = self._suffixes().get(suffix_key(KIND_CODE[kind], commands), ())
        if not rows:
            return False
        cand = np.fromiter(rows, np.int64, len(rows))
        cand = cand[self.row_left.view[cand] == len(commands)]  # a hash collision of another length
        packed = states.packed_rows() if isinstance(states, WireStates) else None  # compared as they came
        sizes = None if packed is None else np.bitwise_count(packed).sum(axis=1, dtype=np.int64)
        for k in range(len(states)):
            if not cand.size:
                return False
            step = cand + k
            if packed is None:
                shared, size = self.index.overlaps(states[k], step), len(states[k])
            else:
                shared, size = self.index.overlaps_packed(packed[k], step), sizes[k]
            m = np.minimum(size, self.row_nnz.view[step])
            cand = cand[overlap_matches(shared, m, self.config.duplicate_threshold)]
        for r in cand.tolist():
            seq = self.sequences[int(self.row_seq.view[r])]
            pos = int(self.row_pos.view[r])
            if source is not None and (seq.source, seq.source_offset + pos) != source:
                continue
            if np.array_equal(seq.commands[pos:], commands):  # not a hash collision
                return True
        return False

    def _suffixes(self) -> dict[int, tuple[int, ...]]:
        if self._by_suffix is None:
            self._by_suffix = {}
            for seq in self.sequences.values():
                self._book_suffixes(seq, add=True)
        return self._by_suffix

    def _book_suffixes(self, seq: Sequence, add: bool) -> None:
        """Enter (or take out) every row of ``seq`` that has commands left after it."""
        # Tuples, not lists: nearly every key has one row, and a tuple of ints is left out of
        # the garbage collector's scans (a list never is; a list each row made every full
        # collection of a long-running Engine walk them all).
        by_suffix = self._by_suffix
        for pos, key in enumerate(suffix_keys(KIND_CODE[seq.kind], seq.commands)):
            row = int(seq.rows[pos])
            if add:
                by_suffix[key] = by_suffix.get(key, ()) + (row,)
            else:
                rows = tuple(r for r in by_suffix[key] if r != row)
                if rows:
                    by_suffix[key] = rows
                else:
                    del by_suffix[key]

    # -- changes: made here, replayed by replicas --------------------------------------

    def _add_change(self, kind, states, commands, worker, source=-1, source_offset=0) -> dict[str, Any]:
        # The fields of :meth:`add_of`, in its order (encode_change puts states and commands
        # last): so the Engine keeps this add's encoding as the sequence's in its frozen copy.
        change = {
            "op": "add",
            "id": self.next_id,
            "kind": kind,
            "states": states if isinstance(states, WireStates) else [np.asarray(s) for s in states],
            "commands": np.asarray(commands, dtype=np.int64),
            "weight": self.config.initial_weight,
            "successes": 0,
            "failures": 0,
            "source": int(source),
            "source_offset": int(source_offset),
            "worker": worker,
        }
        self.apply(change)
        return change

    def _weight_change(self, seq: Sequence, weight: float, successes: int, failures: int) -> dict[str, Any]:
        change = {"op": "weight", "id": seq.id, "weight": float(weight), "successes": successes, "failures": failures}
        self.apply(change)
        return change

    def _remove_with_failures(self, seq_id: int) -> list[dict[str, Any]]:
        changes = []
        for fid in sorted(self._failures_of.get(seq_id, ())):
            changes.append({"op": "remove", "id": fid})
            self.apply(changes[-1])
        changes.append({"op": "remove", "id": seq_id})
        self.apply(changes[-1])
        return changes

    def apply(self, change: dict[str, Any]) -> None:
        """Replay one change (the Engine's own, or one received by a replica)."""
        op = change["op"]
        if op == "add":
            self._add(change)
        elif op == "weight":
            seq = self.sequences.get(change["id"])
            if seq is not None:
                seq.weight = float(change["weight"])
                seq.successes, seq.failures = int(change["successes"]), int(change["failures"])
                self.seq_weight.view[seq.id] = seq.weight
                self._log_weight(seq.id)
        elif op == "remove":
            seq = self.sequences.pop(change["id"], None)
            if seq is not None:
                if self._by_suffix is not None:
                    self._book_suffixes(seq, add=False)
                for r in seq.rows:
                    self.index.remove(int(r))
                self.seq_weight.view[seq.id] = np.nan
                self._failures_of.pop(seq.id, None)
                if seq.source >= 0 and seq.source in self._failures_of:
                    self._failures_of[seq.source].discard(seq.id)
        else:
            raise ValueError(f"unknown library change {op!r}")
        self.version += 1

    def _log_weight(self, seq_id: int) -> None:
        if len(self.weight_log) >= 4 * max(len(self.sequences), 1024):  # bounded: readers start over
            self.weight_log.truncate(0)
            self.weight_log_epoch += 1
        self.weight_log.append(seq_id)

    def _link_predictors(self, seq_id: int, rows: np.ndarray, kind: str) -> None:
        """Book which row each row of a failure record predicts to fail, as select_plan reads it."""
        self.row_pred_head.extend_fill(len(rows), -1)
        self.row_pred_next.extend_fill(len(rows), -1)
        self.longest = max(self.longest, len(rows))
        if self._pred_pending:
            for p, r in enumerate(rows):
                for f in self._pred_pending.pop(int(position_key(seq_id, p)), ()):
                    self._link(f, int(r))
        if kind != FAILURE:
            return
        keys = self.seq_failure_key.view[seq_id] + np.arange(len(rows), dtype=np.int64)
        for f, k in zip(rows.tolist(), keys.tolist()):
            target = self.sequences.get(k >> 10)
            if target is not None and (k & 1023) < len(target.rows):
                self._link(f, int(target.rows[k & 1023]))
            elif k >= 0 and k >> 10 > seq_id:  # a sequence not added yet
                self._pred_pending.setdefault(k, []).append(f)

    def _link(self, failure_row: int, row: int) -> None:
        self.row_pred_next.view[failure_row] = self.row_pred_head.view[row]
        self.row_pred_head.view[row] = failure_row

    def _add(self, change: dict[str, Any]) -> None:
        seq_id = int(change["id"])
        if seq_id < self.next_id:
            raise ValueError(f"sequence id {seq_id} already used (next is {self.next_id})")
        states = change["states"]
        commands = np.array(change["commands"], dtype=np.int64)  # its own: not a view of a whole batch's
        packed = states.packed_rows() if isinstance(states, WireStates) else None  # then none is unpacked
        rows = self.index.add_many(states) if packed is None else self.index.add_packed(packed)
        n = len(commands)
        self.row_seq.extend_fill(n + 1, seq_id)
        steps = _STEPS[: n + 1] if n < len(_STEPS) else np.arange(n + 1)
        self.row_pos.extend(steps)
        self.row_left.extend(steps[::-1])
        self.row_kind.extend_fill(n + 1, KIND_CODE[change["kind"]])
        self.row_nnz.extend(self.index.sizes(rows))
        self.seq_weight.extend_fill(seq_id - self.next_id, np.nan)
        self.seq_weight.append(float(change["weight"]))
        self.seq_failure_key.extend_fill(seq_id - self.next_id, -1)
        source = int(change.get("source", -1))
        self.seq_failure_key.append(position_key(source, int(change.get("source_offset", 0))) if source >= 0 else -1)
        self.next_id = seq_id + 1
        seq = Sequence(
            id=seq_id,
            kind=change["kind"],
            rows=np.asarray(rows, dtype=np.int64),
            commands=commands,
            weight=float(change["weight"]),
            successes=int(change.get("successes", 0)),
            failures=int(change.get("failures", 0)),
            source=int(change.get("source", -1)),
            source_offset=int(change.get("source_offset", 0)),
            worker=str(change.get("worker", "")),
        )
        self.sequences[seq_id] = seq
        if self._by_suffix is not None:
            self._book_suffixes(seq, add=True)
        self._link_predictors(seq_id, seq.rows, seq.kind)
        if seq.source >= 0:
            self._failures_of.setdefault(seq.source, set()).add(seq_id)

    # -- snapshots -------------------------------------------------------------------

    def snapshot(self, packed: bool = False) -> dict[str, Any]:
        """The whole library as changes that rebuild it (sequences in id order).

        With ``packed`` each add carries ``packed_states`` (the index's packed rows as one block of bytes)
        instead of sparse ``states``: no unpacking, for the Engine's snapshots of a large library.
        """
        rows = self.index.packed_rows() if packed else None
        adds = [self.add_of(seq, rows) for seq in sorted(self.sequences.values(), key=lambda s: s.id)]
        return {"version": self.version, "next_id": self.next_id, "sequences": adds, "counters": vars(self.counters)}

    def add_of(self, seq: Sequence, packed_rows: np.ndarray | None = None) -> dict[str, Any]:
        """The add change that rebuilds ``seq`` as it is now; with ``packed_rows`` (the index's
        :meth:`packed_rows`) its states as ``packed_states``, one block of packed rows (bytes), else as
        sparse ``states``."""
        add = {
            "op": "add",
            "id": seq.id,
            "kind": seq.kind,
            "commands": seq.commands,
            "weight": seq.weight,
            "successes": seq.successes,
            "failures": seq.failures,
            "source": seq.source,
            "source_offset": seq.source_offset,
            "worker": seq.worker,
        }
        if packed_rows is not None:
            add["packed_states"] = packed_rows[seq.rows].tobytes()
        else:
            add["states"] = self.states_of(seq)
        return add

    @classmethod
    def from_snapshot(cls, snap: dict[str, Any], n_channels: int, config: LibraryConfig | None = None, **kw):
        """The library that :meth:`snapshot` saw: the one way a library is rebuilt.

        ``snap["sequences"]`` is any iterable of add changes in id order (a replica's or a
        restarted Engine's come from ``schemas.decode_snapshot``); ``counters`` is optional.
        """
        lib = cls(n_channels, config, **kw)
        for add in snap["sequences"]:
            lib.apply(add)
        lib.next_id = max(lib.next_id, int(snap["next_id"]))
        lib.version = int(snap["version"])
        for k, v in snap.get("counters", {}).items():
            if hasattr(lib.counters, k):
                setattr(lib.counters, k, int(v))
        return lib

