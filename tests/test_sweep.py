"""The sweep engine on Dask distributed: specs, tables, determinism across engines, a killed
worker, --resume, and robustness / calibration on the engine.

A real ``dask scheduler`` and two ``dask worker`` processes are started on loopback by the
fixtures (free ports, subprocesses) and stopped by PID in their finalizers. Runs are 4 s (the
statistics need more than the 3 s transient) and few, so the whole file stays short.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

from softarm.cli import main  # noqa: E402
from softarm.twin.plant import RigModel, load_rig  # noqa: E402
from softarm.twin.simulation import STATUS  # noqa: E402
from softarm.experiments.study import Scenario, run_scenario  # noqa: E402
from softarm.experiments.sweep import (Engine, SweepSpec, SweepSpecError, load_spec, run_row,  # noqa: E402
                                       run_seed, run_sweep)

ROOT = Path(__file__).resolve().parents[1]

#: 2 speeds x 2 stiffness factors x 2 random masses x 2 replicates = 16 runs of 4 s
SPEC = {"sweep": {"name": "t", "seed": 7, "duration": 4.0, "payload": 0.5, "batch_size": 2},
        "grid": {"omega": [1.0, 3.0], "rig.stiffness": {"factor": [0.9, 1.1]}},
        "random": {"samples": 2, "rig.mass": {"uniform": [1.1, 1.3]}}}


def _spec(**sweep) -> SweepSpec:
    d = {k: dict(v) for k, v in SPEC.items()}
    d["sweep"].update(sweep)
    d["sweep"]["replicates"] = d["sweep"].get("replicates", 2)
    return SweepSpec.from_dict(d)


# ------------------------------------------------------------------ cluster fixtures
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_cluster(n_workers: int):
    """`dask scheduler` + n `dask worker` (no nanny: the PID is the worker) on loopback."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env}
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host",
                               "127.0.0.1", "--port", str(port), "--no-dashboard"], **quiet)]
    for i in range(n_workers):
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", addr,
                                       "--nthreads", "1", "--no-nanny", "--no-dashboard",
                                       "--host", "127.0.0.1", "--name", f"w{i}"], **quiet))
    from distributed import Client

    deadline = time.monotonic() + 90
    while True:
        try:
            with Client(addr, timeout="5s") as c:
                c.wait_for_workers(n_workers, timeout=max(1.0, deadline - time.monotonic()))
            break
        except (OSError, TimeoutError):
            if time.monotonic() > deadline:
                _stop(procs)
                raise
            time.sleep(0.5)
    return addr, procs


def _stop(procs) -> None:
    for p in reversed(procs):           # workers first, then the scheduler
        if p.poll() is None:
            os.kill(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait()


@pytest.fixture(scope="module")
def cluster():
    addr, procs = _start_cluster(2)
    yield addr
    _stop(procs)


@pytest.fixture(scope="module")
def reference():
    """The 16-run sweep in this process (the engine's one-worker path)."""
    return run_sweep(_spec(), None, workers=1).table


# ------------------------------------------------------------------ specs
@pytest.mark.parametrize("patch, needle", [
    ({"sweep": {"durration": 4.0}}, "[sweep] unknown key 'durration' (did you mean 'duration'?)"),
    ({"grids": {}}, "unknown key 'grids'"),
    ({"grid": {"omegaa": [1.0]}}, "[grid] omegaa: unknown axis 'omegaa'"),
    ({"grid": {"rig.stifness": [500.0]}}, "[grid] rig.stifness: unknown rig key 'stifness' "
                                          "(did you mean 'stiffness'?)"),
    ({"grid": {"rig.regulator.time_constnt": [0.1]}}, "did you mean 'regulator.time_constant'"),
    ({"grid": {"gains.Lambdaa": [4.0]}}, "[grid] gains.Lambdaa: 'Lambdaa' is not a gain of "
                                         "controller 'ap' (did you mean 'Lambda'?)"),
    ({"grid": {"omega": []}}, "[grid] omega: empty axis"),
    ({"grid": {"omega": {"start": 1.0, "stop": 3.0, "num": 0}}}, "[grid] omega num"),
    ({"grid": {"omega": {"start": 3.0, "stop": 1.0, "num": 3}}}, "[grid] omega: bad range"),
    ({"grid": {"omega": [0.0, 1.0]}}, "[grid] omega: 0 rad/s is outside"),
    ({"grid": {"payload": [0.5, 3.0]}}, "[grid] payload: 3 kg is outside"),
    ({"random": {"samples": 3, "rig.mass": {"uniform": [1.3, 1.1]}}},
     "[random] rig.mass uniform: bad range"),
    ({"random": {"samples": 3, "omega": {"choice": []}}}, "[random] omega choice: empty axis"),
    ({"random": {"samples": 3, "rig.mass": {"gaussian": [1, 2]}}},
     "[random] rig.mass: unknown distribution 'gaussian'"),
    ({"random": {"rig.mass": {"uniform": [1.1, 1.3]}}}, "[random] samples: missing"),
    ({"grid": {"rig.mass": [-1.0]}}, "[grid] rig.mass: -1.0 gives an invalid rig"),
    ({"sweep": {"duration": 2.0}}, "[sweep] duration"),
])
def test_bad_specs_name_the_key(patch, needle):
    d = {"sweep": {"duration": 4.0}}
    for table, values in patch.items():
        d[table] = {**d.get(table, {}), **values}
    with pytest.raises(SweepSpecError) as exc:
        SweepSpec.from_dict(d, "bad.toml")
    assert needle in str(exc.value) and "bad.toml" in str(exc.value)


def test_cli_bad_spec_is_a_usage_error_not_a_traceback(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[sweep]\nduration = 4.0\n[grid]\nomega = []\n')
    r = CliRunner().invoke(main, ["sweep", str(p), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "[grid] omega: empty axis" in r.output, r.output
    assert "Traceback" not in r.output
    r = CliRunner().invoke(main, ["sweep", str(p), "--out", str(tmp_path / "o"),
                                  "--scheduler", "localhost"])
    assert r.exit_code == 2 and "tcp://HOST:PORT" in r.output


def test_the_docs_spec_parses_and_a_clash_is_refused():
    import re
    import tomllib

    text = (ROOT / "docs" / "sweeps.md").read_text()
    block = re.search(r"```toml\n(.*?)```", text, re.S).group(1)
    spec = SweepSpec.from_dict(tomllib.loads(block), "docs")
    assert spec.n_runs == 4 * 3 * 3 * 10 == len(spec.runs())
    with pytest.raises(SweepSpecError, match="both set the same rig value"):
        SweepSpec.from_dict({"grid": {"rig.stiffness": [500.0],
                                      "rig.stiffness[0]": {"factor": [1.1]}}})


def test_cli_runs_resumes_and_refuses_to_overwrite(tmp_path):
    import json
    import tomli_w

    spec = tmp_path / "s.toml"
    spec.write_text(tomli_w.dumps({"sweep": {"duration": 3.5},
                                   "grid": {"omega": [1.0, 3.0]}}))
    out = tmp_path / "o"
    args = ["sweep", str(spec), "--out", str(out), "--workers", "1", "--no-figures"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    assert "runs.parquet (2 runs, 0 kept from before)" in text and "median" in text
    assert len(pd.read_parquet(out / "runs.parquet")) == 2
    assert json.loads((out / "sweep.json").read_text())["status"] == "complete"
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2 and "--resume" in r.output, r.output
    r = CliRunner().invoke(main, [*args, "--resume"])
    assert r.exit_code == 0 and "2 kept from before" in " ".join(r.output.split()), r.output
    (tmp_path / "file").write_text("x")
    r = CliRunner().invoke(main, ["sweep", str(spec), "--out", str(tmp_path / "file")])
    assert r.exit_code == 2 and "is a file" in r.output, r.output


def test_example_spec_loads():
    spec = load_spec(ROOT / "examples" / "sweep-payload-speed.toml")
    assert spec.n_runs == len(spec.runs()) == 4 * 3 * 2 * 10


def test_runs_expand_the_grid_and_derive_seeds_from_the_run_index():
    spec = _spec()
    df = spec.runs()
    assert len(df) == spec.n_runs == 2 * 2 * 2 * 2
    assert df["run"].tolist() == list(range(16))
    assert df["seed"].tolist() == [run_seed(7, i) for i in range(16)]
    assert df["seed"].nunique() == 16
    # every grid point x random sample x replicate exactly once
    assert len(df.groupby(["omega", "rig.stiffness*", "sample", "replicate"])) == 16
    masses = df.groupby("sample")["rig.mass"].unique()
    assert all(len(m) == 1 for m in masses) and 1.1 <= df["rig.mass"].min() < 1.3
    # same spec, same runs; another sweep seed, other seeds and draws
    pd.testing.assert_frame_equal(df, _spec().runs())
    other = _spec(seed=8).runs()
    assert not np.array_equal(other["seed"], df["seed"])
    assert not np.array_equal(other["rig.mass"], df["rig.mass"])


def test_a_row_is_the_run_it_describes():
    """The rig axes reach the plant: a row equals run_scenario on the rig built by hand."""
    spec = _spec()
    row = spec.runs().iloc[5]
    base = load_rig("paper-rig")
    k = tuple(np.asarray(base.arm.stiffness) * row["rig.stiffness*"])
    rig = base.replace(arm=base.arm.replace(stiffness=k, mass=row["rig.mass"]))
    r = run_scenario(Scenario("ap", row["omega"], 0.5, loose=True), rig,
                     RigModel.preset("nominal").arm, 4.0, int(row["seed"]))
    got = run_row(rig, RigModel.preset("nominal").arm, "ap", row["omega"], 0.5, True, {}, 4.0,
                  int(row["seed"]))
    assert got["mean_task_mm"] == r.metrics()["mean_task_mm"]
    from softarm.experiments.sweep import _sweep_batch
    ctx = {"base": base, "model": RigModel.preset("nominal").arm, "duration": 4.0,
           "fixed": spec.fixed, "targets": [(a.target, a.factor) for a in spec.axes]}
    batch = _sweep_batch(ctx, [(5, int(row["seed"]), tuple(row[a.column] for a in spec.axes))])
    assert batch[0]["mean_task_mm"] == got["mean_task_mm"]


def test_a_diverged_run_is_a_row():
    spec = SweepSpec.from_dict({"sweep": {"duration": 4.0, "controller": "pdfl",
                                          "payload": 0.5},
                                "grid": {"gains.k_p": [900.0, 14400.0]}})
    t = run_sweep(spec, None, workers=1).table
    ok, bad = t.iloc[0], t.iloc[1]
    assert ok["stable"] and ok["why"] == "" and np.isnan(ok["time_s"])
    assert not bad["stable"] and bad["why"] in STATUS.values()
    assert 0 < bad["time_s"] <= 4.0


# ------------------------------------------------------------------ engines
def test_local_cluster_and_remote_cluster_give_the_same_table_bit_for_bit(reference, cluster,
                                                                          tmp_path):
    local = run_sweep(_spec(), None, workers=2)
    assert local.sidecar["engine"] == {"kind": "local", "workers": 2, "scheduler": "local"}
    remote = run_sweep(_spec(), tmp_path / "remote", scheduler=cluster, figures=False)
    assert remote.sidecar["engine"]["kind"] == "remote"
    assert remote.sidecar["engine"]["workers"] == 2
    for res in (local, remote):
        pd.testing.assert_frame_equal(res.table, reference, check_exact=True)
    back = pd.read_parquet(tmp_path / "remote" / "runs.parquet")
    pd.testing.assert_frame_equal(back, reference, check_exact=True)
    assert reference["stable"].all() and reference["mean_task_mm"].nunique() == 16


def test_outputs_sidecar_summary_and_figures(cluster, tmp_path):
    import json

    res = run_sweep(_spec(), tmp_path / "o", scheduler=cluster)
    side = json.loads((tmp_path / "o" / "sweep.json").read_text())
    assert side["status"] == "complete" and side["runs"] == 16
    assert side["seeds"]["sweep_seed"] == 7 and side["spec"]["grid"]["omega"] == [1.0, 3.0]
    assert side["versions"]["distributed"] and side["versions"]["pyarrow"]
    for name in ("error-vs-omega.png", "error-vs-rig.stiffness.png", "error-vs-rig.mass.png",
                 "map-omega-rig.stiffness.png"):
        assert (tmp_path / "o" / name).stat().st_size > 5000, name
    assert not (tmp_path / "o" / "parts").exists()
    by_axis = pd.read_csv(tmp_path / "o" / "summary-by-axis.csv")
    om = by_axis[by_axis.axis == "omega"]
    assert om["runs"].tolist() == [8, 8]
    # the CI brackets the estimate; the estimate is the median of the group's errors
    assert (om.median_task_mm_lo <= om.median_task_mm).all()
    assert (om.median_task_mm <= om.median_task_mm_hi).all()
    assert (om.median_task_mm_lo < om.median_task_mm_hi).all()
    t = res.table
    assert om["median_task_mm"].tolist() == pytest.approx(
        [t[t.omega == w].mean_task_mm.median() for w in (1.0, 3.0)])
    overall = pd.read_csv(tmp_path / "o" / "summary.csv")
    assert overall["stable_fraction"].tolist() == [1.0]
    # a second run into the same folder must be asked to resume
    with pytest.raises(FileExistsError, match="--resume"):
        run_sweep(_spec(), tmp_path / "o", scheduler=cluster)


class _Stop(Exception):
    pass


def _interrupted(spec, out):
    """Run `spec` into `out` and stop it after 6 runs (3 batches of 2), as a Ctrl-C would."""
    def interrupt(done, total):
        if done >= 6:
            raise _Stop

    with pytest.raises(_Stop):
        run_sweep(spec, out, workers=1, progress=interrupt, figures=False)


def test_resume_after_an_interrupted_sweep_gives_the_same_table(reference, tmp_path):
    out = tmp_path / "r"
    _interrupted(_spec(), out)
    parts = list((out / "parts").glob("*.parquet"))
    assert len(parts) == 3                       # 3 batches of 2 finished before the stop
    seen = []
    res = run_sweep(_spec(), out, workers=1, resume=True, figures=False,
                    progress=lambda d, t: seen.append(d))
    assert seen[0] == 6 and seen[-1] == 16 and res.sidecar["resumed_runs"] == 6
    pd.testing.assert_frame_equal(res.table, reference, check_exact=True)
    # resuming a finished sweep runs nothing and gives the same table again
    again = run_sweep(_spec(), out, workers=1, resume=True, figures=False)
    assert again.sidecar["resumed_runs"] == 16
    pd.testing.assert_frame_equal(again.table, reference, check_exact=True)
    with pytest.raises(ValueError, match="different sweep"):
        run_sweep(_spec(seed=8), out, workers=1, resume=True)


def test_resume_survives_a_write_killed_midway_and_refuses_a_changed_rig(reference, tmp_path):
    # a part whose write was killed leaves parts/X.parquet.tmp: the resume still completes
    # and leaves no parts/ behind; a damaged sweep.json is named, not taken for another sweep;
    # a rig file edited between the stop and the resume is refused (the table would mix rigs)
    import json

    out = tmp_path / "r"
    _interrupted(_spec(), out)
    (out / "parts" / "runs-99.parquet.tmp").write_bytes(b"PAR1 half a file")
    res = run_sweep(_spec(), out, workers=1, resume=True, figures=False)
    pd.testing.assert_frame_equal(res.table, reference, check_exact=True)
    assert not (out / "parts").exists()
    assert json.loads((out / "sweep.json").read_text())["status"] == "complete"

    bad = tmp_path / "bad"
    _interrupted(_spec(), bad)
    (bad / "sweep.json").write_text('{"kind": "softarm sw')
    with pytest.raises(ValueError, match="sweep.json is unreadable"):
        run_sweep(_spec(), bad, workers=1, resume=True, figures=False)

    rig = tmp_path / "my-rig.toml"
    rig.write_text('base = "paper-rig"\nmass = 1.3\n')
    moved = tmp_path / "moved"
    _interrupted(_spec(rig=str(rig)), moved)
    rig.write_text('base = "paper-rig"\nmass = 1.4\n')
    with pytest.raises(ValueError, match="rig and model changed"):
        run_sweep(_spec(rig=str(rig)), moved, workers=1, resume=True, figures=False)


def test_engine_errors_name_the_extra_or_the_cluster():
    from softarm.cli._options import engine_error
    from softarm.experiments.sweep import EngineError
    msg = engine_error(ImportError("No module named 'distributed'"), None).message
    assert "[sweep] extra" in msg and "pip install" in msg
    msg = engine_error(EngineError("batch 3 failed"), "tcp://10.0.0.5:8786").message
    assert "tcp://10.0.0.5:8786" in msg and "batch 3 failed" in msg


def test_grid_values_equal_after_normalising_are_refused():
    d = {k: dict(v) for k, v in SPEC.items()}
    d["grid"] = {**d.get("grid", {}), "controller": ["ap", "AP"]}
    with pytest.raises(SweepSpecError, match="listed twice"):
        SweepSpec.from_dict(d)


def test_a_killed_worker_loses_nothing(reference):
    addr, procs = _start_cluster(2)
    try:
        victim = procs[2]
        killed = []

        def kill(done, total):
            # after the first finished batch, while both workers hold batches
            if done > 0 and not killed:
                os.kill(victim.pid, signal.SIGKILL)
                victim.wait(timeout=10)
                killed.append(done)

        res = run_sweep(_spec(), None, scheduler=addr, progress=kill)
        assert killed and killed[0] < 16
        assert res.sidecar["engine"]["workers"] == 1     # the survivor finished the sweep
        pd.testing.assert_frame_equal(res.table, reference, check_exact=True)
    finally:
        _stop(procs)


def test_engine_refuses_bad_addresses_and_unreachable_schedulers():
    with pytest.raises(ValueError, match="tcp://HOST:PORT"):
        Engine("localhost:8786")
    with pytest.raises(ValueError, match="workers"):
        Engine(workers=0)
    with pytest.raises(ConnectionError, match="cannot reach the Dask scheduler"):
        Engine(f"tcp://127.0.0.1:{_free_port()}", timeout=1.0).__enter__()


# ------------------------------------------------------------------ robustness, calibrate
def test_robustness_on_the_engine_matches_in_process(cluster, tmp_path):
    from softarm.experiments.robustness import run_robustness

    kw = dict(samples=3, spread=0.2, duration=4.0, seed=3)
    a = run_robustness(**kw, jobs=1)
    b = run_robustness(**kw, scheduler=cluster)
    pd.testing.assert_frame_equal(a.table, b.table, check_exact=True)
    assert b.run_info["engine"] == "remote" and b.run_info["workers"] == 2
    # the sampled rigs are those of sample_rigs, with seed + i per sample
    from softarm.experiments.robustness import sample_rigs
    rigs = sample_rigs(load_rig("paper-rig"), 3, 0.2, 3)
    assert a.table["mass"].tolist() == [r.arm.mass for r in rigs for _ in range(2)]
    assert a.table["seed"].tolist() == [3, 3, 4, 4, 5, 5]
    b.save(tmp_path)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "robustness.parquet"), b.table)


def test_calibrate_on_the_engine_matches_in_process(cluster):
    from softarm.experiments.calibration import calibrate

    kw = dict(free="mass,stiffness", duration=3.5, seed=1, budget=5,
              observed={"AP-F-1": 5.0, "PDFL-F-1": 20.0})
    a = calibrate(**kw, jobs=1)
    b = calibrate(**kw, scheduler=cluster)
    assert b.settings["engine"]["kind"] == "remote"
    assert [r["x"] for r in a.evaluations] == [r["x"] for r in b.evaluations]
    assert [r["loss"] for r in a.evaluations] == [r["loss"] for r in b.evaluations]
    assert len(a.evaluations) == 5


def test_workers_of_another_softarm_version_are_refused(cluster, monkeypatch):
    import softarm._version
    from softarm.experiments.sweep import EngineError

    monkeypatch.setattr(softarm._version, "__version__", "0.0.0-other")
    with pytest.raises(EngineError, match="do not run softarm 0.0.0-other"):
        Engine(cluster).__enter__()
