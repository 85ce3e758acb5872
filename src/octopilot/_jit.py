"""How octopilot's compiled kernels call their small helpers.

A helper (a heap operation, a distance, a row copy) is compiled into each kernel that calls it
(``numba.extending.register_jitable``), typed with plain argument types first. Made a separate
``njit`` function, numba compiles it once more for every literal argument a caller passes
(``heap_push(..., 0, ...)`` and ``heap_push(..., size, ...)`` are two compilations, and an
``inline="always"`` helper is typed twice). Measured on the first ``plan --planner thetastar``
of the test zone (numba's compile, instrumented): 31 s with those helpers as ``njit``
functions, 23.5 s as helpers with their row copies written out as loops.
Called from Python, a helper runs as plain Python, which is what its slow twin needs anyway.
"""

from __future__ import annotations

from numba.extending import register_jitable

__all__ = ["helper"]


def helper(fn):
    """Mark ``fn`` as a helper of compiled kernels (see the module's docstring)."""
    return register_jitable(fn)
