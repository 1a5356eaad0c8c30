"""softarm._jit: the tick's kernels run without numba's reference counting and allocate nothing."""

import os
import subprocess
import sys
import textwrap

import numba
import numpy as np
import pytest

from softarm import _jit
from softarm.controllers._kernels import controller_step
from softarm.dynamics import forward_dynamics
from softarm.payloads import loose_payload_force
from softarm.plant import plant_rhs, rk4_step
from softarm.rig.policy import _step
from softarm.simulation import _closed_loop


@_jit.hot
def _allocates(n):
    return np.empty(n).sum()


def test_hot_is_in_effect_on_the_tick_kernels():
    # the installed numba honours the option (else `hot` would silently be `jit`)
    assert _jit.hot is not _jit.jit
    for kernel in (_closed_loop, rk4_step, plant_rhs, forward_dynamics, loose_payload_force,
                   controller_step, _step):
        assert kernel.targetoptions.get("_nrt") is False, kernel.py_func.__name__


def test_a_hot_kernel_cannot_allocate():
    # an allocation in the tick is a compile-time error, not a silent slowdown or a leak
    with pytest.raises(numba.core.errors.NumbaError):
        _allocates(3)


def test_the_closed_loop_allocates_nothing():
    # NRT's allocation counters (enabled at start-up by NUMBA_NRT_STATS) across the compiled
    # loop of a 2 s AP run with a loose payload on the twin: no allocation, no free
    code = textwrap.dedent("""
        import numpy as np
        from numba.core.runtime import rtsys
        import softarm.simulation as S
        from softarm.controllers import AdaptivePassivity
        from softarm.payloads import Payload
        from softarm.references import Circle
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
        r = S.simulate(AdaptivePassivity(), "paper-rig", Circle(omega=3.0),
                       payload=Payload.loose(0.5), duration=2.0)
        assert r.stable
        print(seen["alloc"], seen["free"], seen["ticks"])
    """)
    env = {**os.environ, "NUMBA_NRT_STATS": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    alloc, free, ticks = map(int, out.stdout.split())
    assert ticks == 2000
    assert (alloc, free) == (0, 0)
