"""BECCA's one-dimensional grid task: the ring, the eight additive actions, starts from p, learning."""

from __future__ import annotations

import numpy as np
from gymnasium.utils.env_checker import check_env

from slearn.services.world import make_world
from slearn.services.world.grid1d import STEPS, Grid1DConfig, Grid1DWorld


def command(*on: int) -> np.ndarray:
    cmd = np.zeros(len(STEPS), dtype=np.int64)
    cmd[list(on)] = 1
    return cmd


def test_layout_and_command_space():
    w = make_world("grid1d", seed=0)
    assert isinstance(w, Grid1DWorld)
    assert [(g.name, g.size) for g in w.layout.groups] == [("position", 9), ("goal", 1)]
    assert (w.n_actuators, w.n_magnitudes, w.max_moves) == (8, 2, 10) and w.takes_progress
    assert w.magnitudes[:, 1].tolist() == list(STEPS)
    # Two commands at once are the union of their actions.
    assert w.combine(command(0, 2), command(2, 5)).tolist() == command(0, 2, 5).tolist()
    check_env(w, skip_render_check=True)


def test_actions_add_up_around_the_ring_to_the_goal_or_the_punished_position():
    w = Grid1DWorld(Grid1DConfig(jump_fraction=0.0), seed=0)
    goal = w.layout.offset("goal")
    w.reset()
    w.position = 5
    obs, reward, terminated, truncated, info = w.step(command(1, 7))  # +2 - 4: to 3, the goal
    assert (info["position"], reward, terminated, obs[goal]) == (3, 1.0, True, 1)
    w.position = 6
    obs, reward, terminated, truncated, info = w.step(command(0, 2, 3, 4, 5))  # +1+3+4-1-2 = +5: to 2
    assert (info["position"], terminated) == (2, False) and w.layout.from_dense(obs).tolist() == [2]
    w.position = 1
    obs, reward, terminated, truncated, info = w.step(command(1, 3, 4, 6, 7))  # 2+4-1-3-4 = -2: to 8
    assert info["position"] == 8 and info["punished"] and terminated and reward == 0.0
    w.reset()
    w.position = 0
    ends = [w.step(command())[3] for _ in range(10)]  # no action: stays at 0 until the cut-off
    assert ends == [False] * 9 + [True]


def test_starts_follow_progress():
    w = Grid1DWorld(seed=1)

    def starts(p: float) -> tuple[set, set]:
        got = [(w.reset(options={"progress": p})[1]["distance"], w.position) for _ in range(400)]
        return {d for d, _ in got}, {pos for _, pos in got}

    assert starts(0.0) == ({1}, {2, 4})
    assert starts(40.0) == ({1, 2}, {1, 2, 4, 5})
    assert starts(100.0) == ({1, 2, 3, 4}, {0, 1, 2, 4, 5, 6, 7})  # never on 3 (goal) or 8 (punished)


def test_jumps_land_anywhere():
    w = Grid1DWorld(Grid1DConfig(jump_fraction=1.0, max_moves=10_000), seed=2)
    w.reset()
    seen = set()
    for _ in range(500):
        seen.add(w.step(command())[4]["position"])
        if w.position in (3, 8):
            w.reset()
    assert seen == set(range(9))


def test_s_learning_learns_the_grid_and_raises_p():
    from test_gym_world import late_success

    for seed in range(2):
        s, ps = late_success("grid1d", "slearn", 4000, seed)
        r, _ = late_success("grid1d", "random", 4000, seed)
        assert s > r + 0.2 and max(ps) > 10, (seed, s, r, max(ps))
