"""Exploration: the random command the Planner issues when no plan applies (section II).

The paper's learner "issues random commands until the goal is achieved" and leaves open how
a random command is drawn. Two ways are offered, one setting apart (``explore_moving``):

- ``1.0`` (the default): every actuator gets one of its magnitudes uniformly, the zero step
  included, so a random command moves nearly every joint at once.
- below 1: each actuator moves with that probability, by a uniformly drawn non-zero
  magnitude, and the others hold. With 2/7 a command moves two of the arm's seven joints
  on average: a random move then changes the pose along a few joints only, and so lands near
  stored poses more often (docs/results.md, the ablation and the frontier).
"""

from __future__ import annotations

import numpy as np


def random_command(rng: np.random.Generator, n_actuators: int, n_magnitudes: int, moving: float = 1.0) -> np.ndarray:
    """One random command: a magnitude index per actuator (the middle index is the zero step)."""
    if moving >= 1.0:
        return rng.integers(0, n_magnitudes, n_actuators)
    mid = n_magnitudes // 2
    step = rng.integers(0, n_magnitudes - 1, n_actuators)
    step = np.where(step >= mid, step + 1, step)
    return np.where(rng.random(n_actuators) < moving, step, mid)
