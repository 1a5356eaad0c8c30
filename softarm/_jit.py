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

Rules that follow from how numba compiles (tests/test_jit.py checks the first two):

- a ``hot`` kernel calls only ``hot`` or ``inline`` kernels. numba compiles a callee with its
  caller's flags the first time and keeps one overload per signature whatever the flags: a
  plain ``jit`` callee would fail to compile from a hot caller, or, compiled first with NRT,
  leak every array it returns to one;
- a ``hot`` kernel returns scalars or tuples of scalars, never an array or a view;
- ``hot`` kernels take arrays or tuples, not Python lists (unboxing a list needs NRT);
- the flags are fixed here (``fastmath=False`` too) so that they do not depend on which
  caller compiles a kernel first; after editing this file clear the numba cache
  (``find . -name '*.nb*' -delete``): a kernel's cache entry is keyed on its own file only.

``_nrt`` is a private option of numba's njit (used by its own developers for this purpose).
If a numba version ever drops it, ``hot`` falls back to ``jit`` with a warning: slower,
identical results, and the allocation guard is gone (the tests say so).
"""

from __future__ import annotations

import numba as nb

__all__ = ["jit", "inline", "hot"]

jit = nb.njit(cache=True, error_model="numpy", fastmath=False)
inline = nb.njit(cache=True, error_model="numpy", fastmath=False, inline="always")


def _hot():
    try:
        from numba.core.cpu import CPUTargetOptions
        ok = hasattr(CPUTargetOptions, "_nrt")
    except ImportError:   # pragma: no cover - numba moved its target options
        ok = False
    if not ok:            # pragma: no cover - a future numba
        import warnings
        warnings.warn("this numba has no _nrt option: the tick's kernels run with reference "
                      "counting (slower, same results)", RuntimeWarning, stacklevel=2)
        return jit
    return nb.njit(cache=True, error_model="numpy", fastmath=False, _nrt=False)


hot = _hot()
