"""Compiling the numba kernels before a service serves (services/common/kernels.py)."""

import subprocess
import sys

CHECK = """
import numba
from slearn.services.common.kernels import compile_kernels
from slearn.shared import index_numba, plans_numba
from slearn.shared.channels import arm_layout
compile_kernels(arm_layout(), 7, 9)
for mod in (index_numba, plans_numba):
    for name in dir(mod):
        f = getattr(mod, name)
        # The kernels Python calls: an underscore or inlining marks one that only other kernels call.
        if (isinstance(f, numba.core.registry.CPUDispatcher) and not name.startswith("_")
                and f.targetoptions.get("inline") != "always" and not f.signatures):
            print(mod.__name__, name)
"""


def test_every_kernel_that_python_calls_is_compiled_before_serving():
    """In a fresh interpreter, compile_kernels alone gives each of them a compiled version
    (numba's cache loads it, or it is compiled now): none is left to a service's first requests."""
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "", f"kernels compile_kernels does not call:\n{out.stdout}"


WORLD_CHECK = """
import numba
import numpy as np
from slearn.services.common.kernels import world_compiled
from slearn.services.world import contact, kinematics, make_world, raster


def versions():  # every kernel's compiled versions (loaded from numba's cache or compiled)
    return {(m.__name__, n): len(getattr(m, n).signatures) for m in (kinematics, contact, raster) for n in dir(m)
            if isinstance(getattr(m, n), numba.core.registry.CPUDispatcher)}


world_compiled(make_world("arm", seed=0))
before = versions()
world, rng = make_world("arm", seed=1), np.random.default_rng(1)
for _ in range(3):
    world.reset()
    for _ in range(10):
        world.step(rng.integers(0, world.n_magnitudes, world.n_actuators))
after = versions()
print(sum(before.values()), sorted(k for k in after if after[k] != before.get(k, 0)))
"""


def test_a_world_that_serves_needs_no_kernel_after_the_throwaway_one():
    """world_compiled moves a throwaway arm; the arm that then serves needs no kernel version it
    did not already have (none compiled, none loaded from the cache, in its moves)."""
    out = subprocess.run([sys.executable, "-c", WORLD_CHECK], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    had, new = out.stdout.strip().splitlines()[-1].split(" ", 1)
    assert int(had) > 0 and new == "[]", out.stdout
