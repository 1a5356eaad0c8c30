"""softarm._jit: the tick's kernels run without numba's reference counting and allocate nothing."""

import os
import subprocess
import sys
import textwrap

import numba
import numpy as np
import pytest

from softarm import _jit
from softarm.control._kernels import controller_step
from softarm.control.laws import ap_step, pdfl_step
from softarm.experiments.identification import _run
from softarm.model.multisection_dynamics import forward_dynamics as ms_forward_dynamics
from softarm.model.dynamics import forward_dynamics
from softarm.model.payloads import loose_payload_force
from softarm.twin.plant import plant_rhs, rk4_step
from softarm.rig.policy import _step
from softarm.twin.simulation import _closed_loop


@_jit.hot
def _allocates(n):
    return np.empty(n).sum()


def test_hot_is_in_effect_on_the_tick_kernels():
    # the installed numba honours the option (else `hot` would silently be `jit`)
    assert _jit.hot is not _jit.jit
    for kernel in (_closed_loop, rk4_step, plant_rhs, forward_dynamics, loose_payload_force,
                   controller_step, _step, ap_step, pdfl_step, _run, ms_forward_dynamics):
        assert kernel.targetoptions.get("_nrt") is False, kernel.py_func.__name__


def test_a_hot_kernel_cannot_allocate():
    # an allocation in the tick is a compile-time error, not a silent slowdown or a leak
    with pytest.raises(numba.core.errors.NumbaError):
        _allocates(3)


def _dispatchers():
    """Every numba dispatcher defined in a softarm module: (module name, name, dispatcher)."""
    import importlib
    import pkgutil

    import softarm
    out = []
    for info in pkgutil.walk_packages(softarm.__path__, "softarm."):
        if info.name.startswith(("softarm.viewer", "softarm.cli", "softarm.cli")):
            continue
        mod = importlib.import_module(info.name)
        for name, obj in vars(mod).items():
            if isinstance(obj, numba.core.registry.CPUDispatcher) and obj.__module__ == info.name:
                out.append((info.name, name, obj))
    return out


def _is_hot(d):
    return d.targetoptions.get("_nrt") is False


def test_every_callee_of_a_hot_kernel_is_hot_or_inlined():
    # numba compiles a callee with its caller's flags the first time; a plain (NRT) kernel
    # called from a hot one would either fail to compile there or, compiled first with NRT,
    # leak every array it returns. So a hot kernel calls only hot or inlined kernels, and an
    # inlined one called from a hot kernel follows the same rule (it becomes the caller).
    kernels = _dispatchers()
    hot = [(m, n, d) for m, n, d in kernels if _is_hot(d)]
    assert len(hot) > 40
    bad = []
    seen = set()

    def visit(owner, d):
        if id(d) in seen:
            return
        seen.add(id(d))
        g = d.py_func.__globals__
        for name in d.py_func.__code__.co_names:
            callee = g.get(name)
            if not isinstance(callee, numba.core.registry.CPUDispatcher):
                continue
            if callee.targetoptions.get("inline") == "always":
                visit(owner, callee)
            elif not _is_hot(callee):
                bad.append(f"{owner} calls {callee.__module__}.{name} (not hot)")

    for m, n, d in hot:
        visit(f"{m}.{n}", d)
    assert not bad, bad


def test_the_closed_loop_allocates_nothing():
    # NRT's allocation counters (enabled at start-up by NUMBA_NRT_STATS) across the compiled
    # loop of a 2 s AP run with a loose payload on the twin: no allocation, no free
    code = textwrap.dedent("""
        import numpy as np
        from numba.core.runtime import rtsys
        import softarm.twin.simulation as S
        from softarm.control import PDFL, AdaptivePassivity
        from softarm.model.payloads import Payload
        from softarm.model.references import Circle
        seen = {}
        loop = S._closed_loop
        def spy(*args):
            before = rtsys.get_allocation_stats()
            out = loop(*args)
            after = rtsys.get_allocation_stats()
            seen["alloc"] = after.alloc - before.alloc
            seen["free"] = after.free - before.free
            seen["ticks"] = out[1]
            return out
        S._closed_loop = spy
        counts = []
        for ctrl, pay in ((AdaptivePassivity(), Payload.loose(0.5)),
                          (PDFL(), Payload.rigid(0.2)), (AdaptivePassivity(), Payload.none())):
            r = S.simulate(ctrl, "paper-rig", Circle(omega=3.0), payload=pay, duration=2.0)
            assert r.stable
            counts.append((seen["alloc"], seen["free"], seen["ticks"]))
        print(" ".join(f"{a} {f} {t}" for a, f, t in counts))
    """)
    env = {**os.environ, "NUMBA_NRT_STATS": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    vals = list(map(int, out.stdout.split()))
    assert len(vals) == 9
    for alloc, free, ticks in zip(vals[0::3], vals[1::3], vals[2::3]):
        assert ticks == 2000
        assert (alloc, free) == (0, 0)
