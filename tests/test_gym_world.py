"""Gymnasium tasks as Worlds: channel groups, actuators, the goal rule, p held at 0, learning."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from slearn.services.runner_serial import LearnConfig, SerialRunner
from slearn.services.world import make_world, world_name
from slearn.services.world.gym_world import GymConfig, GymWorld
from slearn.shared.curriculum_env import EpisodeLog

DETERMINISTIC_LAKE = {"env_kwargs": {"is_slippery": False}}
LEFT, DOWN, RIGHT, UP = range(4)


class Dials(gym.Env):
    """A made-up task with MultiDiscrete observations and actions of unequal sizes: two dials
    whose settings are observed; the goal is both at their last setting."""

    def __init__(self):
        self.observation_space = gym.spaces.MultiDiscrete([3, 5])
        self.action_space = gym.spaces.MultiDiscrete([3, 5])
        self.dials = np.zeros(2, dtype=np.int64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.dials = np.zeros(2, dtype=np.int64)
        return self.dials.copy(), {}

    def step(self, action):
        self.dials = np.asarray(action, dtype=np.int64).copy()
        done = bool((self.dials == [2, 4]).all())
        return self.dials.copy(), float(done), done, False, {}


gym.register("slearn-test/Dials-v0", entry_point=Dials, max_episode_steps=7)


def test_frozen_lake_layout_commands_and_env_checker():
    w = make_world("gym:FrozenLake-v1", seed=3, **DETERMINISTIC_LAKE)
    try:
        assert isinstance(w, GymWorld) and w.name == "gym:FrozenLake-v1"
        assert [(g.name, g.size) for g in w.layout.groups] == [("obs", 16), ("goal", 1)]
        assert (w.n_actuators, w.n_magnitudes, w.max_moves) == (1, 4, 100)
        assert w.combine is None and not w.takes_progress
        check_env(w, skip_render_check=True)
        obs, info = w.reset()
        assert w.layout.from_dense(obs).tolist() == [0] and info["progress"] == 0.0
    finally:
        w.close()


def test_the_goal_rule_and_a_hole():
    w = make_world("gym:FrozenLake-v1", seed=0, **DETERMINISTIC_LAKE)
    goal = w.layout.offset("goal")
    try:
        w.reset()
        for a in (DOWN, DOWN, RIGHT, RIGHT, DOWN):
            obs, reward, terminated, truncated, info = w.step(np.array([a]))
            assert not terminated and reward == 0.0 and obs[goal] == 0
        obs, reward, terminated, truncated, info = w.step(np.array([RIGHT]))
        assert terminated and not truncated and reward == 1.0 and info["goal"] and obs[goal] == 1
        assert w.layout.from_dense(obs).tolist() == [15, goal]
        w.reset()
        w.step(np.array([RIGHT]))
        obs, reward, terminated, truncated, info = w.step(np.array([DOWN]))  # cell 5 is a hole
        assert terminated and reward == 0.0 and not info["goal"] and info["env_terminated"]
    finally:
        w.close()
    # The rule "terminated" counts the hole as the goal too.
    w = make_world("gym:FrozenLake-v1", seed=0, goal="terminated", **DETERMINISTIC_LAKE)
    w.reset()
    w.step(np.array([RIGHT]))
    assert w.step(np.array([DOWN]))[4]["goal"]
    w.close()


def test_tuple_and_multidiscrete_spaces():
    w = make_world("gym:Blackjack-v1", seed=1)
    assert [(g.name, g.size) for g in w.layout.groups] == [("obs0", 32), ("obs1", 11), ("obs2", 2), ("goal", 1)]
    state = w.layout.from_dense(w.reset()[0])
    assert len(state) == 3  # one channel per part
    w.close()
    w = make_world("gym:slearn-test/Dials-v0", seed=1)
    assert [(g.name, g.size) for g in w.layout.groups] == [("obs0", 3), ("obs1", 5), ("goal", 1)]
    assert (w.n_actuators, w.n_magnitudes, w.max_moves) == (2, 5, 7)
    # Dial 0 has 3 settings for 5 command indices: 0, 0, 1, 1, 2; dial 1 one each.
    assert w.magnitudes.tolist() == [[0, 0, 1, 1, 2], [0, 1, 2, 3, 4]]
    w.reset()
    obs, reward, terminated, _, _ = w.step(np.array([3, 1]))
    assert w.layout.from_dense(obs).tolist() == [1, 3 + 1] and not terminated
    obs, reward, terminated, _, info = w.step(np.array([4, 4]))
    assert terminated and info["goal"] and obs[w.layout.offset("goal")] == 1
    check_env(w, skip_render_check=True)
    w.close()


def test_names_and_bad_configs():
    assert world_name("gym:Taxi-v4") == "gym:Taxi-v4" and world_name("grid1d") == "grid1d"
    for bad in ("gym:", "nope", "Gym:Taxi-v4"):
        with pytest.raises(ValueError):
            world_name(bad)
    with pytest.raises(ValueError):
        GymConfig(goal="sometimes")
    with pytest.raises(ValueError, match="not Discrete"):
        GymWorld(GymConfig(env_id="CartPole-v1"))  # Box observations


def test_max_moves_cuts_a_task_off():
    w = make_world("gym:CliffWalking-v1", seed=0, max_moves=5)
    w.reset()
    ends = [w.step(np.array([0]))[3] for _ in range(5)]  # "up" from the start, never the goal
    assert ends == [False] * 4 + [True]
    w.close()


def late_success(world: str, learner: str, moves: int, seed: int, **world_config) -> tuple[float, list[float]]:
    """Success rate over the last fifth of the episodes, and every logged p."""
    runner = SerialRunner(LearnConfig(world=world, learner=learner, moves=moves, seed=seed, world_config=world_config))
    runner.world = log = EpisodeLog(runner.world, runner.agent)
    try:
        runner.run()
    finally:
        runner.close()
    late = log.outcomes[-max(1, len(log.outcomes) // 5):]
    assert log.episodes == runner.episodes and log.successes == runner.successes
    return float(np.mean([r for _, r in late])), [r["p"] for r in runner.metrics.rows]


def test_s_learning_learns_the_deterministic_lake():
    rates = []
    for seed in range(3):
        s, ps = late_success("gym:FrozenLake-v1", "slearn", 6000, seed, **DETERMINISTIC_LAKE)
        r, _ = late_success("gym:FrozenLake-v1", "random", 6000, seed, **DETERMINISTIC_LAKE)
        assert set(ps) == {0.0}  # a Gymnasium task takes no progress: p held at 0
        assert s > r + 0.2, (seed, s, r)
        rates.append(s)
    assert np.mean(rates) > 0.5


def test_cliff_walking_goal_is_the_end_of_the_task():
    """Every CliffWalking move costs -1, the last too: its goal rule is "terminated"."""
    up, right, down = 0, 1, 2
    w = make_world("gym:CliffWalking-v1", seed=0, goal="terminated")
    w.reset()
    obs, _, terminated, _, info = w.step(np.array([right]))  # into the cliff: back to the start
    assert not terminated and not info["goal"] and info["env_reward"] == -100
    assert w.layout.from_dense(obs).tolist() == [36]
    for a in [up] + [right] * 11:
        assert not w.step(np.array([a]))[2]
    obs, reward, terminated, _, info = w.step(np.array([down]))
    assert terminated and info["goal"] and reward == 1.0 and info["env_reward"] == -1
    w.close()
