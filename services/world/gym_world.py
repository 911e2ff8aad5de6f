"""Any Gymnasium task as a World (section II.A.3): ``make_world("gym:FrozenLake-v1")``.

S-Learning needs binary sensor channels and discrete commands, so a task qualifies when its
observations are ``Discrete``, ``MultiBinary`` or ``MultiDiscrete`` (or a ``Tuple`` of
these, as Blackjack's) and its actions ``Discrete`` or ``MultiDiscrete``:

- every discrete part of an observation becomes a one-of-n channel group (``obs``, or
  ``obs0``, ``obs1``, ... for several parts), a ``MultiBinary`` part a group of its bits;
  a last group ``goal`` is the goal flag, as in every World here;
- a ``Discrete(n)`` action is one actuator of n magnitudes; ``MultiDiscrete(nvec)`` is one
  actuator per entry with ``max(nvec)`` magnitudes each, command index k standing for
  action ``k * nvec[i] // max(nvec)`` (each action covered by an equal share of indices,
  to within one); ``magnitudes`` lists those actions. Commands have no step sizes to add,
  so these Worlds have no ``combine``: the Planner's carelessness is off on them;
- the goal flag comes from a rule the user names (``GymConfig.goal``, see ``GOAL_RULES``;
  default ``terminated-positive``: the task ended with a positive reward). The task ends
  when the flag is raised, even if the env would go on, and the World's reward is the flag
  (1 at the goal, else 0) for every learner alike; the env's own reward is in
  ``info["env_reward"]``;
- a Gymnasium env takes no curriculum progress: ``takes_progress`` is False, and the
  runners keep p at 0 on it (Eq. 2 off; the success rate is still counted);
- ``max_moves`` is the env's own time limit unless ``GymConfig.max_moves`` sets another
  (100 on an env with none).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import gymnasium as gym
import numpy as np

from slearn.services.world import GYM_PREFIX
from slearn.shared.channels import ChannelLayout
from slearn.shared.world import World

UNLIMITED_MAX_MOVES = 100
"""Moves before a cut-off on an env with no time limit of its own (as CliffWalking)."""

GOAL_RULES: dict[str, Callable[[float, bool], bool]] = {
    "terminated-positive": lambda reward, terminated: terminated and reward > 0,
    "terminated": lambda reward, terminated: terminated,
    "positive": lambda reward, terminated: reward > 0,
}
"""When the goal flag is raised, from the env's reward and ``terminated`` of one step."""


@dataclass
class GymConfig:
    """Which Gymnasium task, and what counts as reaching its goal."""

    env_id: str = "FrozenLake-v1"
    """A registered Gymnasium id (``gymnasium.pprint_registry()`` lists them)."""
    goal: str = "terminated-positive"
    """The goal rule, one of GOAL_RULES."""
    max_moves: int = 0
    """Moves before a task is cut off; 0: the env's own limit (its spec's max_episode_steps),
    or UNLIMITED_MAX_MOVES if it has none."""
    env_kwargs: dict = field(default_factory=dict)
    """Keyword arguments of ``gymnasium.make`` (e.g. ``{"is_slippery": False}``)."""

    def __post_init__(self):
        if self.goal not in GOAL_RULES:
            raise ValueError(f"goal rule must be one of {sorted(GOAL_RULES)}, got {self.goal!r}")
        if self.max_moves < 0:
            raise ValueError("max_moves must be >= 0")


def _observation_parts(space: gym.Space) -> list[tuple[str, gym.Space]]:
    parts = list(space.spaces) if isinstance(space, gym.spaces.Tuple) else [space]
    for s in parts:
        if not isinstance(s, (gym.spaces.Discrete, gym.spaces.MultiBinary, gym.spaces.MultiDiscrete)):
            raise ValueError(f"observation part {s} is not Discrete, MultiBinary or MultiDiscrete")
    return parts


class GymWorld(World):
    """A Gymnasium task with discrete observations and actions behind the World interface."""

    combine = None
    """No step sizes to add: no carelessness (see the module docstring)."""
    takes_progress = False

    def __init__(self, config: GymConfig | None = None, seed: int | None = None):
        self.config = c = config or GymConfig()
        kwargs = dict(c.env_kwargs)
        if c.max_moves:
            kwargs["max_episode_steps"] = c.max_moves
        self.env = gym.make(c.env_id, **kwargs)
        self.name = GYM_PREFIX + c.env_id
        self.goal_rule = GOAL_RULES[c.goal]
        self._encoders, groups = self._observation_code(self.env.observation_space)
        self.layout = ChannelLayout([*groups, ("goal", 1)])
        self._declare_actions(self.env.action_space)
        self._declare_spaces()
        spec_limit = self.env.spec.max_episode_steps if self.env.spec else None
        self.max_moves = c.max_moves or spec_limit or UNLIMITED_MAX_MOVES
        self._seed = seed
        self.moves = 0
        self.goal = False

    def _observation_code(self, space: gym.Space):
        """Per observation part, a function from its value to its active channels (offsets local)."""
        parts = _observation_parts(space)
        encoders, groups, offset = [], [], 0
        for k, s in enumerate(parts):
            name = "obs" if len(parts) == 1 else f"obs{k}"
            if isinstance(s, gym.spaces.Discrete):
                groups.append((name, int(s.n)))
                encoders.append(lambda v, o=offset, start=int(s.start): [o + int(v) - start])
                offset += int(s.n)
            elif isinstance(s, gym.spaces.MultiBinary):
                n = int(np.prod(s.shape))
                groups.append((name, n))
                encoders.append(lambda v, o=offset: (o + np.flatnonzero(np.asarray(v).ravel())).tolist())
                offset += n
            else:
                nvec, start = np.asarray(s.nvec).ravel(), np.asarray(s.start).ravel()
                starts = offset + np.concatenate([[0], np.cumsum(nvec)[:-1]])
                for j, n in enumerate(nvec):
                    groups.append((f"{name}_{j}" if len(parts) > 1 else f"obs{j}", int(n)))
                encoders.append(lambda v, st=starts, s0=start: (st + np.asarray(v).ravel() - s0).tolist())
                offset += int(nvec.sum())
        return encoders, groups

    def _declare_actions(self, space: gym.Space) -> None:
        if isinstance(space, gym.spaces.Discrete):
            nvec, start = np.array([int(space.n)]), np.array([int(space.start)])
            self._to_env = lambda a: int(a[0])
        elif isinstance(space, gym.spaces.MultiDiscrete) and len(space.shape) == 1:
            nvec, start = np.asarray(space.nvec, dtype=np.int64), np.asarray(space.start, dtype=np.int64)
            self._to_env = lambda a: a
        else:
            raise ValueError(f"action space {space} is not Discrete or a 1-D MultiDiscrete")
        self.n_actuators = len(nvec)
        self.n_magnitudes = int(nvec.max())
        index = np.arange(self.n_magnitudes)
        self._actions = start[:, None] + (index[None, :] * nvec[:, None]) // self.n_magnitudes
        self.magnitudes = self._actions.astype(float)

    def env_action(self, cmd: np.ndarray):
        """The env's action for a validated command."""
        return self._to_env(self._actions[np.arange(self.n_actuators), cmd])

    # -- Gymnasium API ------------------------------------------------------------------

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None  # the World's seed seeds the env's first task only
        obs, info = self.env.reset(seed=seed)
        self.moves, self.goal = 0, False
        return self._observe(obs), {"goal": False, "progress": 0.0, "env_info": info}

    def step(self, action):
        cmd = self.validate_command(action)
        obs, reward, env_terminated, truncated, info = self.env.step(self.env_action(cmd))
        self.moves += 1
        self.goal = bool(self.goal_rule(float(reward), bool(env_terminated)))
        terminated = bool(env_terminated) or self.goal
        truncated = not terminated and (bool(truncated) or self.moves >= self.max_moves)
        info = {"goal": self.goal, "env_reward": float(reward), "env_terminated": bool(env_terminated),
                "env_info": info}
        return self._observe(obs), float(self.goal), terminated, truncated, info

    def close(self) -> None:
        self.env.close()

    def _observe(self, obs) -> np.ndarray:
        parts = obs if isinstance(self.env.observation_space, gym.spaces.Tuple) else (obs,)
        dense = np.zeros(self.layout.size, dtype=np.int8)
        for enc, value in zip(self._encoders, parts):
            dense[enc(value)] = 1
        dense[self.layout.offset("goal")] = int(self.goal)
        return dense
