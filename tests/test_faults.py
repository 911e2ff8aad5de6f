"""Every fault of `slearn bench faults` on one real cluster (router, Engine, Planner, World as processes).

The suite (services/bench/faults.py) hits one cluster with each fault in turn and checks
what docs/design.md promises ("Promises under faults"): nothing acknowledged is lost or
changed (read offline from the data folder by the Engine's own recovery), no service dies
that the fault did not kill, and the system serves again. The stops are shorter than the
benchmark's but still outlast Zenoh's 10 s lease, so sessions really drop and reconnect.
"""

from __future__ import annotations

import pytest

from slearn.services.bench.faults import SCENARIOS, run

STOPS = {"engine-stop": 11.0, "router-stop": 11.0, "world-stop": 7.0}


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = run(list(SCENARIOS), tmp_path_factory.mktemp("faults"), STOPS, log=lambda *_: None)
    return {r["name"]: r for r in out}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_nothing_acknowledged_is_lost_or_changed_and_the_system_serves_again(results, name):
    assert name in results, f"the suite stopped before {name}: {list(results.values())[-1]}"
    r = results[name]
    if r.get("skipped"):
        pytest.skip(r["skipped"])
    assert "error" not in r, r
    assert r["acknowledged"] > 0
    assert (r["lost"], r["corrupted"], r["crashed"], r["recovered"]) == (0, 0, [], True), r


def test_each_fault_did_what_it_says(results):
    """The faults are real: the damage is found and reported, the twin refused, the replica reloaded."""
    if "error" in str(results):
        pytest.skip("a scenario failed: reported above")
    assert results["torn-tail"]["unfinished_tails"] == 1
    assert results["journal-corruption"]["reported_records"] == 1
    assert results["journal-corruption"]["reported_lost"] + results["journal-corruption"]["lost"] <= 1
    assert results["snapshot-corruption"]["quarantined"] == 1
    assert results["snapshot-corruption"]["reported_records"] == 0
    assert results["engine-regression"]["replica_resyncs"] >= 1 and results["engine-regression"]["lost_by_restore"] > 0
    assert results["twin-engine"]["twin_exit_code"] == 3
    if not results["disk-full"].get("skipped"):
        assert results["disk-full"]["refused_while_full"] >= 1
