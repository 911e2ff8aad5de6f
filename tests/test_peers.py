"""`slearn experiment peers --quick`: every learner on two outside tasks, and on the arm, with the same budget."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from test_experiments import run_quick

from slearn.services.baselines import available
from slearn.services.experiments.peers import held_bytes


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


@pytest.mark.parametrize("learners", [("slearn", "qlearn", "random"), ("ppo", "a2c")], ids=["ours", "sb3"])
def test_peers_on_the_arm(tmp_path, learners):
    if "ppo" in learners and not available():
        pytest.skip("needs the baselines extra (Stable-Baselines3)")
    r = run_quick("peers", tmp_path, "--tasks", "arm", "--arm-moves", "300", "--learners", ",".join(learners))
    assert set(r["runs"]) == set(r["table"]) == {"arm"} and r["moves"] == {"arm": 300}
    for learner, (run,) in r["runs"]["arm"].items():
        assert run["moves"] >= 300 and not run["stopped_early"] and run["seed"] == 1
        assert set(run["first_reach"]) == {"25", "50", "75", "100"}
        assert all(v is None or isinstance(v, int) for v in run["first_reach"].values())
        assert run["max_p"] >= run["p"] >= 0 and run["seconds"] > 0 and run["moves_per_s"] > 0
        assert 0 < run["cpu_seconds"] and run["moves_per_cpu_s"] > 0
        c = run["curve"]
        assert c["moves"][0] == 0 and c["moves"][-1] == run["moves"] and len(c["p"]) == len(c["moves"])
        mem = run["memory"]
        assert isinstance(mem["learner_bytes"], int) and mem["peak_rss_mb"] > 50
        assert (mem["learner_bytes"] == 0) is (learner == "random")
        reach = r["table"]["arm"][learner]["first_reach"]
        assert set(reach) == {"25", "50", "75", "100"} and all(s["n"] == 1 for s in reach.values())
    if "slearn" in learners:
        # An arm state seldom repeats: the table holds a 7-actuator command key (56 bytes) per move.
        (q,) = r["runs"]["arm"]["qlearn"]
        assert q["memory"]["learner_bytes"] > 300 * 8 * 7
    png = tmp_path / "peers" / "peers-arm.png"
    assert 5_000 < png.stat().st_size < 300_000


def test_held_bytes_counts_each_buffer_once():
    a = np.zeros(10_000)
    one = held_bytes({"a": a})
    assert a.nbytes < one < a.nbytes + 1_000
    # A view shares its base's buffer, and a second reference is the same object.
    assert held_bytes({"a": a, "view": a[10:], "again": [a]}) < one + 1_000
    assert held_bytes({"a": a, "copy": a.copy()}) > 2 * a.nbytes


def test_task_budgets_are_parsed_and_checked():
    from slearn.services.experiments.peers import _budgets

    assert _budgets("taxi=40000, arm=2000") == {"taxi": 40000, "arm": 2000}
    for bad in ("taxi", "taxi=x", "nope=10", "taxi=0"):
        with pytest.raises(argparse.ArgumentTypeError):
            _budgets(bad)
