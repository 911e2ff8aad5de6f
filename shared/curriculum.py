"""Task progress and its curriculum, the paper's Eq. 2 (section II.C.2).

    p_hat = p + alpha * (min(n_s, 2 * n_t) - n_t)

n_s is the number of successful target reaches in the last 100 moves, n_t = 5 a threshold,
alpha = 0.0025 an adaptation rate. p is updated after every move and clamped to [0, 100].
The World draws each task start uniformly from [0, p] (the World's ``reset`` does it).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass
class CurriculumConfig:
    """The knobs of Eq. 2, defaults from the paper."""

    alpha: float = 0.0025
    """Adaptation rate alpha."""
    n_t: int = 5
    """Threshold n_t: successes per window at which p holds still."""
    window: int = 100
    """n_s counts the successes of the last this-many moves."""
    p_min: float = 0.0
    """p is clamped to [p_min, p_max] (the paper's [0, 100])."""
    p_max: float = 100.0
    p_start: float = 0.0
    """Progress at the first move."""


class Curriculum:
    """Eq. 2 over a sliding window of moves."""

    def __init__(self, config: CurriculumConfig | None = None):
        self.config = config or CurriculumConfig()
        self.p = float(self.config.p_start)
        self._window: deque[bool] = deque(maxlen=self.config.window)
        self.n_s = 0
        self.moves = 0

    def update(self, success: bool) -> float:
        """Record one move (whether it reached the goal) and return the new p."""
        c = self.config
        if len(self._window) == self._window.maxlen and self._window[0]:
            self.n_s -= 1
        self._window.append(bool(success))
        self.n_s += bool(success)
        self.moves += 1
        self.p = step(self.p, self.n_s, c.alpha, c.n_t, c.p_min, c.p_max)
        return self.p

    @property
    def success_rate(self) -> float:
        """Successes per move over the window (n_s / window length so far)."""
        return self.n_s / len(self._window) if self._window else 0.0


def step(p: float, n_s: int, alpha: float = 0.0025, n_t: int = 5, p_min: float = 0.0, p_max: float = 100.0) -> float:
    """One application of Eq. 2, clamped to [p_min, p_max]."""
    p_hat = p + alpha * (min(n_s, 2 * n_t) - n_t)
    return min(max(p_hat, p_min), p_max)
