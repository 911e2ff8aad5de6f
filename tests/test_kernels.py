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
