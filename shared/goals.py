"""Goals of the Agent (section II.A.1), expressed in raw sensor channels.

"Goals can be a specific state, a set of states, or a portion of a state. Multiple, even
conflicting, goals can exist. Goals can change over time." Accordingly:

- :class:`ChannelGoal` is a portion of a state: some channels must be active (and optionally
  some inactive). The arm world's default goal is its goal-flag channel active.
- :class:`StateGoal` is a specific state: the observed state matches it by Eq. 1.
- :class:`AnyStateGoal` is a set of states: any of them matches.
- :class:`GoalSet` holds the goals in force; a state reaches the goals when it satisfies
  any one of them.

Every goal evaluates one sparse state (the hot path) and a block of packed rows at once
(the library's stored states, when goals change), and round-trips through a plain dict so
a Zenoh message can carry it (see docs/protocol.md).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from slearn.shared.channels import pack
from slearn.shared.similarity import DEFAULT_THRESHOLD, match_mask_packed, matches, popcount_rows


def _bit_columns(channels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    channels = np.asarray(channels, dtype=np.int64)
    return channels >> 3, (0x80 >> (channels & 7)).astype(np.uint8)


def _present(state: np.ndarray, channel: int) -> bool:
    i = int(np.searchsorted(state, channel))
    return i < len(state) and int(state[i]) == channel


@dataclass(frozen=True)
class ChannelGoal:
    """A portion of a state: every channel of ``active`` on, every channel of ``inactive`` off."""

    active: tuple[int, ...]
    inactive: tuple[int, ...] = ()
    name: str = ""

    def __post_init__(self):
        object.__setattr__(self, "active", tuple(sorted({int(c) for c in self.active})))
        object.__setattr__(self, "inactive", tuple(sorted({int(c) for c in self.inactive})))
        if not self.active and not self.inactive:
            raise ValueError("a channel goal needs at least one channel")
        # The byte and bit of each channel in a packed row, once (mask_packed runs for every episode).
        object.__setattr__(self, "_columns", tuple((_bit_columns(np.asarray(chans)), want)
                                                   for chans, want in ((self.active, True), (self.inactive, False))
                                                   if chans))
        object.__setattr__(self, "_bits", tuple((c >> 3, 0x80 >> (c & 7), want) for chans, want in
                                                ((self.active, True), (self.inactive, False)) for c in chans))

    def satisfied(self, state: np.ndarray) -> bool:
        """Whether every ``active`` channel is on and every ``inactive`` one off in ``state``
        (sorted channel indices, as every state is)."""
        state = np.asarray(state)
        return all(_present(state, c) for c in self.active) and not any(_present(state, c) for c in self.inactive)

    def mask_packed(self, rows: np.ndarray) -> np.ndarray:
        ok = np.ones(len(rows), dtype=bool)
        for (byte, bit), want in self._columns:
            on = (rows[:, byte] & bit) != 0
            ok &= on.all(axis=1) if want else ~on.any(axis=1)
        return ok

    def satisfied_packed(self, row: np.ndarray) -> bool:
        """``mask_packed`` of one packed row, bit by bit (one episode's last state)."""
        return all(bool(row[byte] & bit) == want for byte, bit, want in self._bits)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "channels", "active": list(self.active), "inactive": list(self.inactive), "name": self.name}


@dataclass(frozen=True)
class StateGoal:
    """A specific state: reached when the observed state matches it (Eq. 1, sigma >= threshold)."""

    state: tuple[int, ...]
    threshold: float = DEFAULT_THRESHOLD
    name: str = ""

    def __post_init__(self):
        object.__setattr__(self, "state", tuple(sorted({int(c) for c in self.state})))
        if not self.state:
            raise ValueError("a state goal needs at least one active channel")

    def satisfied(self, state: np.ndarray) -> bool:
        return matches(np.asarray(self.state), state, self.threshold)

    def mask_packed(self, rows: np.ndarray) -> np.ndarray:
        goal = pack(self.state, 8 * rows.shape[1])
        return match_mask_packed(rows, popcount_rows(rows), goal, self.threshold)

    def satisfied_packed(self, row: np.ndarray) -> bool:
        return bool(self.mask_packed(row[None, :])[0])

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "state", "state": list(self.state), "threshold": self.threshold, "name": self.name}


class _AnyOf:
    """Reached when any of ``members()`` is: a set of states, and the goals in force."""

    def satisfied(self, state: np.ndarray) -> bool:
        return any(g.satisfied(state) for g in self.members())

    def satisfied_packed(self, row: np.ndarray) -> bool:
        return any(g.satisfied_packed(row) for g in self.members())

    def mask_packed(self, rows: np.ndarray) -> np.ndarray:
        out = np.zeros(len(rows), dtype=bool)
        for g in self.members():
            out |= g.mask_packed(rows)
        return out


@dataclass(frozen=True)
class AnyStateGoal(_AnyOf):
    """A set of states: reached when the observed state matches any of them."""

    states: tuple[StateGoal, ...]
    name: str = ""

    def __post_init__(self):
        if not self.states:
            raise ValueError("a state-set goal needs at least one state")

    def members(self) -> tuple[StateGoal, ...]:
        return self.states

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "any", "states": [g.to_dict() for g in self.states], "name": self.name}


Goal = ChannelGoal | StateGoal | AnyStateGoal


def goal_from_dict(d: Any, n_channels: int | None = None) -> Goal:
    """The inverse of ``to_dict``; raises ``ValueError`` on anything malformed."""
    if not isinstance(d, dict):
        raise ValueError("a goal must be a map")
    kind = d.get("kind")
    name = d.get("name", "")
    if not isinstance(name, str):
        raise ValueError("goal name must be a string")

    def channels(key: str, required: bool) -> tuple[int, ...]:
        v = d.get(key, [] if not required else None)
        if not isinstance(v, (list, tuple)) or not all(isinstance(c, int) and not isinstance(c, bool) for c in v):
            raise ValueError(f"goal field {key!r} must be a list of channel indices")
        if n_channels is not None and any(c < 0 or c >= n_channels for c in v):
            raise ValueError(f"goal field {key!r} has a channel outside [0, {n_channels})")
        return tuple(sorted(set(v)))

    def threshold() -> float:
        t = d.get("threshold", DEFAULT_THRESHOLD)
        if not isinstance(t, (int, float)) or isinstance(t, bool) or not 0.0 < float(t) <= 1.0:
            raise ValueError("goal threshold must be a number in (0, 1]")
        return float(t)

    if kind == "channels":
        return ChannelGoal(channels("active", False), channels("inactive", False), name)
    if kind == "state":
        return StateGoal(channels("state", True), threshold(), name)
    if kind == "any":
        states = d.get("states")
        if not isinstance(states, list):
            raise ValueError("goal field 'states' must be a list")
        subs = tuple(goal_from_dict(s, n_channels) for s in states)
        if not all(isinstance(s, StateGoal) for s in subs):
            raise ValueError("a state-set goal holds state goals only")
        return AnyStateGoal(subs, name)
    raise ValueError(f"unknown goal kind {kind!r}")


@dataclass
class GoalSet(_AnyOf):
    """The goals in force (the Agent's output): reached when any goal is satisfied."""

    goals: list[Goal] = field(default_factory=list)

    def __post_init__(self):
        if not self.goals:
            raise ValueError("a goal set needs at least one goal")

    def members(self) -> list[Goal]:
        return self.goals

    def to_list(self) -> list[dict[str, Any]]:
        return [g.to_dict() for g in self.goals]

    @classmethod
    def from_list(cls, items: Any, n_channels: int | None = None) -> "GoalSet":
        if not isinstance(items, list) or not items:
            raise ValueError("goals must be a non-empty list")
        return cls([goal_from_dict(d, n_channels) for d in items])

    @property
    def fingerprint(self) -> str:
        """A short stable id of the goal set, so caches and reports can name it."""
        return hashlib.blake2b(repr(self.to_list()).encode(), digest_size=8).hexdigest()


def flag_goal(channel: int) -> GoalSet:
    """The default goal of a World with a goal flag: that one channel active."""
    return GoalSet([ChannelGoal((int(channel),), name="goal-flag")])
