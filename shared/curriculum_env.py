"""Eq. 2's curriculum as a Gymnasium wrapper, for learners that run their own loop.

The serial runner applies the curriculum (``shared/curriculum.py``) between moves itself. A
learner such as Stable-Baselines3's PPO steps its env in its own loop, so there the same
rule sits in the env: :class:`CurriculumEnv` passes the current p to every ``reset`` and
updates it from the learner's own successes after every move, with the one
:class:`~slearn.shared.curriculum.Curriculum`. A task ends when the Agent's goals are
reached, as in the serial runner. Every learner thus sees the same curriculum rule.

:class:`EpisodeLog` (the base) only records each task's moves and outcome, so that runs of
every learner report the success rate over their last episodes alike.

A World that takes no progress (``takes_progress = False``, e.g. a Gymnasium task) gets a
curriculum held at p = 0 (:func:`curriculum_for`): its success rate is counted, p stays put.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym

from slearn.shared.agent import Agent
from slearn.shared.curriculum import Curriculum, CurriculumConfig


def curriculum_for(world, config: CurriculumConfig | None = None) -> Curriculum:
    """Eq. 2 with ``config``, or held at p = 0 for a World whose starts take no progress."""
    config = config or CurriculumConfig()
    if not getattr(world, "takes_progress", True):
        config = dataclasses.replace(config, alpha=0.0, p_start=0.0)
    return Curriculum(config)


class EpisodeLog(gym.Wrapper):
    """Records every task's moves and whether the Agent's goals were reached."""

    def __init__(self, world, agent: Agent):
        super().__init__(world)
        self.agent = agent
        self.outcomes: list[tuple[int, bool]] = []
        """(moves, goal reached) per finished task; one cut off by a reset counts as failed."""
        self.moves = 0
        self._open = 0

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.env, name)  # the World's layout, command space, max_moves, ...

    @property
    def episodes(self) -> int:
        return len(self.outcomes)

    @property
    def successes(self) -> int:
        return sum(r for _, r in self.outcomes)

    def reset(self, *, seed=None, options=None):
        if self._open:
            self.outcomes.append((self._open, False))
            self._open = 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        reached = self.agent.reached(self.env.layout.from_dense(obs))
        self.moves += 1
        self._open += 1
        self.moved(reached)
        terminated = bool(terminated) or reached
        if terminated or truncated:
            self.outcomes.append((self._open, reached))
            self._open = 0
        info["reached"] = reached
        return obs, reward, terminated, truncated, info

    def moved(self, reached: bool) -> None:
        """Called after every move with its outcome."""


class CurriculumEnv(EpisodeLog):
    """A World whose starts follow Eq. 2 from the learner's own successes (section II.C.2).

    The seed a learner passes to ``reset`` is ignored: the World was seeded when it was
    made, as in the serial runner, so the same seed gives the same starts to every learner.
    The reward is 1 when the Agent's goals are reached, else 0 (Q-learning's reward).
    """

    def __init__(self, world, agent: Agent, curriculum: Curriculum):
        super().__init__(world, agent)
        self.curriculum = curriculum

    def reset(self, *, seed=None, options=None):
        return super().reset(options={**(options or {}), "progress": self.curriculum.p})

    def step(self, action):
        obs, _, terminated, truncated, info = super().step(action)
        return obs, float(info["reached"]), terminated, truncated, info

    def moved(self, reached: bool) -> None:
        self.curriculum.update(reached)
