"""Real services for the tests: a Cluster (services.common.cluster) with its router up.

Every service is `python -m slearn.services.cli ...` in its own process, on a free port with
multicast scouting off and an explicit tcp/127.0.0.1 endpoint, in the namespace "test";
``close`` stops them all, and closes the test's own client session.
"""

from __future__ import annotations

from slearn.services.common.cluster import Cluster


def local_cluster(tmp_path, namespace: str = "test") -> Cluster:
    """A router on a free port; the Engine, Planners and Worlds are the test's to start (planar by default)."""
    cluster = Cluster(tmp_path, namespace=namespace, world="planar")
    cluster.router()
    return cluster
