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


def state_key(state: np.ndarray) -> bytes:
    return hashlib.blake2b(np.asarray(state, dtype=np.uint32).tobytes(), digest_size=12).digest()


class QLearner:
    """Tabular Q-learning with an epsilon-greedy policy, learning online every move."""

    name = "qlearn"

    def __init__(self, agent: Agent, n_actuators: int, n_magnitudes: int, config: QConfig | None = None, seed=None):
        self.agent = agent
        self.n_actuators = n_actuators
        self.n_magnitudes = n_magnitudes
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
            best = max(values.values())
            ties = [c for c, v in values.items() if v == best]
            cmd = np.frombuffer(ties[int(self.rng.integers(len(ties)))], dtype=np.int64)
        self._cmd = np.asarray(cmd, dtype=np.int64).tobytes()
        return np.frombuffer(self._cmd, dtype=np.int64).copy()

    def observe(self, next_state: np.ndarray) -> bool:
        reached = self.agent.reached(next_state)
        next_key = state_key(next_state)
        c = self.config
        target = 1.0 if reached else c.gamma * max(self.q.get(next_key, {}).values(), default=0.0)
        row = self.q.setdefault(self._key, {})
        old = row.get(self._cmd, 0.0)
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
