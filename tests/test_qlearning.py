"""The Q-learning baseline breaks ties among all commands, untried ones at the default value.

An epsilon-greedy learner that took the greedy command only among the commands it had
already tried in a state would repeat its first try there (the value of a move that did
not reach the goal stays 0, as does every untried command's). These tests fail on such a
learner: where the best tried value is the default, every command of that value is
equally likely, on a space of four commands as on the arm's 33^7.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from slearn.shared.agent import Agent
from slearn.shared.goals import flag_goal
from slearn.shared.qlearning import QConfig, QLearner, RandomLearner, state_key

STATE = np.array([0], dtype=np.uint32)


def learner(n_actuators: int, n_magnitudes: int, values: dict[int, float], seed: int = 0, epsilon: float = 0.0):
    """A learner in one state whose tried commands (single-actuator indices) have ``values``."""
    q = QLearner(Agent(flag_goal(99)), n_actuators, n_magnitudes, QConfig(epsilon=epsilon), seed=seed)
    q.begin_episode(STATE)
    q.q[q._key] = {np.full(n_actuators, c, dtype=np.int64).tobytes(): v for c, v in values.items()}
    return q


def picks(q: QLearner, n: int) -> Counter:
    return Counter(tuple(q.act(STATE).tolist()) for _ in range(n))


def test_an_untried_command_ties_with_a_tried_one_of_default_value():
    counts = picks(learner(1, 4, {0: 0.0}), 4000)
    assert set(counts) == {(0,), (1,), (2,), (3,)}
    for c in counts.values():
        assert 850 < c < 1150  # 1,000 each expected; sd about 27


def test_the_best_value_wins_when_it_beats_the_default():
    assert picks(learner(1, 4, {2: 0.5, 0: 0.0}), 200) == Counter({(2,): 200})


def test_uniform_over_the_best_set_and_never_a_worse_command():
    # Command 1 is below the default: the best set is {0 (tried at 0), 2, 3 (untried)}.
    counts = picks(learner(1, 4, {0: 0.0, 1: -0.1}), 3000)
    assert set(counts) == {(0,), (2,), (3,)}
    for c in counts.values():
        assert 850 < c < 1150


def test_every_command_tried_picks_among_the_best():
    counts = picks(learner(1, 3, {0: -0.2, 1: -0.1, 2: -0.1}), 600)
    assert set(counts) == {(1,), (2,)} and min(counts.values()) > 200


def test_the_arm_command_space_is_sampled_not_enumerated():
    q = learner(7, 33, {5: 0.0})
    cmds = [tuple(q.act(STATE).tolist()) for _ in range(300)]
    assert len(set(cmds)) > 290 and all(len(c) == 7 and max(c) < 33 for c in cmds)


def test_a_terminal_state_without_the_goal_has_no_future():
    q = QLearner(Agent(flag_goal(99)), 1, 2, QConfig(epsilon=0.0, alpha=1.0), seed=0)
    here, there = np.array([0], dtype=np.uint32), np.array([1], dtype=np.uint32)
    q.q[state_key(there)] = {np.array([0], dtype=np.int64).tobytes(): 0.9}
    for terminated, want in ((False, 0.9 * 0.9), (True, 0.0)):
        q.begin_episode(here)
        cmd = q.act(here)
        q.observe(there, terminated=terminated)
        assert q.q[state_key(here)][cmd.tobytes()] == pytest.approx(want)


# -- learning: a corridor where the goal is five steps to the right --------------------------

LENGTH, GOAL_FLAG, MAX_MOVES = 6, 6, 20


def corridor_success(agent_factory, episodes: int) -> list[bool]:
    """Episodes on a corridor: positions 0..5, command 0 steps left, 1 right, 2 stays."""
    agent = Agent(flag_goal(GOAL_FLAG))
    learner_ = agent_factory(agent)
    outcome = []
    for _ in range(episodes):
        pos = 0
        state = np.array([pos], dtype=np.uint32)
        learner_.begin_episode(state)
        reached = False
        for _ in range(MAX_MOVES):
            cmd = int(learner_.act(state)[0])
            pos = min(max(pos + (1 if cmd == 1 else -1 if cmd == 0 else 0), 0), LENGTH - 1)
            state = np.array([pos, GOAL_FLAG] if pos == LENGTH - 1 else [pos], dtype=np.uint32)
            reached = learner_.observe(state)
            if reached:
                break
        learner_.end_episode()
        outcome.append(reached)
    return outcome


def test_q_learning_learns_the_corridor_and_beats_random_commands():
    for seed in range(3):
        q = corridor_success(lambda a: QLearner(a, 1, 3, seed=seed), 400)
        r = corridor_success(lambda a: RandomLearner(a, 1, 3, seed=seed), 400)
        late_q, late_r = np.mean(q[-100:]), np.mean(r[-100:])
        assert late_q > 0.8 and late_q > late_r + 0.3, (seed, late_q, late_r)


def test_q_learning_learns_the_deterministic_lake_where_first_tries_fall_into_holes():
    """FrozenLake without slipping: repeating a first try that fell into a hole never learns."""
    from test_gym_world import DETERMINISTIC_LAKE, late_success

    for seed in range(3):
        q, _ = late_success("gym:FrozenLake-v1", "qlearn", 6000, seed, **DETERMINISTIC_LAKE)
        r, _ = late_success("gym:FrozenLake-v1", "random", 6000, seed, **DETERMINISTIC_LAKE)
        assert q > r + 0.3, (seed, q, r)
