"""The serial runner reproduces one learning run bit for bit: a refactoring changes no result.

The fingerprint below was taken from the code at the start of the one-package restructuring,
right after the import root changed and before any code moved (planar
world, seed 1, 6,000 moves): every metrics row's p, success count and library size, and
the final library (version, every stored sequence: states, commands, weight). A change that alters
any learning decision, random draw or library rule changes it; one that only moves code
does not. The run keeps the settings the fingerprint was taken with: predicted failures
replayed, plans by fewest moves, no guess (the defaults then; exploring instead, the nearest
stored state and the guess became the defaults later, learning changes).
"""

import hashlib
import json

import msgpack

from slearn.services.runner_serial import LearnConfig, SerialRunner
from slearn.shared.planner import PlannerConfig

FINGERPRINT = "6870e47913bd3d9fa9e29d6b404ff82a6a9ea73021d82f295d2f05686f499f2f"


def run_fingerprint() -> str:
    runner = SerialRunner(LearnConfig(world="planar", learner="slearn", moves=6000, seed=1, log_every=250,
                                     planner=PlannerConfig(avoid_predicted_failures=False, select="length",
                                                           guess=False)))
    try:
        runner.run()
        rows = [(r["moves"], r["p"], r["successes"], r["library"], r["states"]) for r in runner.metrics.rows]
        snap = runner.library.snapshot()
        snap = {k: snap[k] for k in ("version", "next_id", "sequences")}
    finally:
        runner.close()
    h = hashlib.sha256(json.dumps(rows).encode())
    h.update(msgpack.packb(snap, default=lambda o: o.tolist() if hasattr(o, "tolist") else repr(o)))
    return h.hexdigest()


def test_planar_run_is_bit_for_bit_the_same():
    assert run_fingerprint() == FINGERPRINT
