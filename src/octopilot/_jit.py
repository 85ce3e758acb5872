"""How octopilot's compiled kernels call their small helpers.

A helper (a heap operation, a distance, a row copy) is compiled into each kernel that calls it
(``numba.extending.register_jitable``), typed with plain argument types first. Made a separate
``njit`` function, numba compiles it once more for every literal argument a caller passes
(``heap_push(..., 0, ...)`` and ``heap_push(..., size, ...)`` are two compilations, and an
``inline="always"`` helper is typed twice). Measured on the first ``plan --planner thetastar``
of the test zone (numba's compile, instrumented): 31 s with those helpers as ``njit``
functions, 23.5 s as helpers with their row copies written out as loops.
Called from Python, a helper runs as plain Python, which is what its slow twin needs anyway.

The kernels a flight calls (sensing, mapping, collision checks, planning, smoothing) are
compiled ``nogil=True``: they touch no Python object, and while one runs the threads that keep
PX4 fed (the 20 Hz setpoint stream, the 50 Hz vision forwarder) go on. PX4 falls back to Hold
after ``COM_OF_LOSS_T`` without setpoints and to Land after a second without vision; a replan
given 0.3-4.8 s must not silence them.
"""

from __future__ import annotations

from numba.extending import register_jitable

__all__ = ["helper"]


def helper(fn):
    """Mark ``fn`` as a helper of compiled kernels (see the module's docstring)."""
    return register_jitable(fn)
