"""`slearn experiment NAME --seeds ... --settings FILE`: child processes per seed, their summary.

The children are real `python -m slearn.services.cli experiment` processes; a seed's
figures must be those of the same seed run alone (a run is a function of its seed and
settings), a killed child must be reported without losing the other seeds, and a settings
file must change the learning it configures.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from slearn.services import cli
from slearn.services.experiments.seeds import median_reach, parse_seeds, summarise

MOVES = "2500"
"""Enough for the planar world's p to pass 25 (about 2,100 moves), few enough to be quick."""


@pytest.fixture(scope="module")
def slow_curriculum(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("settings") / "slow.toml"
    path.write_text("[curriculum]\nalpha = 0.001\n")  # the paper's 0.0025: p may grow 2.5 times slower
    return path


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """``single(seed, *flags)``: the result.json of `slearn experiment fig4 --quick --seed S`
    in this process (each asked-for run made once)."""
    done: dict[tuple, dict] = {}

    def run(seed: int, *extra: str) -> dict:
        if (seed, *extra) not in done:
            out = tmp_path_factory.mktemp(f"single-{seed}")
            assert cli.main(["experiment", "fig4", "--quick", "--seed", str(seed), "--moves", MOVES,
                             "--out", str(out), "--quiet", *extra]) == 0
            done[(seed, *extra)] = json.loads((out / "result.json").read_text())
        return done[(seed, *extra)]
    return run


def test_seed_lists():
    assert parse_seeds("0,1,2") == [0, 1, 2]
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("3-5, 1,4") == [3, 4, 5, 1]
    for bad in ("", "a", "-1", "1-", "3-1", "1,,2", "1.5"):
        with pytest.raises(ValueError):
            parse_seeds(bad)
    with pytest.raises(SystemExit):
        cli.main(["experiment", "fig4", "--seeds", "2-1"])


def test_median_of_marks_ranks_not_reached_last():
    assert median_reach([30, 10, None]) == 30       # 2 of 3 reached: the middle seed is the later one
    assert median_reach([10, 20]) == 15
    assert median_reach([10, None]) == 10           # exactly half reached: the lower middle seed
    assert median_reach([10, 20, 30, None]) == 25
    assert median_reach([10, 20, None, None]) == 20
    assert median_reach([10, None, None]) is None   # fewer than half reached
    assert median_reach([]) is None


def test_summary_of_declared_figures():
    results = [{"runs": {"a": {"p": 1.0, "first_reach": {"25": 100}}, "b": {"p": 5.0, "first_reach": {"25": None}}},
                "label": "x"},
               {"runs": {"a": {"p": 3.0, "first_reach": {"25": None}}, "b": {"p": 7.0, "first_reach": {"25": None}}}},
               {"runs": {"a": {"p": 2.0, "first_reach": {"25": 300}}}}]
    s = summarise(results, {"runs.*.p": "value", "runs.*.first_reach.25": "reach", "label": "value", "gone": "value"})
    assert s["runs.a.p"] == {"median": 2.0, "min": 1.0, "max": 3.0, "n": 3}
    assert s["runs.b.p"] == {"median": 6.0, "min": 5.0, "max": 7.0, "n": 2}
    assert s["runs.a.first_reach.25"] == {"median": 300, "min": 100, "max": 300, "reached": 2, "n": 3}
    assert s["runs.b.first_reach.25"] == {"median": None, "min": None, "max": None, "reached": 0, "n": 2}
    assert "label" not in s and "gone" not in s     # text and absent figures are not summarised


def test_fig4_seeds_match_single_runs(tmp_path, single):
    out = tmp_path / "multi"
    assert cli.main(["experiment", "fig4", "--quick", "--seeds", "0,1", "--jobs", "2", "--moves", MOVES,
                     "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "fig4-seeds.json").read_text())
    assert doc["experiment"] == "fig4" and doc["settings"] is None and doc["failed"] == []
    assert doc["command"].startswith("slearn experiment fig4 --quick --seeds 0,1 --jobs 2 --moves " + MOVES)
    assert [r["seed"] for r in doc["seeds"]] == [0, 1]
    for rec in doc["seeds"]:
        alone = single(rec["seed"])
        assert set(rec["first_reach"]) == {"25", "50", "75", "100"} and rec["commit"] == alone["commit"]
        assert rec["first_reach"] == alone["results"]["first_reach"]
        assert [rec[k] for k in ("moves", "p", "max_p")] == [alone["results"][k] for k in ("moves", "p", "max_p")]
        starts = rec["by_start_fraction"]  # every attempt, in the bin of where it began
        assert starts == alone["results"]["by_start_fraction"] and len(starts["attempts"]) == len(starts["bins"]) - 1
        assert sum(starts["attempts"]) == alone["results"]["episodes"] > sum(starts["successes"])
        assert sum(starts["successes"]) == alone["results"]["successes"] > 0
        assert starts["window_attempts"] == starts["attempts"]  # the run is shorter than the window
    reach = doc["summary"]["first_reach.25"]
    got = [r["first_reach"]["25"] for r in doc["seeds"]]
    assert reach["reached"] == 2 and reach["median"] == sum(got) / 2 and [reach["min"], reach["max"]] == sorted(got)
    assert doc["summary"]["max_p"]["n"] == 2
    result = json.loads((out / "result.json").read_text())
    assert [r["ok"] for r in result["seeds"]] == [True, True] and result["summary"] == doc["summary"]
    assert result["stopped_early"] == [] and result["headline"].startswith("2 of 2 seeds ran; p 25 at median")
    assert 5_000 < (out / "fig4.png").stat().st_size < 200_000
    for seed in (0, 1):
        assert (out / f"seed-{seed}" / "fig4.png").exists()
    # --resume keeps both finished seeds (nothing runs again) and writes the same figures; a
    # seed whose run had another budget is not kept.
    assert cli.main(["experiment", "fig4", "--quick", "--seeds", "0,1", "--jobs", "2", "--moves", MOVES, "--resume",
                     "--out", str(out), "--quiet"]) == 0
    again = json.loads((out / "result.json").read_text())
    assert [r.get("resumed") for r in again["seeds"]] == [True, True] and again["summary"] == doc["summary"]
    moved = json.loads((out / "seed-1" / "result.json").read_text())
    moved["budget"]["moves"] += 1
    (out / "seed-1" / "result.json").write_text(json.dumps(moved))
    from slearn.services.experiments.seeds import finished
    assert finished(out / "seed-0", 0, {"budget": doc_budget(out / "seed-0")}) is not None
    assert finished(out / "seed-1", 1, {"budget": doc_budget(out / "seed-0")}) is None
    assert finished(out / "seed-0", 1, {}) is None  # another seed's folder


def doc_budget(folder):
    return json.loads((folder / "result.json").read_text())["budget"]


def children(pid: int) -> dict[int, str]:
    """The command lines of a process's children (from /proc)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                found[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            continue  # gone meanwhile
    return found


def test_killed_seed_is_reported_and_the_others_kept(tmp_path, slow_curriculum, single):
    out = tmp_path / "multi"
    parent = subprocess.Popen([sys.executable, "-m", "slearn.services.cli", "experiment", "fig4", "--quick",
                               "--seeds", "0,1", "--jobs", "1", "--moves", MOVES, "--settings", str(slow_curriculum),
                               "--out", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        victim = None
        end = time.monotonic() + 120
        while victim is None and parent.poll() is None and time.monotonic() < end:
            victim = next((pid for pid, line in children(parent.pid).items() if "seed-0" in line), None)
            time.sleep(0.02)
        assert victim is not None, "seed 0's child never seen"
        os.kill(victim, signal.SIGKILL)
        stdout, stderr = parent.communicate(timeout=300)
    finally:
        if parent.poll() is None:  # it stops its children on SIGTERM
            parent.terminate()
            parent.wait(timeout=60)
    assert parent.returncode == 1, stderr   # a seed failed: the command says so
    assert "seed 0 done (1 of 2" in stdout and "FAILED" in stdout
    doc = json.loads((out / "result.json").read_text())
    dead, alive = doc["seeds"]
    assert dead["seed"] == 0 and not dead["ok"] and dead["exit_code"] == -signal.SIGKILL and "stderr_tail" in dead
    assert alive["seed"] == 1 and alive["ok"] and doc["failed"] == [0]
    assert doc["summary"]["p"]["n"] == 1 and doc["settings"]["values"] == {"curriculum": {"alpha": 0.001}}
    seeds_doc = json.loads((out / "fig4-seeds.json").read_text())
    assert [r["seed"] for r in seeds_doc["seeds"]] == [1] and seeds_doc["failed"][0]["seed"] == 0
    # The child got the settings file: its run is the settings' run of seed 1, not the default one.
    child = json.loads((out / "seed-1" / "result.json").read_text())
    assert f"--settings {slow_curriculum}" in child["command"]
    with_file = single(1, "--settings", str(slow_curriculum))
    assert alive["results"]["first_reach"] == with_file["results"]["first_reach"]
    assert alive["results"]["curve"]["p"] == with_file["results"]["curve"]["p"]


def test_settings_change_the_run_and_are_recorded(tmp_path, slow_curriculum, single):
    default, slow = single(1), single(1, "--settings", str(slow_curriculum))
    assert "settings" not in default                 # a run without a file keeps today's result shape
    assert slow["settings"] == {"file": str(slow_curriculum), "values": {"curriculum": {"alpha": 0.001}}}
    assert f"--moves {MOVES} --settings {slow_curriculum} --out " in slow["command"]
    # Eq. 2 with a smaller alpha: p grows more slowly over the same moves.
    assert slow["results"]["max_p"] < default["results"]["max_p"] - 5
    for bad in ("[learn]\nmoves = 5\n", "[curriculum]\nalpah = 0.1\n", "[nope]\n"):
        path = tmp_path / "bad.toml"
        path.write_text(bad)
        with pytest.raises(SystemExit, match="--settings"):
            cli.main(["experiment", "fig4", "--quick", "--settings", str(path), "--out", str(tmp_path / "x")])
