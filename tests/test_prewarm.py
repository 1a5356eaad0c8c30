"""The parallel first-run compile (`softarm._prewarm`): the helper compiles the signature
`simulate` calls, and the context manager starts, waits for and stops its helper."""

import sys
import time

import numba
import pytest

import softarm
import softarm._prewarm as prewarm
import softarm.simulation as S
from softarm.controllers import make_controller
from softarm.payloads import Payload
from softarm.plant import RigModel
from softarm.references import Circle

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


def test_nothing_is_started_when_the_loop_is_cached(monkeypatch):
    monkeypatch.setattr(prewarm, "closed_loop_cached", lambda: True)
    monkeypatch.setattr(prewarm.subprocess, "Popen", None)    # would fail if called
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
    setup = []
    monkeypatch.setattr(prewarm, "_compile_setup", lambda c, p: setup.append((c, p)))
    monkeypatch.setattr(prewarm, "_usable_cores", lambda: 2)
    with prewarm.compile_in_parallel("pdfl", "rigid") as started:
        assert started and not flag.exists()      # running beside the block
    assert flag.exists()                          # waited for
    assert flag.read_text() == softarm.__file__
    assert setup == [("pdfl", "rigid")]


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
