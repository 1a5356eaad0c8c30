"""A first-ever run compiles on two cores: the closed loop in a helper process, the rest here.

With an empty numba cache (a fresh install), `softarm track` spends most of its time
compiling, one kernel after the other: the static equilibrium and the reference's inverse
kinematics (~7 s of CPU), then the closed loop (~13 s). The closed loop does not depend on
the others' results, so `compile_in_parallel` starts a second Python process that compiles
it into numba's on-disk cache while this process compiles the rest, then waits for it; the
run itself then loads the closed loop from the cache.

The work is split so that the two processes finish together, with (almost) nothing
compiled in both. numba caches every kernel on its own, and a kernel whose compile calls
another finds that one in the cache once the other process has saved it:

- the helper compiles the loop's sensing and valve kernels, then the plant's RK4 step (the
  bigger half of the loop's callees), then the loop itself;
- this process first compiles the few plant kernels that call nothing else the loop calls
  (the loose payload's string, Bouc-Wen, the chambers' flow), then the controller kernel
  (`controller_step`, and on the way the dynamics kernels the RK4 step calls too), each
  with the very signature the loop calls it with and cached before the helper reaches it;
  then the command's own set-up (loading the rig solves a static equilibrium), the set-up
  kernels of `simulate` (`_compile_setup`) and the imports the outputs need.

The helper builds the loop's arguments without solving an equilibrium (a rig's vectors
have the same numba types whatever their values): solving one would compile the
equilibrium kernel there too (~4 s of CPU, which before this split delayed the loop).
On the 2-core development machine the helper's share fell from ~16.5 s of CPU to ~9.8 s,
this process's from ~8.2 s to ~9.4 s (measured back to back at the same load).

Nothing happens when the closed loop is cached already (every run after the first), on a
single core, or when numba's cache is off; if the helper fails, this process compiles as it
always did. The helper and this process compile the signatures `softarm.twin.simulation.simulate`
calls (checked by tests/test_prewarm.py: a run after them adds no second signature).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys

__all__ = ["compile_in_parallel", "closed_loop_cached"]

#: longest wait for the helper [s] (a cold compile takes ~15 s; far more means something hangs)
HELPER_TIMEOUT_S = 60.0


def closed_loop_cached() -> bool:
    """Whether numba's on-disk cache holds the compiled closed loop (or caching is off).

    Reads numba's cache index location (private API: any surprise counts as cached, so that
    nothing is started)."""
    from softarm.twin.simulation import _closed_loop

    try:
        cache = _closed_loop._cache
        index = cache._cache_file._index_path
    except AttributeError:
        return True
    if type(cache).__name__ == "NullCache":
        return True
    return os.path.exists(index)


def _helper_code(controller: str, payload_mode: str) -> str:
    return ("import softarm._prewarm as p; "
            f"p._compile_closed_loop({controller!r}, {payload_mode!r})")


def _helper_command(code: str) -> tuple[list[str], dict]:
    """argv and environment of a helper Python that imports this very softarm.

    Its numba cache is keyed on these files, so the helper must not import another copy: ``-P``
    keeps ``python -c`` from putting the working directory first on sys.path (run from a
    source checkout with softarm installed, it would import the checkout and compile into
    the checkout's cache, all for nothing), and this package's root goes first on PYTHONPATH.
    """
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.environ.get("PYTHONPATH")
    env = {**os.environ, "PYTHONPATH": root + (os.pathsep + path if path else "")}
    return [sys.executable, "-P", "-c", code], env


@contextlib.contextmanager
def compile_in_parallel(controller: str = "ap", payload_mode: str = "loose"):
    """On a cold numba cache, compile the closed loop in a helper process while the body of
    the ``with`` block and then the set-up kernels compile here; leave once both are done.

    Put the command's own set-up (loading the rig, which solves a static equilibrium) in the
    block: it overlaps with the helper too. If the block raises, the helper is stopped.
    Yields whether a helper was started.

    Parameters
    ----------
    controller : {"ap", "pdfl"}
        The law of the run (any compiled law gives the same loop signature).
    payload_mode : {"none", "rigid", "loose"}
        The payload of the run (likewise).
    """
    helper = None
    if not closed_loop_cached() and _usable_cores() >= 2:
        argv, env = _helper_command(_helper_code(controller, payload_mode))
        try:
            helper = subprocess.Popen(
                argv, env=env,
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        except OSError:
            helper = None
    try:
        if helper is not None:
            # the helper's loop finds it in the cache (it compiles the RK4 step first); a
            # failure here only costs time: the kernels compile again where they are called
            try:
                _compile_controller(controller, payload_mode)
            except Exception:   # noqa: BLE001 - an optimisation, never a reason to fail
                pass
        yield helper is not None
        if helper is not None:
            _compile_setup(controller, payload_mode)
            try:
                helper.wait(timeout=HELPER_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pass
    finally:
        if helper is not None and helper.poll() is None:
            helper.kill()
        if helper is not None:
            helper.wait()


def _usable_cores() -> int:
    """Cores this process may run on (a container's or taskset's limit, not the host's)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _scenario(controller: str, payload_mode: str):
    """A rig, controller and payload whose kernel arguments have a run's numba types.

    The rig is built directly, not read from a preset: reading one checks that the rig has a
    static equilibrium, and solving it compiles the equilibrium kernel (~4 s of CPU), which
    the command compiles anyway in the other process. The values do not matter, the types
    do (all float64 vectors).
    """
    from softarm.control import make_controller
    from softarm.model.parameters import Arm
    from softarm.model.payloads import Payload
    from softarm.twin.plant import RigModel

    rig = RigModel(arm=Arm.paper(), name="prewarm")
    ctrl = make_controller(controller, Arm.paper())
    pay = {"none": Payload.none(), "rigid": Payload.rigid(0.2)}.get(payload_mode,
                                                                     Payload.loose(0.2))
    return rig, ctrl, pay


def _compile_setup(controller: str, payload_mode: str) -> None:
    """Compile (or load) what `simulate` runs before and after its loop: the static
    equilibrium, the encoder model, the reference (inverse kinematics, FK) and the valves."""
    import numpy as np

    from softarm.twin.plant import RigModel, initial_state
    from softarm.model.references import Circle, actuator_reference
    from softarm.twin.simulation import first_measurement
    from softarm.twin.tick import make_valves

    _, ctrl, pay = _scenario(controller, payload_mode)
    rig = RigModel.preset("paper-rig")      # the command's rig loading compiled its kernels
    p0 = np.full(3, max(ctrl.p_range[0], rig.regulator.p_min))
    x = initial_state(rig, pay, p0)
    t = np.arange(4) * 1e-3
    actuator_reference(ctrl.model, Circle(), t, q_start=first_measurement(rig, x), ramp=2.0)
    make_valves(rig.regulator, p0, 1e-3)
    # and, while the helper still compiles, the imports the run's outputs need anyway
    import matplotlib.backends.backend_agg  # noqa: F401
    import mpl_toolkits.mplot3d  # noqa: F401
    import pyarrow.parquet  # noqa: F401

    from softarm.io import reports  # noqa: F401


def _closed_loop_args(controller: str, payload_mode: str) -> tuple:
    """Arguments of `softarm.twin.simulation._closed_loop` of the types `simulate` passes (built
    by the same helpers), for zero ticks: nothing in them needs the equilibrium or the
    reference, so building them compiles nothing."""
    import numpy as np

    from softarm.control import CompiledController
    from softarm.twin.plant import NX
    from softarm.twin.simulation import Inputs, _loop_work, _new_log, _rig_setup
    from softarm.twin.tick import Ctrl, Ref

    rig, ctrl, pay = _scenario(controller, payload_mode)
    if not isinstance(ctrl, CompiledController):
        raise TypeError(f"{controller!r} is not a compiled controller")
    p_lo, p_hi = ctrl.p_range
    p0 = np.full(3, max(p_lo, rig.regulator.p_min))
    n = 0
    plant, valves, sens, alpha, cfg, xi = _rig_setup(rig, pay, p0, 1e-3, 1, n, 0)
    model = ctrl.model
    c = Ctrl(ctrl.kind, ctrl.params, model.vector, np.array([model.piston_area, p_lo, p_hi]))
    cstate = np.ascontiguousarray(ctrl.initial_state(), dtype=float)
    ref = Ref(np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)))
    inputs = Inputs(np.zeros((n, 3)), xi, np.zeros((n, 3)))
    return (plant, valves, sens, alpha, c, cfg, ref, inputs, np.zeros(NX), cstate,
            _new_log(n, cstate.size), _loop_work())


def _signature(args) -> tuple:
    """The numba argument types of a call with `args` (a dispatcher's key for its overloads)."""
    import numba

    return tuple(numba.typeof(a) for a in args)


def _controller_step_args(loop_args: tuple) -> tuple:
    """Arguments of `controller_step` of the types `_closed_loop` passes it (`tick.control`)
    when called with `loop_args`: the reference rows are (3,) rows of C-contiguous (N, 3)
    arrays, t = k dt a float."""
    import numpy as np

    _, _, _, _, c, cfg, _, _, _, cstate, _, work = loop_args
    est, sig, _, cwork = work
    row = np.zeros((1, 3))[0]
    return (c.kind, c.params, c.model, cstate, 0.0, cfg[0], est.q, est.qd, (row, row, row),
            sig.tau, cwork)


def _rk4_step_args(loop_args: tuple) -> tuple:
    """Arguments of `plant.rk4_step` of the types `_closed_loop` passes it (`tick.advance`):
    the plant's vectors, the state, the valves' setpoint row, a row of the (N, 3) tip
    forces, the step h = dt / substeps and the plant's workspace."""
    import numpy as np

    plant, valves, _, _, _, cfg, _, _, x, _, _, work = loop_args
    return (plant.arm, plant.reg, plant.act, plant.pay, x, valves.ps, np.zeros((1, 3))[0],
            cfg[0] / cfg[1], work[2])


def _leaf_calls(loop_args: tuple) -> list:
    """(kernel, arguments) of the loop's sensing and valve kernels, of the types
    `_closed_loop` passes them (`tick.sense`, `tick.estimate`, `tick.command`, `tick.apply`):
    the kernels no other part of the first run's compile calls, so that the helper can
    compile them while this process compiles the dynamics both halves share."""
    import numpy as np

    from softarm.twin.actuation import (force_to_pressure, regulator_setpoint, regulator_static,
                                        repeatability_step)
    from softarm.twin.sensing import (S_PRES, pressure_reading, sensed_counts, sensed_elongations,
                                      velocity_update)

    plant, valves, sens, alpha, c, cfg, _, _, x, _, _, work = loop_args
    est, sig, _, _ = work
    row = np.zeros((1, 3))[0]        # a row of the (N, 3) inputs (noise, xi)
    pr = c.prange
    return [
        (sensed_counts, (sens, x[0:3], est.counts)),
        (pressure_reading, (x[9:12], row, sens[S_PRES], sig.p_meas)),
        (sensed_elongations, (sens, est.counts, est.q)),
        (velocity_update, (alpha, est.q, est.q_prev, est.qd, True)),
        (force_to_pressure, (sig.tau, pr[0], pr[1], pr[2], sig.p_cmd)),
        (regulator_setpoint, (plant.reg, sig.p_cmd, sig.p_set)),
        (repeatability_step, (plant.reg, cfg[0], row, valves.rep)),
        (regulator_static, (plant.reg, sig.p_set, valves.hs, valves.rep, valves.target)),
    ]


def _plant_leaf_calls(loop_args: tuple) -> list:
    """(kernel, arguments) of the plant kernels `plant.plant_rhs` calls that call nothing the
    rest of the loop calls (the loose payload's string, Bouc-Wen, the chambers' flow), of
    the types it passes them: a state x (NX,) sliced, the workspace's rows, scalars."""
    from softarm.twin.actuation import R_CRIT
    from softarm.model.dynamics import hysteresis_rate_into
    from softarm.model.payloads import loose_payload_force
    from softarm.twin.plant import _pressure_rate

    plant, valves, _, _, _, _, _, _, x, _, _, work = loop_args
    ws = work[2]
    reg = plant.reg
    return [
        (loose_payload_force, (plant.arm, plant.pay, x[0:3], x[3:6], x[12:15], x[15:18],
                               ws.pos, ws.f, ws.jc)),
        (hysteresis_rate_into, (plant.arm, x[3:6], x[6:9], ws.hd)),
        (_pressure_rate, (plant.arm, plant.act, 0, reg[0], reg[0], reg[R_CRIT], reg[0],
                          x[0], x[3], x[9], valves.ps[0])),
    ]


def _compile_controller(controller: str, payload_mode: str) -> None:
    """This process's share of the loop, compiled (not run) with the loop's signatures: the
    plant's own leaf kernels (done before the helper's RK4 step reaches them), then the
    controller kernel."""
    from softarm.control._kernels import controller_step

    args = _closed_loop_args(controller, payload_mode)
    for kernel, kargs in _plant_leaf_calls(args):
        kernel.compile(_signature(kargs))
    controller_step.compile(_signature(_controller_step_args(args)))


def _compile_closed_loop(controller: str, payload_mode: str) -> None:
    """The helper's work: compile (and cache) the loop's sensing and valve kernels, the
    plant's RK4 step, then the closed loop (running zero ticks), which by then finds the
    controller kernel in the cache (and the RK4 step the dynamics kernels the controller's
    compile in the other process has cached meanwhile)."""
    from softarm.twin.plant import rk4_step
    from softarm.twin.simulation import _closed_loop

    args = _closed_loop_args(controller, payload_mode)
    for kernel, kargs in _leaf_calls(args):
        kernel.compile(_signature(kargs))
    rk4_step.compile(_signature(_rk4_step_args(args)))
    _closed_loop(*args)
