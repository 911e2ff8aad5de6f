"""`slearn experiment NAME --quick`: every experiment runs, writes its result and plot, and learns.

The quick budgets are small (mostly the planar world), so the assertions are on the
result's structure and on learning signals that a broken learner would fail (S-Learning
above its start, above Q-learning, above random commands), never on a figure of a run.
"""

from __future__ import annotations

import json
import os

import pytest

from slearn.services import baselines, cli
from slearn.services.experiments.cli import EXPERIMENTS


ARM_SEED = 2
"""The seed of the quick runs whose assertions need the arm to learn within their 1,000-1,500
moves. Seed 1 grasps nothing in its first 1,500 arm moves: what it grasped there before
2026-12-23 were all false grasps (docs/results.md, 1e, "The false grasp")."""


def run_quick(name: str, tmp_path, *extra: str, seed: int = 1) -> dict:
    out = tmp_path / name
    assert cli.main(["experiment", name, "--quick", "--seed", str(seed), "--out", str(out), "--quiet", *extra]) == 0
    doc = json.loads((out / "result.json").read_text())
    assert doc["experiment"] == name and doc["seed"] == seed and doc["quick"] is True
    assert doc["command"].startswith(f"slearn experiment {name} --quick --seed {seed}")
    assert doc["budget"]["moves"] > 0 and doc["results"]["headline"]
    png = out / f"{name}.png"
    assert 5_000 < png.stat().st_size < 200_000
    return doc["results"]


def check_run(run: dict, learner: str) -> None:
    assert run["learner"] == learner and run["moves"] >= run["budget"] and not run["stopped_early"]
    assert set(run["first_reach"]) == {"25", "50", "75", "100"}
    c = run["curve"]
    assert len(c["moves"]) == len(c["p"]) > 10 and c["p"][0] == 0.0 and c["moves"] == sorted(c["moves"])
    assert run["max_p"] >= run["p"] and run["max_p"] == pytest.approx(max(c["p"]), abs=0.5)


def test_help_lists_every_experiment(capsys):
    with pytest.raises(SystemExit):
        cli.main(["experiment", "--help"])
    text = capsys.readouterr().out
    for name in EXPERIMENTS:
        assert name in text


def test_fig4(tmp_path):
    r = run_quick("fig4", tmp_path)
    check_run(r, "slearn")
    assert r["p"] > 20  # far above the start (p = 0); random commands never move p
    reached = [m for m, v in r["first_reach"].items() if v is not None]
    assert "25" in reached and all(r["first_reach"][a] < r["first_reach"][b] for a, b in zip(reached, reached[1:]))
    assert r["library"]["success_sequences"] > 0 and r["paper_moves_to_100"] == 280_000
    # The Planner's counters: plans taken from the library, random commands issued.
    assert r["planner"]["plans_found"] > 0 and 0 < r["planner"]["explored"] < r["moves"]


def test_baseline(tmp_path):
    r = run_quick("baseline", tmp_path)
    check_run(r["runs"]["slearn"], "slearn")
    check_run(r["runs"]["qlearn"], "qlearn")
    assert r["runs"]["slearn"]["budget"] == r["runs"]["qlearn"]["budget"]
    assert r["final_p"]["slearn"] > r["final_p"]["qlearn"] + 10
    assert r["success_per_move"]["slearn"] > r["success_per_move"]["qlearn"]


def test_rematch(tmp_path):
    r = run_quick("rematch", tmp_path)
    for variant in ("execute", "rematch"):
        check_run(r["runs"][variant], "slearn")
        assert r["max_p"][variant] > 10


def test_avoid_failures(tmp_path):
    r = run_quick("avoid-failures", tmp_path)
    for variant in ("replay", "avoid"):
        check_run(r["runs"][variant], "slearn")
        assert r["max_p"][variant] > 10
        assert r["library"][variant]["success_sequences"] > 0


def test_ablation(tmp_path):
    r = run_quick("ablation", tmp_path, "--variants", "default,stick", seed=ARM_SEED)
    assert set(r["runs"]) == {"default", "stick"} and r["variants"]["stick"]["world_config"]["arm_drawing"] == "stick"
    for variant in ("default", "stick"):
        check_run(r["runs"][variant], "slearn")
    # Another drawing of the arm is another state stream: the libraries differ.
    assert r["runs"]["default"]["library"] != r["runs"]["stick"]["library"]
    with pytest.raises(SystemExit, match="unknown variants"):
        cli.main(["experiment", "ablation", "--quick", "--variants", "nope", "--out", str(tmp_path / "x"), "--quiet"])


def test_frontier(tmp_path):
    r = run_quick("frontier", tmp_path, "--variants", "default,sparse-explore", "--trace", "--replay", seed=ARM_SEED)
    assert set(r["runs"]) == {"default", "sparse-explore"} and r["hold"] == 20.0
    for name, run in r["runs"].items():
        check_run(run, "slearn")
        # --trace: every held attempt, with its plans; every success a grasp of the block.
        rows = [json.loads(line) for line in (tmp_path / "frontier" / name / "attempts.jsonl").read_text().splitlines()]
        assert len(rows) == run["held_episodes"] and {"block_offset", "commands", "plans", "on_block"} <= set(rows[0])
        assert run["held_grasps"]["goals"] == sum(x["success"] for x in rows) > 0
        assert run["held_grasps"]["on_block"] == run["held_grasps"]["goals"]
        assert all(0 <= p["start"] <= p["end"] <= len(x["commands"]) for x in rows for p in x["plans"])
        # --replay: each plan at the start replayed without noise; a failed one whose replay failed
        # too has the nearest block place where it would have grasped (or none within reach).
        replayed = [x for x in rows if x["plan_at_start"]]
        assert replayed and all(x["replay"]["success"] == next(p["success"] for p in x["plans"] if p["start"] == 0)
                                for x in replayed)
        assert all("nearest" in x["replay"] for x in replayed if not x["replay"]["success"] and not x["replay"]["quiet"])
        failed = sum(b.get("failed_plans", 0) for b in run["by_fraction"])
        assert failed == sum(not x["replay"]["success"] for x in replayed)
        fractions = run["by_fraction"]
        assert fractions[0]["lo"] == 0.0 and fractions[-1]["hi"] == pytest.approx(0.2)
        # Every held attempt lands in one start-fraction bin and one offset bin.
        assert sum(b["n"] for b in fractions) == sum(b["n"] for b in run["by_offset"]) == run["held_episodes"] == 60
        assert 0.0 <= run["frontier"] <= 0.2 and 0.0 <= run["held_success"] <= 1.0
        assert 0.1 < run["lift_end"] < 0.5
    with pytest.raises(SystemExit, match="--hold"):
        cli.main(["experiment", "frontier", "--quick", "--hold", "0", "--out", str(tmp_path / "x"), "--quiet"])


def test_the_replay_finds_where_a_plan_would_have_grasped():
    from slearn.services.experiments.frontier import Replayer
    from slearn.services.world.arm import ArmWorld

    world = ArmWorld(seed=0)
    twin = Replayer(world)
    try:
        world.reset(options={"progress": 0})
        close = world.null_command.copy()
        close[6] = 0
        plan = [close, close]
        assert twin.row(world.start_q, world.block_xy, plan, success=True) == {"quiet": True}
        away = world.block_xy + [0.0, 0.03]  # 3 cm across the fingers: no grasp
        miss = twin.row(world.start_q, away, plan, success=False)
        assert not miss["quiet"] and miss["nearest"][0] == 0.0 and -0.03 < miss["nearest"][1] <= -0.01
        assert twin.grasps(world.start_q, away + miss["nearest"], plan)
        assert not twin.grasps(world.start_q, away + [0.0, miss["nearest"][1] + 0.01], plan)  # it is the nearest
    finally:
        twin.close()
        world.close()


def test_daisy_chain(tmp_path):
    r = run_quick("daisy-chain", tmp_path)
    for variant in ("single", "chained"):
        check_run(r["runs"][variant], "slearn")
        assert r["max_p"][variant] > 10
    chains = r["chains"]
    assert 0 < chains["found"] <= chains["searches"] and chains["mean_jumps"] >= 1 and chains["mean_moves"] >= 2


def sb3_peers(r: dict) -> set[str]:
    """PPO, in the default learners, when the baselines extra is installed; else skipped, and said so."""
    if baselines.available():
        assert r["learners"] == ["slearn", "qlearn", "ppo"] and r["skipped"] == {}
        return {"ppo"}
    assert r["learners"] == ["slearn", "qlearn"] and "baselines" in r["skipped"]["ppo"]
    return set()


def check_sb3_phase(ph: dict) -> None:
    assert isinstance(ph["moves"], int) and ph["moves"] > 0 and 0 <= ph["successes"] <= ph["moves"]
    assert ph["first_success"] is None or 1 <= ph["first_success"] <= ph["moves"]


# With PPO among the learners a quick run takes longer; the cap only cuts runs short on a busy
# machine, and these tests assert learning, so they get more room than the quick default.
ROOM = ("--minutes", "8")


def test_changing_goals(tmp_path):
    r = run_quick("changing-goals", tmp_path, *ROOM)
    peers = sb3_peers(r)
    assert r["goal"]["kind"] == "channels" and len(r["goal"]["active"]) == 1
    assert r["goal_choice"]["stored_state_fraction"] > 0
    new, again = r["phases"]["new_goal"], r["phases"]["grasp_again"]
    assert set(new) == {"slearn", "slearn_chain", "qlearn", "random"} | peers and set(again) == {"slearn", "qlearn"} | peers
    assert set(r["training"]) == {"slearn", "qlearn"} | peers
    for ph in (*new.values(), *again.values()):
        assert ph["moves"] >= r["training"]["slearn"]["budget"] // 10 and ph["p"] == r["eval_progress"]
    for name in peers:
        check_run(r["training"][name], name)
        check_sb3_phase(new[name]), check_sb3_phase(again[name])
    # The library serves the new goal at once: far better than Q-learning and random commands.
    assert new["slearn"]["first_success"] is not None
    assert new["slearn"]["success_rate"] > 1.5 * max(new["qlearn"]["success_rate"], new["random"]["success_rate"])
    assert again["slearn"]["success_rate"] > again["qlearn"]["success_rate"]


def test_robustness(tmp_path):
    r = run_quick("robustness", tmp_path, *ROOM, seed=ARM_SEED)
    peers = sb3_peers(r)
    assert set(r["results"]) == {"frozen joint", "failed sensor", "misaligned camera", "obstruction"}
    for per in r["results"].values():
        assert {"slearn", "qlearn"} | peers <= set(per)
        for learner in ("slearn", "qlearn", *peers):
            case = per[learner]
            assert 0 <= case["before"] <= 1 and 0 <= case["right_after"] <= 1
            assert case["before_phase"]["moves"] >= 100 and case["after_phase"]["moves"] >= 1
            assert case["recovered_at"] is None or case["recovered_at"] <= case["moves_after"]
        for learner in peers:
            check_sb3_phase(per[learner]["before_phase"]), check_sb3_phase(per[learner]["after_phase"])
    # Every learner is measured at a progress all of them trained at.
    assert r["cases"]["slearn"] == r["eval_progress"] == round(max(0.0, min(t["p"] for t in r["training"].values())), 2)
    # Trained S-Learning succeeds more often than trained Q-learning before the faults.
    mean = lambda k: sum(per[k]["before"] for per in r["results"].values()) / len(r["results"])
    assert mean("slearn") > mean("qlearn")
    assert r["training"]["slearn"]["library"]["success_sequences"] > 0


def test_learners_flag(tmp_path):
    with pytest.raises(SystemExit, match="unknown learners nope"):
        cli.main(["experiment", "robustness", "--quick", "--learners", "slearn,nope", "--out", str(tmp_path / "x"),
                  "--quiet"])
    with pytest.raises(SystemExit, match="needs slearn"):
        cli.main(["experiment", "changing-goals", "--quick", "--learners", "qlearn", "--out", str(tmp_path / "y"),
                  "--quiet"])


def test_pooling(tmp_path):
    r = run_quick("pooling", tmp_path)
    assert set(r["runs"]) == {"1", "2"}
    for n, run in r["runs"].items():
        assert run["moves"] >= 4_000 and set(run["exit_codes"].values()) == {0}
        assert run["max_p"] > 5  # the pooled workers learnt, p moved well off 0
        assert len(run["curve"]["moves"]) == len(run["curve"]["seconds"]) == len(run["curve"]["p"]) > 2
    # One engine, one library, fed by both workers.
    assert set(r["runs"]["2"]["library_workers"]) == {"w0", "w1"}
    assert r["compare_at_p"] is None or str(r["compare_at_p"]) in r["runs"]["1"]["moves_to"]
    # The pool's curriculum by default: one p, and the moves it had counted at each mark.
    assert r["scope"] == "pool" and all(run["pool"] for run in r["runs"].values())
    assert set(r["marks"]["2"]) == {"25", "50", "100"} and r["marks"]["1"]["25"]["efficiency"] in (None, 1.0)
    assert r["runs"]["1"]["planners"] == 1 and r["runs"]["2"]["planners"] == min(2, os.cpu_count())
    # What `--seeds` writes from its seeds' results (here this one run, as seeds 0 and 1).
    from slearn.services.experiments import pooling

    doc = {"command": "slearn experiment pooling --quick --seeds 0,1",
           "seeds": [{"ok": True, "seed": s, "commit": None, "results": r} for s in (0, 1)]}
    assert pooling.aggregate(tmp_path, doc).startswith("to p 50 (medians, a pool that never got there counted worst)")
    out = json.loads((tmp_path / "pooling.json").read_text())
    assert {(x["workers"], x["seed"]) for x in out["seeds"]} == {(1, 0), (2, 0), (1, 1), (2, 1)}
    one, two = out["summary"]["1"], out["summary"]["2"]
    assert one["moves_to_25"]["n"] == 2 and one["efficiency_25"]["median"] in (None, 1.0)
    assert two["moves_per_s"]["median"] == r["runs"]["2"]["moves_per_s"]
    assert (two["wall_ratio_25"]["median"] is None) == (r["runs"]["2"]["seconds_to"]["25"] is None
                                                        or r["runs"]["1"]["seconds_to"]["25"] is None)
    assert 5_000 < (tmp_path / "pooling.png").stat().st_size < 300_000
    assert two["p_at_50000"]["median"] is None  # a quick run ends far below 50,000 moves
    assert "median_never_worst" in two["efficiency_50"] and "median_never_worst" in two["wall_ratio_50"]


def test_pooling_counts_a_pool_that_never_got_there_as_the_worst():
    from slearn.services.experiments.pooling import never_worst

    def rec(base, eff, wall):
        return {"base_moves_to_50": base, "efficiency_50": eff, "wall_ratio_50": wall}

    recs = [rec(40_000, 2.0, 0.5), rec(40_000, 0.5, 1.5), rec(40_000, None, None), rec(None, None, None)]
    # The seed whose one World never got there is left out; of the other three the pool that
    # never did ranks last, so the middle one is the worse of the two that did.
    assert never_worst(recs, "50") == (0.5, 1.5)
    # Over the two that did, the plain median would say 1.25 and 1.0.
    assert never_worst(recs[:1] + recs[2:], "50") == (2.0, 0.5)  # lower middle of two: the one that reached
    assert never_worst([rec(40_000, None, None)], "50") == (None, None)


def test_pooling_p_at_equal_moves_is_the_mean_over_the_window():
    from slearn.services.experiments.pooling import p_near

    c = {"moves": [0, 40_000, 45_000, 50_000, 60_000], "p": [0.0, 10.0, 20.0, 30.0, 90.0]}
    assert p_near(c, 50_000, 10_000) == 25.0  # (40,000, 50,000]: 45,000 and 50,000
    assert p_near(c, 60_000, 10_000) == 90.0
    assert p_near(c, 70_000) is None  # the run never got there


def test_pooling_sim(tmp_path):
    """The quick pool's learning checks were set on the learner of their time (plans by
    fewest moves, random commands where nothing matches), which the settings file gives:
    with today's defaults the pool of 4 on seed 1 reaches p = 25 only after 3,700 moves,
    past the quick budget. The runs take the command's settings (no guess was made)."""
    settings = tmp_path / "settings.toml"
    settings.write_text('[planner]\nselect = "length"\nguess = false\n')
    r = run_quick("pooling-sim", tmp_path, "--settings", str(settings))
    runs = {(x["workers"], x["delay"]): x for x in r["runs"]}
    assert all(x["guessed"] == 0 for x in r["runs"])
    assert set(runs) == {(1, 0), (4, 0), (1, 1000), (4, 1000)}
    for (n, d), run in runs.items():
        assert run["moves"] >= 2_500 and not run["stopped_early"] and run["seed"] == 1
        assert run["ingested"] + run["pending"] == run["episodes"] > 0
        assert 0 <= run["plans_failed_stale"] <= run["plans_failed"]
        for mark, total in run["moves_to"].items():
            per = run["moves_per_world_to"][mark]
            assert per == total is None or per == pytest.approx(total / n)
        c = run["curve"]
        assert len(c["moves"]) == len(c["p"]) > 10 and c["moves"] == sorted(c["moves"]) and c["p"][0] == 0.0
    for n in (1, 4):
        fresh, stale = runs[(n, 0)], runs[(n, 1000)]
        assert fresh["pending"] == 0 and stale["pending"] > 0  # d moves of episodes still on their way
        assert fresh["moves_to"]["25"] is not None  # the pool learnt
        assert fresh["max_p"] > stale["max_p"]  # a replica 1,000 moves behind learns slower here
    assert r["moves_to_mean"]["0"]["4"]["25_reached"] == "1/1"


def test_pooling_sim_one_fresh_world_is_slearn_learn():
    """N = 1 with d = 0 takes the serial runner's every decision: same p, same library."""
    from slearn.services.experiments.pooling_sim import Pool
    from slearn.services.runner_serial import LearnConfig, SerialRunner

    serial = SerialRunner(LearnConfig(world="planar", moves=1500, seed=4))
    summary = serial.run()
    pool = Pool(LearnConfig(world="planar"), 1, 0, 4)
    try:
        pool.run(summary["moves"])
        assert pool.moves == summary["moves"] and pool.episodes == [None]  # both ended on an episode's end
        assert pool.curriculum.p == serial.curriculum.p and pool.curriculum.p > 5
        assert pool.library.stats() == serial.library.stats() and len(pool.library) > 0
    finally:
        pool.close()
        serial.close()


def test_pooling_sim_lag_hides_the_library():
    """Episodes wait d pooled moves: with d beyond the run, no Planner ever finds a plan."""
    from slearn.services.experiments.pooling_sim import Pool
    from slearn.services.runner_serial import LearnConfig

    pool = Pool(LearnConfig(world="planar"), 3, 10**6, 2)
    try:
        pool.run(900)
        ended = sum(r.control.episodes for r in pool.runners)
        assert ended > 0 and len(pool.lag.pending) == ended and len(pool.library) == 0
        assert sum(r.learner.plans_found for r in pool.runners) == 0
        pool.lag.release(pool.moves + 10**6)
        assert len(pool.library) > 0 and not pool.lag.pending
    finally:
        pool.close()


def test_a_failed_plan_is_stale_when_it_began_after_its_sequence_failed_and_before_the_library_knew():
    from types import SimpleNamespace

    from slearn.services.experiments.pooling_sim import ReplicaLag
    from slearn.shared.episode import PlanOutcome

    ingested = []
    lag = ReplicaLag(SimpleNamespace(ingest=ingested.append), delay=0, workers=2)

    def episode(ended, *plans):  # five moves; a World moves every second pooled move
        lag.submit(SimpleNamespace(states=[None] * 6, plans=[PlanOutcome(*p) for p in plans]), ended)

    episode(100, (7, 0, 0, 3, 3, False))  # failed at pooled move 100 - 2 * 2 = 96, known at 100
    episode(104, (7, 0, 2, 3, 5, False), (8, 0, 0, 2, 2, True))  # began at 98: the failure had happened, unknown
    episode(130, (7, 0, 0, 3, 3, False))  # began at 120, when the library knew
    episode(140, (9, 0, 1, 3, 4, False))  # another sequence's first failure
    assert len(ingested) == 4 and lag.plans_failed == 4 and lag.plans_failed_stale == 1


def test_the_start_tally_counts_where_attempts_began_over_the_run_and_its_last_window():
    from slearn.services.runner_serial import StartTally

    tally = StartTally(bins=4, window=100)
    assert tally.summary() is None
    for moves, fraction, ok, planned in ((10, 0.0, True, True), (60, 0.3, False, False), (150, 0.99, True, True),
                                         (200, 1.0, False, True)):
        tally.add(fraction, ok, moves, planned)
    got = tally.summary()
    assert got["bins"] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert got["attempts"] == [1, 1, 0, 2] and got["successes"] == [1, 0, 0, 1]
    assert got["window_attempts"] == [0, 0, 0, 2] and got["window_successes"] == [0, 0, 0, 1]  # ended after move 100
    assert got["window_planned"] == [0, 0, 0, 2] and got["window_planned_successes"] == [0, 0, 0, 1]
