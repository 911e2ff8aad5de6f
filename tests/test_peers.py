"""`slearn experiment peers --quick`: every learner on two outside tasks, with the same budget."""

from __future__ import annotations

from test_experiments import run_quick

from slearn.services.baselines import available


def test_peers(tmp_path):
    r = run_quick("peers", tmp_path)
    learners = ["slearn", "qlearn", "ppo", "a2c", "random"] if available() else ["slearn", "qlearn", "random"]
    assert r["learners"] == learners and set(r["table"]) == {"frozenlake", "grid1d"}
    assert bool(r["skipped"]) is not available()
    for task, per in r["runs"].items():
        for learner, runs in per.items():
            (run,) = runs
            assert run["moves"] >= run["budget"] == r["moves"][task] and not run["stopped_early"]
            assert run["late_episodes"] >= 1 and 0 <= run["late_success_rate"] <= 1
        assert set(per) == set(learners)
    t = r["table"]
    # The deterministic lake: S-Learning and Q-learning learn it within 1,000 moves, random commands do not.
    assert {run["p"] for runs in r["runs"]["frozenlake"].values() for run in runs} == {0.0}
    for learner in ("slearn", "qlearn"):
        assert t["frozenlake"][learner]["late_success_rate"]["mean"] > t["frozenlake"]["random"]["late_success_rate"]["mean"] + 0.3
