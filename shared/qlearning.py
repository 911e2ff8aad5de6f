"""The baseline: tabular Q-learning over the same states and commands (section I.A).

The paper sets S-Learning beside temporal-difference methods such as Q-learning. This is
that baseline, run behind the same interface as the S-Learning Planner (``begin_episode``,
``act``, ``observe``, ``end_episode``) on the same World and curriculum: states are hashed
exactly (a state never seen before has no values, however similar it is to one that has),
commands are the World's discrete commands, reward 1 when the Agent's goals are reached.
Q-learning learns one fixed goal; when the goals change its table is for the old ones.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from slearn.shared.agent import Agent


@dataclass
class QConfig:
    """Q-learning's knobs."""

    alpha: float = 0.5
    """Learning rate."""
    gamma: float = 0.9
    """Discount per move."""
    epsilon: float = 0.1
    """Chance of a random command in a state that has values."""


DEFAULT_VALUE = 0.0
"""The value of a command never tried in a state (the table holds only tried ones)."""

_BATCH = 64
"""Random commands drawn at once when sampling among the untried ones."""


def state_key(state: np.ndarray) -> bytes:
    return hashlib.blake2b(np.asarray(state, dtype=np.uint32).tobytes(), digest_size=12).digest()


class QLearner:
    """Tabular Q-learning with an epsilon-greedy policy, learning online every move.

    The greedy command is drawn uniformly among *all* commands of highest value, the
    untried ones counted at ``DEFAULT_VALUE``. The arm's command space (33^7 commands) is
    never enumerated: only tried commands are stored, and when the untried ones are among
    the best they are reached by rejection sampling (see :meth:`greedy`).
    """

    name = "qlearn"

    def __init__(self, agent: Agent, n_actuators: int, n_magnitudes: int, config: QConfig | None = None, seed=None):
        self.agent = agent
        self.n_actuators = n_actuators
        self.n_magnitudes = n_magnitudes
        self.n_commands = n_magnitudes ** n_actuators
        self.config = config or QConfig()
        self.rng = np.random.default_rng(seed)
        self.q: dict[bytes, dict[bytes, float]] = {}
        self.updates = 0
        self._key: bytes | None = None
        self._cmd: bytes | None = None

    @property
    def table_size(self) -> int:
        return sum(len(v) for v in self.q.values())

    def begin_episode(self, state: np.ndarray, progress: float = 0.0) -> None:
        self._key = state_key(state)

    def act(self, state: np.ndarray) -> np.ndarray:
        values = self.q.get(self._key)
        if not values or self.rng.random() < self.config.epsilon:
            cmd = self.rng.integers(0, self.n_magnitudes, self.n_actuators)
        else:
            cmd = self.greedy(values)
        self._cmd = np.asarray(cmd, dtype=np.int64).tobytes()
        return np.frombuffer(self._cmd, dtype=np.int64).copy()

    def greedy(self, values: dict[bytes, float]) -> np.ndarray:
        """A command of highest value, uniformly among all of them (untried at the default).

        If the best tried value beats the default, or every command has been tried, the
        best are all in ``values``: pick one of them. Otherwise the best set is every
        untried command plus the tried ones at the default value (none, if the best tried
        value is below it). A command drawn uniformly from the whole space and kept only
        if it is in that set is a uniform draw from the set (rejection sampling); the set
        holds at least the untried commands, so on the arm the first draw is almost always
        kept, and on a small space the expected number of draws is at most
        ``n_commands / (n_commands - len(values))``.
        """
        best = max(values.values())
        if best > DEFAULT_VALUE or len(values) >= self.n_commands:
            ties = [c for c, v in values.items() if v == best]
            return np.frombuffer(ties[int(self.rng.integers(len(ties)))], dtype=np.int64)
        while True:
            for cmd in self.rng.integers(0, self.n_magnitudes, (_BATCH, self.n_actuators), dtype=np.int64):
                if values.get(cmd.tobytes(), DEFAULT_VALUE) >= DEFAULT_VALUE:
                    return cmd

    def value(self, key: bytes) -> float:
        """max over every command of Q(state, command), untried commands at the default."""
        values = self.q.get(key)
        if not values:
            return DEFAULT_VALUE
        best = max(values.values())
        return best if len(values) >= self.n_commands else max(best, DEFAULT_VALUE)

    def observe(self, next_state: np.ndarray, terminated: bool = False) -> bool:
        """Learn from the move just made; ``terminated``: the World ended the task there.

        A state the task ends in without the goal has no future (target 0). The serial
        runner does not pass ``terminated``; in the Worlds here such a state (a hole of
        FrozenLake, the punished end of the 1-D grid) is never acted from, so it has no
        values and its future is the default 0 all the same.
        """
        reached = self.agent.reached(next_state)
        next_key = state_key(next_state)
        c = self.config
        if reached:
            target = 1.0
        elif terminated:
            target = 0.0
        else:
            target = c.gamma * self.value(next_key)
        row = self.q.setdefault(self._key, {})
        old = row.get(self._cmd, DEFAULT_VALUE)
        row[self._cmd] = old + c.alpha * (target - old)
        self.updates += 1
        self._key = next_key
        return reached

    def end_episode(self):
        return None


class RandomLearner:
    """Random commands only: the floor every learner must beat."""

    name = "random"

    def __init__(self, agent: Agent, n_actuators: int, n_magnitudes: int, seed=None):
        self.agent = agent
        self.n_actuators, self.n_magnitudes = n_actuators, n_magnitudes
        self.rng = np.random.default_rng(seed)

    def begin_episode(self, state, progress: float = 0.0) -> None:
        pass

    def act(self, state) -> np.ndarray:
        return self.rng.integers(0, self.n_magnitudes, self.n_actuators)

    def observe(self, next_state) -> bool:
        return self.agent.reached(next_state)

    def end_episode(self):
        return None
