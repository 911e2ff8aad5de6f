"""Task progress and its curriculum, the paper's Eq. 2 (section II.C.2).

    p_hat = p + alpha * (min(n_s, 2 * n_t) - n_t)

n_s is the number of successful target reaches in the last 100 moves, n_t = 5 a threshold,
alpha = 0.0025 an adaptation rate. p is updated after every move and clamped to [0, 100].
The World draws each task start uniformly from [0, p] (the World's ``reset`` does it).

Whose moves: with ``scope = "pool"`` (the default) every World of a run is one body of one
robot, and Eq. 2 runs once over the pooled stream of moves, in the order the S-Learning
Engine ingests their episodes (:meth:`Curriculum.update_episode`); every World draws its
starts from that one p. With ``scope = "world"`` each World keeps its own p, as the paper's
single arm does. One World alone is the same under both.
"""

from __future__ import annotations

import itertools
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
    scope: str = "pool"
    """Whose moves Eq. 2 counts: "pool" (every World's, one p for all) or "world" (each its own p)."""

    def __post_init__(self):
        if self.scope not in SCOPES:
            raise ValueError(f"[curriculum] scope must be one of {SCOPES}, got {self.scope!r}")


SCOPES = ("pool", "world")


def _steps(p: float, delta: float, k: int, lo: float, hi: float) -> float:
    """k moves of Eq. 2 with one step ``delta``: p + delta, held in [lo, hi], k times over
    (added one by one, as move by move; once held at a bound, a step of one sign keeps it there)."""
    if delta > 0:
        for _ in range(k):
            p += delta
            if p > hi:
                return hi
    elif delta < 0:
        for _ in range(k):
            p += delta
            if p < lo:
                return lo
    return p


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
        return self.update_episode(1, success)

    def update_episode(self, moves: int, reached: bool) -> float:
        """Record the moves of one episode in order: each but the last missed the goals, the last
        reached them when ``reached``; the new p."""
        c, window = self.config, self._window
        p, n_s = self.p, self.n_s
        alpha, n_t, cap, lo, hi = c.alpha, c.n_t, 2 * c.n_t, c.p_min, c.p_max
        # Move i pushes the window's oldest flag out once the window is full: the old flags in
        # order, then this episode's own, which are misses (its one success comes last). So
        # n_s (and with it Eq. 2's step) changes only at the moves where an old success
        # leaves and at a last move that succeeds; between two such moves the step is one.
        free = window.maxlen - len(window)
        changes = {free + j: -1 for j, old in enumerate(itertools.islice(window, 0, max(0, moves - free))) if old}
        if reached and moves:
            changes[moves - 1] = changes.get(moves - 1, 0) + 1
        at = 0
        for i, change in changes.items():  # in the order of the moves: the keys were made so
            p = _steps(p, alpha * (min(n_s, cap) - n_t), i - at, lo, hi)
            n_s += change
            at = i
        p = _steps(p, alpha * (min(n_s, cap) - n_t), moves - at, lo, hi)
        if moves:
            window.extend(itertools.repeat(False, moves - 1))
            window.append(reached)
        self.p, self.n_s = p, n_s
        self.moves += moves
        return p

    def state(self) -> dict:
        """What restores this curriculum (:meth:`restore`): p, the moves counted, the window."""
        return {"p": self.p, "moves": self.moves, "window": bytes(self._window)}

    @classmethod
    def restore(cls, config: CurriculumConfig | None, state: dict | None) -> Curriculum:
        """The curriculum :meth:`state` described (a fresh one for None); ValueError when malformed."""
        cur = cls(config)
        if state is None:
            return cur
        p, moves, window = state.get("p"), state.get("moves"), state.get("window")
        c = cur.config
        if (not isinstance(p, (int, float)) or isinstance(p, bool) or not c.p_min <= p <= c.p_max
                or not isinstance(moves, int) or isinstance(moves, bool) or moves < 0
                or not isinstance(window, bytes) or len(window) > c.window or set(window) - {0, 1}):
            raise ValueError(f"not a curriculum state: {state!r:.200}")
        cur.p, cur.moves = float(p), moves
        cur._window.extend(bool(b) for b in window)
        cur.n_s = sum(window)
        return cur

    @property
    def success_rate(self) -> float:
        """Successes per move over the window (n_s / window length so far)."""
        return self.n_s / len(self._window) if self._window else 0.0


def step(p: float, n_s: int, alpha: float = 0.0025, n_t: int = 5, p_min: float = 0.0, p_max: float = 100.0) -> float:
    """One application of Eq. 2, clamped to [p_min, p_max]."""
    p_hat = p + alpha * (min(n_s, 2 * n_t) - n_t)
    return min(max(p_hat, p_min), p_max)


@dataclass
class PoolProgress:
    """The pool's curriculum (Eq. 2 over every World's moves) as last heard from where it runs."""

    p: float | None = None
    """The pool's p; None until first heard."""
    n_s: int = 0
    """Successes in the pool's last ``window`` moves."""
    moves: int = 0
    """Moves the pool's Eq. 2 has counted."""


class PoolShare:
    """One World's part in the pooled curriculum (scope "pool", section II.C.2 over the pool).

    Its starts are drawn from the pool's p, which Eq. 2 moves where the moves are pooled; the
    World's own moves fill only its own window of successes (``success_rate``), not p.
    """

    def __init__(self, pool: PoolProgress, config: CurriculumConfig | None = None):
        self.pool = pool
        self._own = Curriculum(config)

    @property
    def p(self) -> float:
        return self._own.config.p_start if self.pool.p is None else self.pool.p

    def update(self, success: bool) -> float:
        self._own.update(success)
        return self.p

    @property
    def n_s(self) -> int:
        return self._own.n_s

    @property
    def success_rate(self) -> float:
        return self._own.success_rate
