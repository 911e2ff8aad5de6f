"""PPO and A2C (Stable-Baselines3) on the same World, seeds, budget and Eq. 2 as every learner.

These run only with the optional extra (``pip install -e '.[baselines]'``); without it they
are skipped, and one test checks that asking for the learner says how to install it.
"""

from __future__ import annotations

import json

import pytest

from slearn.services import baselines
from slearn.services.runner_serial import LearnConfig, make_learner, make_runner
from slearn.shared.agent import Agent
from slearn.shared.curriculum import Curriculum
from slearn.shared.goals import flag_goal


@pytest.mark.skipif(baselines.available(), reason="the baselines extra is installed")
def test_without_the_extra_the_learner_says_how_to_install_it():
    from slearn.services.world import make_world

    world = make_world("grid1d")
    with pytest.raises(RuntimeError, match=r"\.\[baselines\]"):
        make_learner("ppo", world, Agent(flag_goal(world.layout.offset("goal"))), None, LearnConfig(), seed=1)


def replayed_p(outcomes, open_moves: int) -> float:
    """p after applying Eq. 2 to every move of the logged tasks, in order."""
    cur = Curriculum()
    for moves, reached in outcomes:
        for k in range(moves):
            cur.update(reached and k == moves - 1)
    for _ in range(open_moves):
        cur.update(False)
    return cur.p


def run(learner: str, world: str, moves: int, seed: int = 0, **world_config):
    runner = make_runner(LearnConfig(world=world, learner=learner, moves=moves, seed=seed, log_every=250,
                                     world_config=world_config))
    try:
        summary = runner.run()
    finally:
        runner.close()
    return runner, summary


@pytest.mark.parametrize("learner, moves", [("ppo", 2500), ("a2c", 1000)])  # A2C updates every 5 moves: slow
def test_sb3_learner_keeps_the_budget_and_eq2_from_its_own_successes(learner, moves):
    pytest.importorskip("stable_baselines3", reason="needs the baselines extra: pip install -e '.[baselines]'")
    runner, summary = run(learner, "grid1d", moves, seed=4)
    assert isinstance(runner, baselines.Sb3Runner)
    rows = runner.metrics.rows
    assert summary["moves"] == moves and rows[-1]["moves"] == moves and summary["learner"] == learner
    assert [r["moves"] for r in rows[1:-1]] == list(range(250, moves + 1, 250))
    assert set(rows[0]) == {"moves", "seconds", "moves_per_s", "p", "success_rate", "episodes", "successes"}
    out = runner.env.outcomes
    assert summary["episodes"] == len(out) and summary["successes"] == sum(r for _, r in out) > 0
    assert all(0 < m <= 10 for m, _ in out)  # a task ends at the goal, the punished spot or after 10 moves
    open_moves = moves - sum(m for m, _ in out)
    assert 0 <= open_moves < 10
    # The curriculum is Eq. 2 over exactly the learner's own moves and successes.
    assert summary["p"] == pytest.approx(replayed_p(out, open_moves)) and summary["max_p"] > 0


def test_same_seed_same_run():
    pytest.importorskip("stable_baselines3", reason="needs the baselines extra: pip install -e '.[baselines]'")
    a, _ = run("ppo", "gym:FrozenLake-v1", 800, seed=2)
    b, _ = run("ppo", "gym:FrozenLake-v1", 800, seed=2)
    c, _ = run("ppo", "gym:FrozenLake-v1", 800, seed=3)
    assert a.env.outcomes == b.env.outcomes != c.env.outcomes
    assert {r["p"] for r in a.metrics.rows} == {0.0}  # a Gymnasium task takes no progress


def test_slearn_learn_ppo_writes_metrics_and_fig4(tmp_path):
    pytest.importorskip("stable_baselines3", reason="needs the baselines extra: pip install -e '.[baselines]'")
    from slearn.services import cli

    out = tmp_path / "run"
    assert cli.main(["learn", "--world", "gym:FrozenLake-v1", "--learner", "ppo", "--moves", "600", "--seed", "1",
                     "--quiet", "--out", str(out)]) == 0
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["moves"] == 600
    assert json.loads((out / "summary.json").read_text())["learner"] == "ppo"
    assert (out / "progress.png").stat().st_size > 5_000


@pytest.mark.parametrize("learner, phase_moves", [("ppo", 2100), ("a2c", 60)])  # PPO updates after 2,048 moves
def test_a_clone_starts_from_the_trained_weights_and_learns_alone(learner, phase_moves):
    pytest.importorskip("stable_baselines3", reason="needs the baselines extra: pip install -e '.[baselines]'")
    import torch

    from slearn.services.experiments.common import clone_learner, phase

    runner, _ = run(learner, "grid1d", 300, seed=5)
    original = runner.learner
    twin = clone_learner(runner, seed=9)
    assert isinstance(twin, baselines.Sb3Learner) and twin.model is not original.model
    obs, _ = runner.world.reset(options={"progress": 0.0})
    act = lambda who: who.model.predict(obs, deterministic=True)[0].tolist()
    assert act(twin) == act(original)
    weights = lambda who: {k: v.clone() for k, v in who.model.policy.state_dict().items()}
    before = weights(original)
    assert all(torch.equal(before[k], v) for k, v in weights(twin).items())

    tally = phase(runner, twin, phase_moves, p=0.0)
    assert phase_moves <= tally["moves"] < phase_moves + runner.world.max_moves
    assert isinstance(tally["moves"], int) and 0 <= tally["successes"] <= tally["moves"]
    assert twin.model.num_timesteps == 300 + tally["moves"]  # SB3's own loop ran every move of the phase
    after_twin, after_original = weights(twin), weights(original)
    assert any(not torch.equal(before[k], v) for k, v in after_twin.items())
    assert all(torch.equal(before[k], v) for k, v in after_original.items())
    assert original.model.num_timesteps == 300
