"""The project's numba decorators, in one place.

``jit``
    A compiled kernel (``numba.njit(cache=True)``), with numpy's floating-point semantics
    (``error_model="numpy"``: 1/0 is inf, not an exception -- the divergence checks see it).
``inline``
    As ``jit``, inlined into its caller at numba level (``inline="always"``): the tick's
    stages, so that passing namedtuples of arrays between them costs nothing.
``hot``
    As ``jit``, for the allocation-free kernels that run inside the closed-loop tick
    (dynamics, kinematics, payload, regulator, sensing, controllers, the plant's RK4 step and
    the loops themselves). They are compiled without numba's runtime (NRT): numba otherwise
    increments and decrements an atomic reference count for every array argument, view and
    namedtuple field at every call it cannot prune (numba issues #2345, #2350), and in the
    RK4 step that bookkeeping was two thirds of the CPU time (perf: 65 % of the samples in
    NRT_incref/decref; 5.5 -> 3.0 µs per step with the plant kernels alone off NRT, results
    bit for bit the same). A ``hot`` kernel therefore cannot allocate: numba refuses to
    compile ``np.empty`` or ``.copy()`` in one ("NRT required"), which keeps the tick free of
    allocations by construction. Callers allocate scratch once and pass it in.

``_nrt`` is a private option of numba's njit (used by its own developers for this purpose).
If a numba version ever drops it, ``hot`` falls back to ``jit``: slower, identical results.
"""

from __future__ import annotations

import numba as nb

__all__ = ["jit", "inline", "hot"]

jit = nb.njit(cache=True, error_model="numpy")
inline = nb.njit(cache=True, error_model="numpy", inline="always")


def _hot():
    try:
        from numba.core.cpu import CPUTargetOptions
        if "_nrt" not in CPUTargetOptions.__dict__ and not hasattr(CPUTargetOptions, "_nrt"):
            return jit
    except ImportError:   # pragma: no cover - numba moved its target options
        return jit
    return nb.njit(cache=True, error_model="numpy", _nrt=False)


hot = _hot()
