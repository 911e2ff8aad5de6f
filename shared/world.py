"""The World of BECCA (section II.A.3): the system being learned and controlled.

A World says how many binary sensor channels it has (its :class:`ChannelLayout`) and how
many discrete commands it takes, and steps. It follows the Gymnasium ``Env`` contract:

- ``observation_space = MultiBinary(layout.size)``: the dense 0/1 sensor vector;
- ``action_space = MultiDiscrete([n_magnitudes] * n_actuators)``: one step magnitude index
  per actuator, ``n_magnitudes // 2`` meaning "no step";
- ``reset(seed=, options={"progress": p, ...}) -> obs, info``: a new task start drawn
  from the curriculum progress p in [0, 100] (section II.C.2);
- ``step(action) -> obs, reward, terminated, truncated, info``: ``terminated`` when the
  goal flag is raised, ``truncated`` after ``max_moves`` moves without it (10 in the paper).

Nothing about learning leaks into a World: it never sees the library, the goals or p,
beyond the progress that sets its start distribution. ``info["goal"]`` repeats the goal
flag channel so tools need not know the layout.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from slearn.shared.channels import ChannelLayout

DEFAULT_MAX_MOVES = 10


class World(gym.Env):
    """Base class of every World; subclasses set ``layout``, ``n_actuators``, ``n_magnitudes``
    and ``magnitudes`` (the step each command index stands for, per actuator)."""

    metadata = {"render_modes": ["rgb_array"]}
    layout: ChannelLayout
    n_actuators: int
    n_magnitudes: int
    magnitudes: np.ndarray
    """Shape (n_actuators, n_magnitudes): the position step of each command index."""
    max_moves: int = DEFAULT_MAX_MOVES
    name: str = "world"

    def draw_start(self, seed: int | None, options: dict | None) -> tuple[float, float]:
        """Begin a reset: reseed on ``seed``; the progress p of ``options`` (clipped to
        [0, 100]) and how far out this start lies, a fraction drawn uniformly from [0, p / 100]
        (section II.C.2). Subclasses keep their generator in ``_rng``."""
        gym.Env.reset(self, seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        p = float(np.clip((options or {}).get("progress", 0.0), 0.0, 100.0))
        return p, (self._rng.uniform(0.0, p / 100.0) if p > 0 else 0.0)

    def _declare_spaces(self) -> None:
        self.observation_space = gym.spaces.MultiBinary(self.layout.size)
        self.action_space = gym.spaces.MultiDiscrete([self.n_magnitudes] * self.n_actuators)

    @property
    def null_command(self) -> np.ndarray:
        return np.full(self.n_actuators, self.n_magnitudes // 2, dtype=np.int64)

    def validate_command(self, action: Any) -> np.ndarray:
        cmd = np.asarray(action)
        if cmd.shape != (self.n_actuators,) or not np.issubdtype(cmd.dtype, np.integer):
            raise ValueError(f"command must be {self.n_actuators} integers, got {cmd!r}")
        if np.any(cmd < 0) or np.any(cmd >= self.n_magnitudes):
            raise ValueError(f"command magnitudes must be in [0, {self.n_magnitudes})")
        return cmd.astype(np.int64)

    def describe(self) -> dict[str, Any]:
        """What the protocol exports about a World: its layout and its command space."""
        return {
            "world": self.name,
            "layout": self.layout.to_list(),
            "n_actuators": self.n_actuators,
            "n_magnitudes": self.n_magnitudes,
            "max_moves": self.max_moves,
            "magnitudes": np.asarray(self.magnitudes, dtype=float).tolist(),
        }

    def combine(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The one command that executes ``a`` and ``b`` at once (see :func:`combine_commands`)."""
        return combine_commands(a, b, self.magnitudes)


def combine_commands(a, b, magnitudes) -> np.ndarray:
    """Two subsequent commands as one (the paper's "carelessness", section II.C).

    Each actuator gets the command index whose step is nearest to the sum of the two steps,
    so the combination is right for any step ladder (linear or geometric).
    """
    mags = np.asarray(magnitudes, dtype=float)
    rows = np.arange(len(mags))
    want = mags[rows, np.asarray(a)] + mags[rows, np.asarray(b)]
    return np.abs(mags - want[:, None]).argmin(axis=1).astype(np.int64)
