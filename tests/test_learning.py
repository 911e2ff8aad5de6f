"""S-Learning learns on the fast test world: clearly above random, above where it started."""

import json

import pytest

from slearn.services.runner_serial import LearnConfig, SerialRunner, main
from slearn.shared.metrics import read_jsonl

MOVES = 6000


def run(learner, seed=7, moves=MOVES, **kw):
    runner = SerialRunner(LearnConfig(learner=learner, moves=moves, seed=seed, **kw))
    try:
        return runner.run(), runner
    finally:
        runner.close()


def test_slearning_beats_random_and_its_start():
    s, sr = run("slearn")
    r, _ = run("random")
    start = sr.metrics.rows[0]
    assert start["p"] == 0.0 and start["library"] == 0
    # Progress: the curriculum moved far from 0, random never moves it (it succeeds < 5 / 100 moves).
    assert s["p"] > start["p"] + 10
    assert s["p"] > r["p"] + 10
    # Success: more goals per move than random, though the tasks it faces are harder.
    assert s["successes"] / s["moves"] > 1.5 * r["successes"] / r["moves"]
    lib = s["library_stats"]
    assert lib["success_sequences"] > 10 and lib["reinforced"] > lib["weakened"]
    assert s["plans_found"] > 100


def test_qlearning_baseline_runs_behind_the_same_interface():
    q, runner = run("qlearn", seed=3)
    assert q["moves"] >= MOVES and runner.learner.table_size > 0 and runner.learner.updates >= MOVES


def test_rematch_alternative_learns_too():
    s, _ = run("slearn", seed=5)
    from slearn.shared.planner import PlannerConfig

    m, _ = run("slearn", seed=5, planner=PlannerConfig(rematch=True))
    assert m["p"] > 5 and s["p"] > 5


def test_learn_command_writes_its_run_folder(tmp_path, capsys):
    import argparse

    from slearn.services.runner_serial import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    out = tmp_path / "run"
    args = p.parse_args(["--moves", "800", "--seed", "1", "--out", str(out), "--quiet"])
    assert main(args) == 0
    rows = read_jsonl(out / "metrics.jsonl")
    assert rows[-1]["moves"] >= 800 and {"p", "success_rate", "library", "moves_per_s"} <= set(rows[-1])
    assert (out / "progress.png").stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["learner"] == "slearn" and summary["world"] == "planar"


def test_config_file_sets_defaults_and_rejects_typos(tmp_path):
    import argparse

    from slearn.services.runner_serial import add_arguments, config_from_args

    p = argparse.ArgumentParser()
    add_arguments(p)
    f = tmp_path / "c.toml"
    f.write_text("[library]\nmax_length = 5\n[curriculum]\nalpha = 0.01\n[learn]\nmoves = 10\n")
    cfg = config_from_args(p.parse_args(["--settings", str(f), "--moves", "20"]))
    assert cfg.library.max_length == 5 and cfg.curriculum.alpha == 0.01 and cfg.moves == 20
    f.write_text("[library]\nmax_lenght = 5\n")
    with pytest.raises(ValueError, match="max_lenght"):
        config_from_args(p.parse_args(["--settings", str(f)]))


def test_planar_world_passes_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    from slearn.services.world import make_world

    world = make_world("planar", seed=0)
    check_env(world, skip_render_check=True)
    obs, info = world.reset(seed=3, options={"progress": 0})
    assert obs.shape == (world.layout.size,) and info["start_fraction"] == 0.0


def test_every_goal_on_the_arm_is_a_grasp_of_the_block():
    # The arm world counts the moves that raise its goal flag and those with both fingers on
    # the block; a run's summary carries both, and each success is one such move.
    s, _ = run("slearn", seed=2, world="arm", moves=1000)
    assert s["successes"] >= 10
    assert s["grasps"] == {"goals": s["successes"], "on_block": s["successes"]}
