"""The parallel first-run compile (`softarm._prewarm`): the helper and this process compile
the signatures `simulate` calls, the helper solves no equilibrium, and the context manager
starts, waits for and stops its helper."""

import sys
import time

import numba
import pytest

import softarm
import softarm._prewarm as prewarm
import softarm.twin.simulation as S
from softarm.control import make_controller
from softarm.model.payloads import Payload
from softarm.twin.plant import RigModel
from softarm.model.references import Circle

_PAYLOADS = {"none": Payload.none(), "rigid": Payload.rigid(0.5), "loose": Payload.loose(0.5)}


@pytest.mark.parametrize("controller,mode", [("ap", "loose"), ("pdfl", "rigid"), ("ap", "none")])
def test_the_helper_compiles_the_signature_simulate_calls(monkeypatch, controller, mode):
    # numba picks the compiled specialisation by the numba types of the arguments: the
    # helper's must be those of a real run's, else the run compiles the loop a second time
    seen = []
    real = S._closed_loop

    def spy(*args):
        seen.append(tuple(numba.typeof(a) for a in args))
        return real(*args)

    monkeypatch.setattr(S, "_closed_loop", spy)
    S.simulate(make_controller(controller, RigModel.preset("nominal").arm), "paper-rig",
               Circle(omega=3.0), payload=_PAYLOADS[mode], duration=0.05, seed=1)
    helper = tuple(numba.typeof(a) for a in prewarm._closed_loop_args(controller, mode))
    assert seen == [helper]


def test_the_helper_solves_no_equilibrium(monkeypatch):
    # solving one compiles the equilibrium kernel, which the command's rig loading compiles
    # in the other process anyway: the helper would spend ~4 s of CPU on a copy of it
    import softarm.twin.plant as plant

    def refuse(*a, **k):
        raise AssertionError("the helper solved a static equilibrium")

    monkeypatch.setattr(plant, "static_equilibrium", refuse)
    monkeypatch.setattr(plant, "equilibrium", refuse)
    for controller, mode in [("ap", "loose"), ("pdfl", "rigid"), ("ap", "none")]:
        args = prewarm._closed_loop_args(controller, mode)
        prewarm._rk4_step_args(args)
        prewarm._controller_step_args(args)
        prewarm._leaf_calls(args)
        prewarm._plant_leaf_calls(args)


_SPLIT = """
import numba, softarm._prewarm as p, softarm.twin.simulation as S
from softarm.control._kernels import controller_step
from softarm.twin.plant import rk4_step
for c, m in [("ap", "none"), ("pdfl", "rigid"), ("ap", "loose")]:
    args = p._closed_loop_args(c, m)
    controller_step.compile(p._signature(p._controller_step_args(args)))
    rk4_step.compile(p._signature(p._rk4_step_args(args)))
    leaves = p._leaf_calls(args) + p._plant_leaf_calls(args)
    for kernel, kargs in leaves:
        kernel.compile(p._signature(kargs))
# a copy of the loop without numba's cache: typing it resolves its calls in this process
opts = {k: v for k, v in S._closed_loop.targetoptions.items() if k != "nopython"}
loop = numba.njit(**opts)(S._closed_loop.py_func)
loop(*p._closed_loop_args("ap", "none"))
print(len(controller_step.signatures), len(rk4_step.signatures),
      *(len(kernel.signatures) for kernel, _ in leaves))
"""


def test_the_split_compiles_the_signatures_the_loop_calls():
    # each process compiles its share of the loop's callees into the cache; the loop finds
    # them there only if they are the signatures it calls (one per kernel for every
    # controller and payload), else the helper compiles them again
    import subprocess
    out = subprocess.run([sys.executable, "-c", _SPLIT], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    args = prewarm._closed_loop_args("ap", "none")
    n = len(prewarm._leaf_calls(args)) + len(prewarm._plant_leaf_calls(args))
    assert out.stdout.split() == ["1"] * (2 + n)


def test_nothing_is_started_when_the_loop_is_cached(monkeypatch):
    monkeypatch.setattr(prewarm, "closed_loop_cached", lambda: True)
    monkeypatch.setattr(prewarm.subprocess, "Popen", None)    # would fail if called
    monkeypatch.setattr(prewarm, "_compile_controller", None)
    with prewarm.compile_in_parallel() as started:
        pass
    assert started is False


def test_a_cold_cache_starts_a_helper_and_waits_for_it(monkeypatch, tmp_path):
    # ... which imports this softarm (the numba cache is keyed on its files), from anywhere
    flag = tmp_path / "done"
    monkeypatch.setattr(prewarm, "closed_loop_cached", lambda: False)
    monkeypatch.setattr(prewarm, "_helper_code", lambda c, p: (
        "import time, pathlib, softarm; time.sleep(1.0); "
        f"pathlib.Path({str(flag)!r}).write_text(softarm.__file__)"))
    monkeypatch.delenv("PYTHONPATH", raising=False)
    monkeypatch.chdir(tmp_path)
    calls = []
    monkeypatch.setattr(prewarm, "_compile_setup", lambda c, p: calls.append(("setup", c, p)))
    monkeypatch.setattr(prewarm, "_compile_controller",
                        lambda c, p: calls.append(("controller", c, p)))
    monkeypatch.setattr(prewarm, "_usable_cores", lambda: 2)
    with prewarm.compile_in_parallel("pdfl", "rigid") as started:
        assert started and not flag.exists()      # running beside the block
        calls.append(("block",))
    assert flag.exists()                          # waited for
    assert flag.read_text() == softarm.__file__
    # this process's share of the loop first (the helper finds it in the cache), then the
    # command's own set-up, then simulate's set-up kernels
    assert calls == [("controller", "pdfl", "rigid"), ("block",), ("setup", "pdfl", "rigid")]


def test_an_error_in_the_block_stops_the_helper(monkeypatch):
    monkeypatch.setattr(prewarm, "closed_loop_cached", lambda: False)
    monkeypatch.setattr(prewarm, "_helper_code", lambda c, p: "import time; time.sleep(60)")
    monkeypatch.setattr(prewarm, "_usable_cores", lambda: 2)
    procs = []
    popen = prewarm.subprocess.Popen
    monkeypatch.setattr(prewarm.subprocess, "Popen", lambda *a, **k: procs.append(popen(*a, **k))
                        or procs[-1])
    with pytest.raises(RuntimeError, match="bad rig"):
        with prewarm.compile_in_parallel():
            raise RuntimeError("bad rig")
    assert len(procs) == 1 and procs[0].returncode is not None and procs[0].returncode != 0


def test_a_failing_share_of_the_compile_does_not_fail_the_command(monkeypatch):
    # this process's share is an optimisation: the kernels compile where they are called
    monkeypatch.setattr(prewarm, "closed_loop_cached", lambda: False)
    monkeypatch.setattr(prewarm, "_helper_code", lambda c, p: "pass")
    monkeypatch.setattr(prewarm, "_usable_cores", lambda: 2)
    monkeypatch.setattr(prewarm, "_compile_setup", lambda c, p: None)

    def broken(c, p):
        raise RuntimeError("numba refused")

    monkeypatch.setattr(prewarm, "_compile_controller", broken)
    ran = []
    with prewarm.compile_in_parallel() as started:
        ran.append(started)
    assert ran == [True]


def test_one_core_starts_nothing(monkeypatch):
    monkeypatch.setattr(prewarm, "closed_loop_cached", lambda: False)
    monkeypatch.setattr(prewarm, "_usable_cores", lambda: 1)
    monkeypatch.setattr(prewarm.subprocess, "Popen", None)
    with prewarm.compile_in_parallel() as started:
        pass
    assert started is False


def test_closed_loop_cached_sees_numbas_index(tmp_path):
    # a fresh cache directory holds no closed loop (so a first run would start the helper)
    import subprocess
    code = ("import softarm._prewarm as p; print(p.closed_loop_cached())")
    env = {**__import__("os").environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"


def test_helper_imports_this_softarm_even_from_a_checkout_directory(tmp_path, monkeypatch):
    """README line 1 runs `softarm paper` inside the source clone: the helper must import
    the installed package (the parent's, whose cache the run reads), not the clone's copy
    that `python -c` would find first in the working directory."""
    import subprocess

    decoy = tmp_path / "softarm"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("raise ImportError('the decoy softarm was imported')\n")
    monkeypatch.chdir(tmp_path)
    argv, env = prewarm._helper_command("import softarm; print(softarm.__file__)")
    out = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == softarm.__file__
