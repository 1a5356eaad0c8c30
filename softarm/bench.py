"""Benchmarks behind ``softarm bench``: speed figures printed, never asserted.

Each benchmark returns a dict of named figures; `run` collects them. Figures are medians over
repeats, and compile time is measured apart from run time (in fresh subprocesses, cold = empty
numba cache, warm = populated cache).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numba as nb
import numpy as np

from softarm.model.dynamics import forward_dynamics
from softarm.model.multisection_dynamics import forward_dynamics as _ms_forward_dynamics
from softarm.model.parameters import Arm
from softarm.twin.plant import rk4_step

#: registry of benchmark functions: name -> (callable(quick) -> dict of figures, description)
BENCHMARKS: dict[str, tuple[Callable[[bool], dict], str]] = {}

#: measured runs of `softarm paper` whose median the paper figures are
PAPER_RUNS = 3

UNITS = {
    "host_reference_cpu_s": "s CPU of a fixed Python + numpy + memory workload, median of 3 "
                            "(compare the CPU figures of two runs on one machine by it)",
    "host_load_1min": "1-minute load average when the benchmarks started",
    "host_cpus": "logical CPUs",
    "forward_dynamics_us": "µs per evaluation, compiled loop",
    "forward_dynamics_call_us": "µs per Arm.forward_dynamics Python call",
    "multisection_forward_dynamics_us": "µs per evaluation, 2 sections, compiled loop (wall)",
    "multisection_forward_dynamics_cpu_us": "µs CPU time per evaluation, 2 sections",
    "multisection_forward_dynamics_n1_us": "µs per evaluation, N = 1 through the N-section path",
    "multisection_forward_dynamics_n2_us": "µs per evaluation, N = 2",
    "multisection_forward_dynamics_n3_us": "µs per evaluation, N = 3",
    "multisection_forward_dynamics_n4_us": "µs per evaluation, N = 4",
    "import_cold_s": "s, import + compile, empty numba cache",
    "import_warm_s": "s, import + compile, warm numba cache",
    "track_cold_s": "s wall, first-ever `softarm track` (empty numba cache), all defaults",
    "track_cold_cpu_s": "s CPU (all processes, incl. the compile helper) of that run",
    "track_warm_s": "s wall, the same command again (warm cache)",
    "track_cold_load": "1-minute load average just before that first-ever run",
    "closed_loop_rtf": "simulated s per wall s, AP, loose 0.5 kg, 3 rad/s, compiled loop",
    "closed_loop_tick_us": "µs CPU per 1 kHz tick of that run (median), compiled loop",
    "closed_loop_tick_floor_ratio": "that tick over its floor, 4 forward-dynamics evaluations (CPU)",
    "plant_step_us": "µs CPU per plant RK4 step (twin, loose 0.5 kg payload), compiled loop",
    "closed_loop_python_rtf": "simulated s per wall s, same run with a plain-Python controller",
    "paper_warm_s": f"s wall, `softarm paper` (default duration), warm cache, median of "
                    f"{PAPER_RUNS} runs (1 with --quick)",
    "paper_warm_cpu_s": "s CPU (all processes) of those runs, median",
    "paper_warm_cpu_range_s": "s CPU, smallest and largest of those runs",
    "paper_output_mb": "MB (1e6 bytes) written by one run (default: float32 Parquet logs)",
    "identify_60s_wall_s": "s wall, identification from 60 s of 1 kHz data (compiled)",
    "identify_60s_cpu_s": "s CPU (all threads) of that identification",
    "identify_60s_nfev": "model simulations (function evaluations) of that fit",
    "identify_60s_njev": "Jacobian evaluations of that fit",
    "simulate_60s_s": "s, one model simulation of the 60 s log",
    "sweep_runs_per_s": "runs per wall s on the local Dask cluster (10 s runs, AP, 3 rad/s)",
    "closed_loop_runs_per_s": "runs per wall s of the same runs in one process (one core)",
    "sweep_speedup": "sweep_runs_per_s over closed_loop_runs_per_s",
    "sweep_workers": "worker processes of the local cluster",
    "sweep_cpu_s_per_run": "s CPU per run on the engine (workers)",
    "sweep_client_cpu_s_per_run": "s CPU per run of the client process",
    "closed_loop_cpu_s_per_run": "s CPU per run in one process",
    "sweep_cpu_efficiency": "closed_loop_cpu_s_per_run over sweep_cpu_s_per_run",
}


def benchmark(name: str, description: str):
    """Register a benchmark function under `name`."""
    def deco(fn):
        BENCHMARKS[name] = (fn, description)
        return fn
    return deco


def _host_workload() -> None:
    """A fixed mix of what the commands spend CPU on: a Python loop, numpy matrix products
    and fresh memory (page faults)."""
    acc = 0
    for i in range(2_000_000):
        acc += i * i
    a = np.random.default_rng(0).random((400, 400))
    for _ in range(20):
        a = a @ a
        a /= np.abs(a).max()
    for _ in range(30):
        b = np.ones(4_000_000)
        b += 1.0
        del b


@benchmark("host", "the shared host's speed: CPU time of a fixed workload (a yardstick for "
           "the CPU figures, which move with the host) and the load average")
def bench_host(quick: bool = False) -> dict:
    times = []
    for _ in range(1 if quick else 3):
        t0 = time.process_time()
        _host_workload()
        times.append(time.process_time() - t0)
    return {"host_reference_cpu_s": float(np.median(times)),
            "host_load_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan"),
            "host_cpus": os.cpu_count() or 0}


@nb.njit(cache=True)
def _fd_loop(p, q, qd, tau, h, f, n, qdd):
    acc = 0.0
    for i in range(n):
        # perturb the state so that nothing can be hoisted out of the loop
        q[0] = 0.01 + 1e-9 * (i & 1023)
        forward_dynamics(p, q, qd, tau, h, f, qdd)
        acc += qdd[0]
    return acc


def _median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


@benchmark("dynamics", "forward dynamics (M, C, G and the 3x3 solve)")
def bench_dynamics(quick: bool = False) -> dict:
    arm = Arm.paper()
    p = arm.vector
    q = np.array([0.01, 0.02, 0.03])
    qd = np.array([0.1, -0.2, 0.05])
    tau = np.array([10.0, 12.0, 14.0])
    h = np.array([0.1, 0.2, 0.3])
    f = np.zeros(3)
    qdd = np.empty(3)
    n = 20_000 if quick else 200_000
    _fd_loop(p, q, qd, tau, h, f, 10, qdd)
    t = _median_time(lambda: _fd_loop(p, q, qd, tau, h, f, n, qdd), 5 if quick else 9)
    q = np.array([0.01, 0.02, 0.03])
    arm.forward_dynamics(q, qd, tau, h)
    m = 2_000 if quick else 20_000
    tc = _median_time(lambda: [arm.forward_dynamics(q, qd, tau, h) for _ in range(m)], 5)
    return {"forward_dynamics_us": t / n * 1e6, "forward_dynamics_call_us": tc / m * 1e6}


@nb.njit(cache=True)
def _msfd_loop(pp, q, qd, tau, h, f, n, qdd, work, mz):
    acc = 0.0
    for i in range(n):
        q[0] = 0.01 + 1e-9 * (i & 1023)
        _ms_forward_dynamics(pp, q, qd, tau, h, f, qdd, work, mz)
        acc += qdd[0]
    return acc


def _median_times(fn, repeats):
    """Medians of (wall, CPU) seconds of fn() over repeats."""
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


@benchmark("multisection", "forward dynamics of N = 1..4 paper sections in series")
def bench_multisection(quick: bool = False) -> dict:
    from softarm.model.multisection_dynamics import workspace
    arm = Arm.paper()
    out = {}
    for ns in (1, 2, 3, 4):
        pp = np.ascontiguousarray(np.stack([arm.vector] * ns))
        rng = np.random.default_rng(0)
        q = rng.uniform(0.0, 0.03, 3 * ns)
        qd = 0.1 * rng.standard_normal(3 * ns)
        tau = np.full(3 * ns, 10.0)
        h = np.full(3 * ns, 0.1)
        f = np.zeros(3)
        qdd = np.empty(3 * ns)
        work, mz = workspace(ns)
        _msfd_loop(pp, q, qd, tau, h, f, 10, qdd, work, mz)
        n = 20_000 if quick else 200_000
        wall, cpu = _median_times(lambda: _msfd_loop(pp, q, qd, tau, h, f, n, qdd, work, mz),
                                  5 if quick else 9)
        out[f"multisection_forward_dynamics_n{ns}_us"] = wall / n * 1e6
        if ns == 2:
            out["multisection_forward_dynamics_us"] = wall / n * 1e6
            out["multisection_forward_dynamics_cpu_us"] = cpu / n * 1e6
    return out


@benchmark("multisection_closed_loop", "two-section closed loop: AP, loose 0.5 kg payload, "
           "3-D figure-eight at 3 rad/s, 20 s")
def bench_multisection_closed_loop(quick: bool = False) -> dict:
    from softarm.twin.multisection_sim import BENCH_UNITS, bench_figures
    UNITS.update(BENCH_UNITS)
    return bench_figures(quick)


@benchmark("closed_loop", "one closed-loop run: AP, loose 0.5 kg payload, 3 rad/s, 20 s; the "
           "plant step alone")
def bench_closed_loop(quick: bool = False) -> dict:
    from softarm.control import AdaptivePassivity, PythonController
    from softarm.model.payloads import Payload
    from softarm.model.references import Circle
    from softarm.twin.simulation import simulate

    duration = 5.0 if quick else 20.0
    kw = dict(payload=Payload.loose(0.5), duration=duration)
    simulate(AdaptivePassivity(), "paper-rig", Circle(omega=3.0), **{**kw, "duration": 0.1})
    metas = [simulate(AdaptivePassivity(), "paper-rig", Circle(omega=3.0), **kw).meta
             for _ in range(3 if quick else 7)]
    if any(m["status"] != "completed" for m in metas):
        raise RuntimeError(f"the benchmark run did not complete: {metas[0]['status']}")
    wall = float(np.median([m["wall_time_s"] for m in metas]))
    # CPU time of the compiled loop (its scratch allocation aside, no set-up or result arrays)
    ticks = round(duration / metas[0]["dt"])
    tick = float(np.median([m["cpu_time_s"] for m in metas])) / ticks * 1e6

    class _Py(PythonController):
        # the same AP law through the Python path: a Python call per tick
        def __init__(self):
            super().__init__(AdaptivePassivity().model)
            self._ap = AdaptivePassivity()

        def initial_state(self):
            return self._ap.initial_state()

        def step(self, state, t, dt, q, qd, qr, qdr, qddr):
            return self._ap.step(state, t, dt, q, qd, qr, qdr, qddr)

    simulate(_Py(), "paper-rig", Circle(omega=3.0), **{**kw, "duration": 0.05})   # compile
    py = simulate(_Py(), "paper-rig", Circle(omega=3.0), **{**kw, "duration": 2.0})
    fd = _forward_dynamics_cpu_us(quick)
    return {"closed_loop_rtf": duration / wall, "closed_loop_tick_us": tick,
            "closed_loop_tick_floor_ratio": tick / (4.0 * fd),
            "plant_step_us": _plant_step_us(quick),
            "closed_loop_python_rtf": 2.0 / py.meta["wall_time_s"]}


def _forward_dynamics_cpu_us(quick: bool) -> float:
    """CPU µs per compiled forward-dynamics evaluation (the tick's floor is 4 of them)."""
    p = Arm.paper().vector
    q, qd = np.array([0.01, 0.02, 0.03]), np.array([0.1, -0.2, 0.05])
    tau, h, f, qdd = np.array([10.0, 12.0, 14.0]), np.array([0.1, 0.2, 0.3]), np.zeros(3), np.empty(3)
    _fd_loop(p, q, qd, tau, h, f, 10, qdd)
    n = 20_000 if quick else 200_000
    _, cpu = _median_times(lambda: _fd_loop(p, q, qd, tau, h, f, n, qdd), 5 if quick else 9)
    return cpu / n * 1e6


@nb.njit(cache=True)
def _rk4_loop(arm, reg, act, pay, x0, n, x, ps, f, ws):
    for k in range(n):
        for i in range(x.shape[0]):
            x[i] = x0[i]
        # a different setpoint each step, so that nothing can be hoisted out of the loop
        ps[0] = x0[9] + (k & 7)
        rk4_step(arm, reg, act, pay, x, ps, f, 1e-3, ws)
    return x[0]


def _plant_step_us(quick: bool) -> float:
    """CPU µs per RK4 step of the twin (paper-rig) plant with a swinging 0.5 kg payload."""
    from softarm.model.payloads import Payload
    from softarm.twin.plant import RigModel, initial_state, plant_workspace

    rig = RigModel.preset("paper-rig")
    pay = Payload.loose(0.5)
    x0 = initial_state(rig, pay, np.full(3, 1e5))
    x0[3:9] = [0.05, -0.03, 0.02, 0.1, 0.2, 0.1]   # moving, with hysteresis
    x0[13] += 0.003                                  # the payload off its rest
    args = (rig.arm.vector, rig.regulator.vector, rig.actuator.vector, pay.vector, x0)
    scratch = (np.empty_like(x0), x0[9:12].copy(), np.zeros(3), plant_workspace())
    _rk4_loop(*args, 10, *scratch)
    n = 20_000 if quick else 200_000
    _, cpu = _median_times(lambda: _rk4_loop(*args, n, *scratch), 5 if quick else 9)
    return cpu / n * 1e6


@benchmark("paper", f"`softarm paper` end to end (warm), default duration; median of {PAPER_RUNS} "
           "runs (1 with --quick)")
def bench_paper(quick: bool = False) -> dict:
    import resource

    runs = 1 if quick else PAPER_RUNS
    walls, cpus, sizes = [], [], []
    with tempfile.TemporaryDirectory() as out:
        # a short run first, so that the numba cache is warm whatever ran before (the shortest
        # duration accepted: just over the 3 s transient the statistics leave out)
        subprocess.run([sys.executable, "-P", "-m", "softarm.cli", "paper", "--out", out + "/warm",
                        "--duration", "3.5"], check=True, capture_output=True)
        shutil.rmtree(out + "/warm")
        # several runs: one run's CPU time moves by 10-20 % with what the shared host does
        for k in range(runs):
            target = f"{out}/run{k}"
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            args = [sys.executable, "-P", "-m", "softarm.cli", "paper", "--out", target]
            if quick:
                args += ["--duration", "4"]
            subprocess.run(args, check=True, capture_output=True)
            walls.append(time.perf_counter() - t0)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            # the CLI process and any processes it started (reaped children: RUSAGE_CHILDREN)
            cpus.append((after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime))
            sizes.append(sum(f.stat().st_size for f in Path(target).rglob("*") if f.is_file()))
            shutil.rmtree(target)
    return _paper_summary(walls, cpus, sizes)


def _paper_summary(walls, cpus, sizes) -> dict:
    """The paper figures of several runs: median wall and CPU [s], the CPU range, the median
    output [MB]."""
    return {"paper_warm_s": float(np.median(walls)), "paper_warm_cpu_s": float(np.median(cpus)),
            "paper_warm_cpu_range_s": [float(min(cpus)), float(max(cpus))],
            "paper_output_mb": float(np.median(sizes)) / 1e6}


@benchmark("sweep", "the sweep engine on a local Dask cluster (one worker per core): 10 s runs "
           "at 3 rad/s, AP, loose 0.5 kg, against one core's closed-loop rate")
def bench_sweep(quick: bool = False) -> dict:
    from softarm.experiments.sweep import sweep_runs_per_s
    return sweep_runs_per_s(quick=quick)


@benchmark("identification", "identify m, K, D, Bouc-Wen from 60 s of 1 kHz chirp data")
def bench_identification(quick: bool = False) -> dict:
    from softarm.experiments.identification import bench_identification as run
    return run(quick)


@benchmark("rig", "20 s AP run at 1 kHz over UDP against a simulated rig server; vent under a flood")
def bench_rig(quick: bool = False) -> dict:
    from .rig.experiment import BENCH_UNITS, bench_rig as run
    from .rig.flood import FLOOD_UNITS, bench_flood_vent
    UNITS.update(BENCH_UNITS)
    UNITS.update(FLOOD_UNITS)
    out = run(quick)
    out.update(bench_flood_vent(quick))
    return out


_WARMUP = "import softarm; softarm.warmup()"


@benchmark("import", "first import softarm + compilation (fresh subprocesses)")
def bench_import(quick: bool = False) -> dict:
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", _WARMUP], env=env, check=True)
            times.append(time.perf_counter() - t0)
        warm = [times[1]]
        for _ in range(0 if quick else 2):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", _WARMUP], env=env, check=True)
            warm.append(time.perf_counter() - t0)
    return {"import_cold_s": times[0], "import_warm_s": float(np.median(warm))}


def first_run_env(tmp: str) -> dict:
    """The environment of a first-ever run, as a fresh install sees it: an empty numba cache
    (``NUMBA_CACHE_DIR``) and an empty matplotlib configuration and cache
    (``MPLCONFIGDIR``: matplotlib builds its font list on first import), both under `tmp`.

    What else a fresh venv has is the same here: pip byte-compiles the installed modules, so
    a first run does not compile .pyc files either.
    """
    return {**os.environ, "NUMBA_CACHE_DIR": os.path.join(tmp, "numba"),
            "MPLCONFIGDIR": os.path.join(tmp, "matplotlib")}


@benchmark("cold", "first-ever `softarm track` as in a fresh venv (empty numba cache, empty "
           "matplotlib cache), then warm (fresh subprocesses; the cold run compiles on two "
           "cores, see softarm._prewarm)")
def bench_cold(quick: bool = False) -> dict:
    import resource

    out = {"track_cold_load": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        env = first_run_env(tmp)
        for name in ("cold", "warm"):
            args = [sys.executable, "-P", "-m", "softarm.cli", "track", "--out", f"{tmp}/{name}"]
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(args, env=env, check=True, capture_output=True)
            out[f"track_{name}_s"] = time.perf_counter() - t0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            if name == "cold":
                out["track_cold_cpu_s"] = ((after.ru_utime - before.ru_utime)
                                           + (after.ru_stime - before.ru_stime))
    return out


def run(names=None, quick: bool = False, progress=None) -> dict:
    """Run the named benchmarks (all if None); return one flat dict of figures."""
    out: dict = {}
    for name, (fn, _) in BENCHMARKS.items():
        if names and name not in names:
            continue
        if progress:
            progress(name)
        out.update(fn(quick))
    return out
