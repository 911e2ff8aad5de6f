"""BECCA's one-dimensional grid task as a World (section II.A.3): ``make_world("grid1d")``.

The simplest of the test worlds the original author wrote for BECCA's later versions: an
agent steps forward and backward along a line of nine positions whose ends meet (a ring);
one position is rewarded, another punished, and now and then the agent is bumped to a
random position. Eight binary actions step 1, 2, 3 or 4 positions right and 1, 2, 3 or 4
left; several at once add up. Every position is one well-chosen move from the rewarded one,
so the task tests choosing the right command, with a command space (2^8) much larger than
the state space (9).

Ours, written from that description, is episodic as every World here:

- sensors: ``position`` (one of nine channels) and the ``goal`` flag, raised on the
  rewarded position (the fourth, index 3), which ends the task;
- the punished position (the ninth, index 8) ends the task without the goal (BECCA goes on
  and punishes; an S-Learning agent has goals, not punishments); BECCA also charges a little
  for each step taken, which the moves per success measure here;
- commands: eight actuators of two magnitudes (off, on), ``magnitudes`` holding each one's
  step, so the World's ``combine`` of two commands is the union of their actions;
- after each move, with chance ``jump_fraction`` (BECCA's 0.1) the agent lands on a position
  drawn uniformly, which can be the rewarded or the punished one;
- starts follow the curriculum progress p (section II.C.2): the start is d positions from
  the rewarded one, d drawn from 1 + floor(4 u), u uniform in [0, p/100], on a random side
  (the other side where that is the punished position): p = 0 starts next to it, p = 100
  anywhere;
- resets after ``max_moves`` (10, as the paper's arm) moves without the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slearn.shared.channels import ChannelLayout
from slearn.shared.world import DEFAULT_MAX_MOVES, World

STEPS = (1, 2, 3, 4, -1, -2, -3, -4)
"""The step of each of the eight actions."""


@dataclass
class Grid1DConfig:
    """The 1-D grid task's knobs, BECCA's values by default."""

    positions: int = 9
    rewarded: int = 3
    punished: int = 8
    jump_fraction: float = 0.1
    """Chance per move of landing on a random position."""
    max_moves: int = DEFAULT_MAX_MOVES

    def __post_init__(self):
        if not (0 <= self.rewarded < self.positions and 0 <= self.punished < self.positions):
            raise ValueError("rewarded and punished positions must lie on the line")
        if self.rewarded == self.punished:
            raise ValueError("the rewarded and punished positions must differ")


class Grid1DWorld(World):
    """BECCA's one-dimensional grid task (Gymnasium API)."""

    name = "grid1d"
    takes_progress = True

    def __init__(self, config: Grid1DConfig | None = None, seed: int | None = None):
        self.config = c = config or Grid1DConfig()
        self.layout = ChannelLayout([("position", c.positions), ("goal", 1)])
        self.n_actuators = len(STEPS)
        self.n_magnitudes = 2
        self.max_moves = c.max_moves
        self.magnitudes = np.array([[0.0, float(s)] for s in STEPS])
        self._steps = np.array(STEPS, dtype=np.int64)
        self._declare_spaces()
        self._rng = np.random.default_rng(seed)
        self.position = (c.rewarded + 1) % c.positions
        self.goal = False
        self.moves = 0

    def reset(self, *, seed=None, options=None):
        p, u = self.draw_start(seed, options)
        c = self.config
        d = 1 + min(int(4 * u), 3)
        side = 1 if self._rng.random() < 0.5 else -1
        self.position = (c.rewarded + side * d) % c.positions
        if self.position == c.punished:
            self.position = (c.rewarded - side * d) % c.positions
        self.goal, self.moves = False, 0
        return self._observe(), {"goal": False, "progress": p, "distance": d}

    def step(self, action):
        cmd = self.validate_command(action)
        c = self.config
        self.position = int((self.position + int(self._steps @ cmd)) % c.positions)
        if self._rng.random() < c.jump_fraction:
            self.position = int(self._rng.integers(c.positions))
        self.moves += 1
        self.goal = self.position == c.rewarded
        terminated = self.goal or self.position == c.punished
        truncated = not terminated and self.moves >= self.max_moves
        info = {"goal": self.goal, "position": self.position, "punished": self.position == c.punished}
        return self._observe(), float(self.goal), terminated, truncated, info

    def _observe(self) -> np.ndarray:
        dense = np.zeros(self.layout.size, dtype=np.int8)
        dense[self.position] = 1
        dense[self.layout.offset("goal")] = int(self.goal)
        return dense
