"""Test session set-up: compile the numba kernels once, before any service process starts.

The kernels cache to disk on first use; on a fresh clone (CI) the service processes that
the tests start together would otherwise each compile them at once, on two cores.
"""

import numpy as np
import pytest


@pytest.fixture(scope="session", autouse=True)
def warm_numba_cache():
    from slearn.services.world import make_world
    from slearn.shared.channels import arm_layout
    from slearn.shared.index import SimilarityIndex

    layout = arm_layout()
    index = SimilarityIndex(layout.size)
    rng = np.random.default_rng(0)
    states = [np.sort(rng.choice(layout.size, 300, replace=False)) for _ in range(3000)]
    index.add_many(states)
    index.query(states[0])
    index.overlaps(states[0], np.arange(10))
    world = make_world("arm", seed=0)  # the plan-view rasteriser and the kinematic arm's kernels
    world.reset()
    world.step(world.null_command)
    world.close()
    yield
