"""Every fault of `slearn bench faults` on one real cluster (router, Engine, Planner, World as processes).

The suite (services/bench/faults.py) hits one cluster with each fault in turn and checks
what docs/design.md promises ("Promises under faults"): nothing acknowledged is lost or
changed (read offline from the data folder by the Engine's own recovery), no service dies
that the fault did not kill, and the system serves again. The stops are shorter than the
benchmark's but still outlast Zenoh's 10 s lease, so sessions really drop and reconnect.

`make test` runs the faults that no other test covers with real processes (``IN_MAKE_TEST``);
the rest have their own cases (docs/design.md, "Promises under faults": the storage faults
in tests/test_storage_faults.py and tests/test_engine.py, the World stall in
tests/test_control_step.py), so the whole suite stays within its time. ``SLEARN_ALL_FAULTS=1``
runs all eleven here, as `slearn bench faults` does.
"""

from __future__ import annotations

import os

import pytest

from slearn.services.bench.faults import SCENARIOS, run

STOPS = {"engine-stop": 11.0, "router-stop": 11.0, "world-stop": 7.0}
IN_MAKE_TEST = ["engine-kill", "router-stop", "planner-kill"]
NAMES = list(SCENARIOS) if os.environ.get("SLEARN_ALL_FAULTS") == "1" else IN_MAKE_TEST


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = run(NAMES, tmp_path_factory.mktemp("faults"), STOPS, log=lambda *_: None)
    return {r["name"]: r for r in out}


@pytest.mark.parametrize("name", NAMES)
def test_nothing_acknowledged_is_lost_or_changed_and_the_system_serves_again(results, name):
    assert name in results, f"the suite stopped before {name}: {list(results.values())[-1]}"
    r = results[name]
    if r.get("skipped"):
        pytest.skip(r["skipped"])
    assert "error" not in r, r
    assert r["acknowledged"] > 0
    assert (r["lost"], r["corrupted"], r["crashed"], r["recovered"]) == (0, 0, [], True), r


def test_each_fault_did_what_it_says(results):
    """The faults are real: the engine was killed mid-ingest and restarted, the damage is found
    and reported, the twin refused, the replica reloaded (each checked where it ran)."""
    if "error" in str(results):
        pytest.skip("a scenario failed: reported above")
    checks = {
        "engine-kill": lambda r: r["acknowledged"] > 0,
        "torn-tail": lambda r: r["unfinished_tails"] == 1,
        "journal-corruption": lambda r: r["reported_records"] == 1 and r["reported_lost"] + r["lost"] <= 1,
        "snapshot-corruption": lambda r: r["quarantined"] == 1 and r["reported_records"] == 0,
        "engine-regression": lambda r: r["replica_resyncs"] >= 1 and r["lost_by_restore"] > 0,
        "twin-engine": lambda r: r["twin_exit_code"] == 3,
        "disk-full": lambda r: r.get("skipped") or r["refused_while_full"] >= 1,
    }
    for name, check in checks.items():
        if name in results:
            assert check(results[name]), results[name]
