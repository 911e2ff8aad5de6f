"""One control step for every runner; an episode cut by a stalled World; Ctrl-C figures.

The step itself runs on the planar world in-process; the stall runs with real processes: a
World stopped with SIGSTOP past the Planner's stall timeout while one of its commands is
outstanding, then continued.
"""

from __future__ import annotations

import json
import os
import signal
import time

from slearn.services.common.cluster import ServiceProcess, wait_until
from slearn.services.planner.service import BACKLOG, STALL_S
from slearn.services.runner_serial import LearnConfig, SerialRunner, run_episode
from slearn.services.world import make_world
from slearn.shared.agent import Agent
from slearn.shared.control import STALE, Control
from slearn.shared.curriculum import Curriculum
from slearn.shared.goals import flag_goal
from slearn.shared.library import SequenceLibrary
from slearn.shared.planner import Planner
from services_harness import local_cluster


def planar_control(seed: int = 0):
    world = make_world("planar", seed=seed)
    agent = Agent(flag_goal(world.layout.offset("goal")))
    library = SequenceLibrary(world.layout.size)
    planner = Planner(library, agent, world.n_actuators, world.n_magnitudes, seed=seed, combine=world.combine)
    return world, library, Control(planner, Curriculum())


def rate_is_moves_over_seconds(row) -> bool:
    """moves_per_s is moves over the time since the run's start (``seconds``, rounded to 1 ms)."""
    moves, seconds = row["moves"], row["seconds"]
    return seconds > 0.0005 and moves / (seconds + 0.0005) <= row["moves_per_s"] <= moves / (seconds - 0.0005)


def test_a_reset_with_a_command_outstanding_cuts_the_episode_and_the_next_one_is_whole():
    world, library, control = planar_control()
    obs, _ = world.reset()
    first = control.step(world.layout.from_dense(obs), 0)
    obs, *_ = world.step(first.command)
    second = control.step(world.layout.from_dense(obs), 1)
    assert second.command is not None and not second.ended  # a command is outstanding
    assert control.cut() is True  # the stall reset: no ValueError, no report
    assert control.cut() is False  # a second reset finds no episode to cut
    assert control.cut_episodes == 1 and control.episodes == 0 and control.moves == 1
    late = world.step(second.command)[0]  # the World answers the command after all
    assert control.step(world.layout.from_dense(late), 2) is STALE
    assert control.moves == 1
    end = run_episode(world, control)
    assert end.ended and control.episodes == 1
    assert end.episode.moves == control.moves - 1 >= 1  # the moves since the cut, none before it
    library.ingest(end.episode)  # the Engine's rules accept it


def test_a_state_for_a_command_not_sent_changes_nothing():
    world, _, control = planar_control()
    obs, _ = world.reset()
    state = world.layout.from_dense(obs)
    assert control.step(state, 3) is STALE  # no episode begun
    control.step(state, 0)
    assert control.step(state, 5) is STALE  # one command issued, not five
    assert (control.moves, control.curriculum.moves, control.issued) == (0, 0, 1)


def test_a_new_start_state_cuts_the_episode_in_progress():
    world, _, control = planar_control()
    obs, _ = world.reset()
    control.step(world.layout.from_dense(obs), 0)
    obs, _ = world.reset()
    step = control.step(world.layout.from_dense(obs), 0)
    assert step.command is not None and control.cut_episodes == 1 and control.issued == 1


def test_the_serial_runner_counts_through_its_control():
    runner = SerialRunner(LearnConfig(world="planar", moves=600, seed=2, log_every=200))
    try:
        out = runner.run()
    finally:
        runner.close()
    c = runner.control
    assert out["moves"] == c.moves == c.curriculum.moves >= 600
    assert out["episodes"] == c.episodes and out["successes"] == c.successes <= c.episodes
    assert c.cut_episodes == 0
    assert rate_is_moves_over_seconds(out)


def test_ctrl_c_figures_count_from_the_run_start(tmp_path):
    out = tmp_path / "run"
    proc = ServiceProcess("learn", ["learn", "--world", "planar", "--moves", str(10**9), "--out", str(out), "--quiet"],
                          tmp_path / "learn.log", grace=60).start()  # its summary and Fig. 4 take a while on a busy machine
    try:
        wait_until(lambda: (out / "metrics.jsonl").exists() and len((out / "metrics.jsonl").read_text().splitlines()) >= 3
                   or not proc.alive(), 120, "a few metrics rows")
    finally:
        code = proc.stop()  # SIGINT: what Ctrl-C sends
    assert code == 0, proc.log_text()
    summary = json.loads((out / "summary.json").read_text())
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert summary["moves"] >= rows[-2]["moves"] > 0 and summary["seconds"] >= rows[-2]["seconds"] > 0
    assert rate_is_moves_over_seconds(summary)


def test_a_world_stopped_past_the_stall_timeout_is_reset_and_driven_again(tmp_path):
    services = local_cluster(tmp_path)
    try:
        services.engine()
        services.planner("p0", "w0")
        world = services.world("w0", seed=4)
        client = services.client()

        def w0():
            return client.planner_stats("p0")["worlds"].get("w0", {})

        services.wait(lambda: w0().get("moves", 0) > 100, 60, "the planner driving w0")
        planner_log = services.procs["p0"].log_text
        # The stall cuts an episode only when the World stops with a command outstanding
        # (not between an episode's end and the next start): stop it until one is cut.
        for _ in range(6):
            stalls = planner_log().count("world w0 silent")
            os.kill(world.pid, signal.SIGSTOP)
            try:
                services.wait(lambda: planner_log().count("world w0 silent") > stalls, 3 * STALL_S, "a stall reset")
            finally:
                os.kill(world.pid, signal.SIGCONT)
            if w0()["cut"] >= 1:
                break
            # Let the World run again before the next stop: stops back to back outlast its
            # Zenoh lease, and a World that is gone is not reset for a stall.
            moved = w0()["moves"]
            services.wait(lambda: w0()["moves"] > moved + 20, 60, "w0 driven again before the next stop")
        before = w0()
        assert before["cut"] >= 1
        services.wait(lambda: w0()["moves"] > before["moves"] + 100 and w0()["episodes"] > before["episodes"] + 10,
                      60, "w0 driven again after the stall")
        stats = client.planner_stats("p0")
        assert stats["errors_total"] == 0, stats["errors"]
        assert services.procs["p0"].alive() and "Traceback" not in planner_log()
        assert client.world_info("w0")["errors"] == {}
    finally:
        codes = services.close()
    assert codes["p0"] == 0


def test_a_world_waits_while_the_engine_is_behind_and_goes_on_after(tmp_path):
    services = local_cluster(tmp_path)
    try:
        engine = services.engine()
        services.planner("p0", "w0")
        services.world("w0", seed=4)
        client = services.client()

        def stats():
            return client.planner_stats("p0")

        services.wait(lambda: stats()["worlds"].get("w0", {}).get("moves", 0) > 100, 60, "the planner driving w0")
        log = services.procs["p0"].log_text
        os.kill(engine.pid, signal.SIGSTOP)  # the Engine takes no episode: they queue in the planner
        try:
            services.wait(lambda: "new tasks wait until it catches up" in log(), 120, "the planner holding new tasks")
            held = stats()
            assert held["pending_episodes"] > BACKLOG
            moves = held["worlds"]["w0"]["moves"]
            time.sleep(2.0)  # the World has no new task: at most the one it had goes on
            assert stats()["worlds"]["w0"]["moves"] <= moves + 20
        finally:
            os.kill(engine.pid, signal.SIGCONT)
        services.wait(lambda: "new tasks go on" in log(), 60, "the planner letting tasks go on")
        services.wait(lambda: stats()["worlds"]["w0"]["moves"] > moves + 200, 60, "w0 driven again")
        assert stats()["errors_total"] == 0 and "Traceback" not in log()
    finally:
        codes = services.close()
    assert codes["p0"] == 0
