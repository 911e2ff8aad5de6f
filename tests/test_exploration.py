"""Random commands (shared/exploration.py): the default draw and the sparse one."""

import numpy as np
import pytest

from slearn.shared.exploration import random_command
from slearn.shared.planner import PlannerConfig


def test_default_draws_every_magnitude_as_before():
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    for _ in range(50):
        assert np.array_equal(random_command(a, 7, 33), b.integers(0, 33, 7))


def test_sparse_moves_the_given_share_of_actuators_and_never_by_zero():
    rng = np.random.default_rng(0)
    cmds = np.array([random_command(rng, 7, 33, moving=2 / 7) for _ in range(20_000)])
    moving = cmds != 16
    assert moving.mean() == pytest.approx(2 / 7, abs=0.01)
    # A moving actuator gets each of the 32 non-zero magnitudes about equally often.
    counts = np.bincount(cmds[moving], minlength=33)
    assert counts[16] == 0 and np.delete(counts, 16).min() > 0.8 * moving.sum() / 32


def test_the_setting_is_checked():
    with pytest.raises(ValueError, match="explore_moving"):
        PlannerConfig(explore_moving=0.0)
