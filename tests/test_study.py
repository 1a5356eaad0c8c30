"""End to end: `softarm paper` and `softarm track` on a short duration write every file."""

import json

import pandas as pd
import pytest
from click.testing import CliRunner

from softarm.cli import main
from softarm.io.reports import orderings
from softarm.experiments.study import PAPER_TABLE_II, paper_scenarios


def test_paper_scenarios_follow_the_boxplot_codes():
    labels = [s.label for s in paper_scenarios()]
    assert labels == list(PAPER_TABLE_II)


#: the paper's findings the README and the report say the simulated study reproduces (on
#: 20 s runs; PDFL-L5-3's divergence comes at 18 s, so tests/test_twin.py checks that one)
CLAIMED = ("AP better than PDFL in every scenario", "AP error grows with speed (1 -> 3 rad/s)",
           "PDFL error grows with speed (1 -> 3 rad/s)", "AP stable in every scenario")


def test_paper_command_writes_every_file(tmp_path):
    out = tmp_path / "paper"
    # 6 s: 3 s of error statistics after the transient (the smallest claimed margin, PDFL-L5
    # 1 -> 3 rad/s, is then 33 -> 39 mm; measured with seed 1)
    result = CliRunner().invoke(main, ["paper", "--out", str(out), "--duration", "6",
                                       "--jobs", "2", "--seed", "1"])
    assert result.exit_code == 0, result.output
    for name in ["report.html", "table.md", "table.csv", "boxplot.png", "study.json"] + \
            [f"fig-{k}-{w}.png" for k in ("F", "L2", "L5") for w in (1, 3)]:
        assert (out / name).stat().st_size > 200, name
    df = pd.read_csv(out / "table.csv")
    required = ["label", "controller", "omega", "payload_kg", "loose", "mean_task_mm",
                "std_task_mm", "rms_task_mm", "max_task_mm", "mean_actuator_mm", "stable",
                "saturated_ticks", "paper_mean_task_mm"]
    assert set(required) <= set(df.columns)
    assert list(df["label"]) == list(PAPER_TABLE_II)
    assert df.loc[df.label == "AP-F-1", "paper_mean_task_mm"].item() == 6.81
    # Parquet run logs by default, each self-contained (no CSV, no sidecar)
    assert len(list((out / "runs").glob("*.parquet"))) == 12
    assert not list((out / "runs").glob("*.csv")) and not list((out / "runs").glob("AP-F-1.json"))
    md = (out / "table.md").read_text()
    assert "| PDFL-L5-3 |" in md and "unstable" in md.split("| PDFL-L5-3 |")[1].splitlines()[0]
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "PDFL-L5-3" in html
    # the simulated orderings the report claims hold, in the numbers of the table itself
    mean = dict(zip(df["label"], df["mean_task_mm"]))
    stable = dict(zip(df["label"], df["stable"].astype(str).str.lower().isin(["true", "yes"])))
    pays = ("F", "L2", "L5")
    assert all(mean[f"AP-{k}-{w}"] < mean[f"PDFL-{k}-{w}"] for k in pays for w in (1, 3))
    for ctrl in ("AP", "PDFL"):
        assert all(mean[f"{ctrl}-{k}-3"] > mean[f"{ctrl}-{k}-1"] for k in pays), ctrl
    assert all(stable[label] for label in mean if label.startswith("AP-"))
    study = json.loads((out / "study.json").read_text())
    holds = {o["claim"]: o["holds"] for o in study["orderings"]}
    assert all(holds[c] for c in CLAIMED), holds


def test_track_command_one_scenario(tmp_path):
    out = tmp_path / "track"
    result = CliRunner().invoke(main, ["track", "--controller", "pdfl", "--omega", "3",
                                       "--payload", "0.2", "--rigid", "--duration", "3.5",
                                       "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert (out / "fig-R2-3.png").exists() and (out / "runs" / "PDFL-R2-3.parquet").exists()


def test_track_logs_in_either_format_hold_the_simulated_values(tmp_path):
    """--log-format csv and parquet --log-precision float64 store the same values as the run
    itself, bit for bit; the default (float32 Parquet) stores each float column but t rounded
    to float32 (exactly np.float32 of the value), t and the integer counts exact."""
    import numpy as np

    from softarm.io.logs import ExperimentLog
    from softarm.experiments.study import Scenario, run_study

    args = ["track", "--controller", "ap", "--omega", "3", "--payload", "0.2", "--duration",
            "3.5", "--seed", "4"]
    variants = {"csv": ["--log-format", "csv"],
                "float64": ["--log-format", "parquet", "--log-precision", "float64"],
                "default": []}
    logs = {}
    for name, extra in variants.items():
        out = tmp_path / name
        result = CliRunner().invoke(main, args + ["--out", str(out)] + extra)
        assert result.exit_code == 0, result.output
        files = sorted(p.name for p in (out / "runs").iterdir())
        fmt = "csv" if name == "csv" else "parquet"
        expected = (["AP-L2-3-metrics.json", "AP-L2-3.csv", "AP-L2-3.json"] if fmt == "csv"
                    else ["AP-L2-3-metrics.json", "AP-L2-3.parquet"])
        assert files == expected
        logs[name] = ExperimentLog.read(out / "runs" / f"AP-L2-3.{fmt}")
    assert {k: log.meta["precision"] for k, log in logs.items()} == {
        "csv": "float64", "float64": "float64", "default": "float32"}
    direct = run_study([Scenario("ap", 3.0, 0.2)], duration=3.5, seed=4)[0].to_log()
    for name, log in logs.items():
        assert list(log.data.columns) == list(direct.data.columns), name
        for c in direct.data.columns:
            a, b = direct.data[c].to_numpy(), log.data[c].to_numpy()
            if name == "default" and c != "t" and a.dtype.kind == "f":
                a = a.astype(np.float32).astype(np.float64)   # IEEE round to nearest, widened
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), (name, c)

        # the metadata round-trips too (but for the creation, wall and CPU times of the runs)
        def meta(m):
            return {**{k: v for k, v in m.items() if k not in ("created", "precision")},
                    "extra": {k: v for k, v in m["extra"].items()
                              if k not in ("wall_time_s", "cpu_time_s")}}
        assert meta(log.meta) == meta(logs["csv"].meta)
        assert log.meta["extra"]["controller"]["name"] == "AP"
    # float32 really rounds (the test above is not vacuous), within its 2**-24 relative step
    q, q32 = direct.q, logs["default"].q
    assert not np.array_equal(q, q32)
    assert np.all(np.abs(q32 - q) <= 2.0**-24 * np.abs(q))
    assert np.isfinite(logs["default"].q).all()


def test_track_log_precision_is_a_checked_choice(tmp_path):
    """A bad --log-precision is refused by click, naming the option and the choices; float32
    with CSV is a usage error naming both options; nothing is written either way."""
    out = tmp_path / "t"
    result = CliRunner().invoke(main, ["track", "--log-precision", "float16", "--out", str(out)])
    assert result.exit_code == 2
    assert "--log-precision" in result.output and "'float32', 'float64'" in result.output
    result = CliRunner().invoke(main, ["track", "--log-precision", "float32", "--log-format",
                                       "csv", "--out", str(out)])
    assert result.exit_code == 2
    assert "(--log-precision float32) needs log_format='parquet' (--log-format parquet)" \
        in result.output
    assert not out.exists()


def test_track_rejects_an_unknown_log_format(tmp_path):
    result = CliRunner().invoke(main, ["track", "--log-format", "xlsx", "--out",
                                       str(tmp_path / "t")])
    assert result.exit_code != 0 and "--log-format" in result.output


def test_track_rejects_bad_rig():
    result = CliRunner().invoke(main, ["track", "--rig", "nowhere.toml"])
    assert result.exit_code != 0 and "does not exist" in result.output


def test_orderings_detect_violations():
    class Fake:
        def __init__(self, label, mean, stable=True):
            self.label, self._m, self.stable = label, mean, stable

        def metrics(self):
            return {"mean_task_mm": self._m, "stable": self.stable}

    good = [Fake("AP-F-1", 1.0), Fake("PDFL-F-1", 2.0), Fake("AP-F-3", 1.5),
            Fake("PDFL-F-3", 3.0)]
    checks = {c: h for c, h, _ in orderings(good)}
    assert checks["AP better than PDFL in every scenario"]
    bad = [Fake("AP-F-1", 3.0), Fake("PDFL-F-1", 2.0)]
    checks = {c: h for c, h, _ in orderings(bad)}
    assert not checks["AP better than PDFL in every scenario"]


def test_durations_inside_the_transient_are_refused():
    result = CliRunner().invoke(main, ["track", "--duration", "1"])
    assert result.exit_code != 0 and "must exceed the 3 s transient" in result.output


def test_report_lists_every_controller_setup(tmp_path):
    out = tmp_path / "t"
    result = CliRunner().invoke(main, ["track", "--omega", "3", "--payload", "0.2",
                                       "--duration", "3.5", "--out", str(out)])
    assert result.exit_code == 0, result.output
    html = (out / "report.html").read_text()
    # the controllers' table: one row per set-up, with its gains and the runs it drove
    assert "AP-L2-3" in html and "<caption" in html and ">Controllers</caption>" in html
    assert "Lambda = 8" in html
    assert "ω = 3 rad/s" in html and "200 g loosely attached" in html


def _signatures_after_job(task):
    from softarm.twin import simulation
    from softarm.experiments.study import _job

    _job(task)
    return len(simulation._closed_loop.signatures)


def test_workers_reuse_the_loop_the_parent_compiled():
    """Workers get the jobs' arguments by fork, not by pickle: an unpickled read-only parameter
    array comes back writeable, a new numba signature that every worker compiled again."""
    from softarm.twin import simulation
    from softarm.experiments import study
    from softarm.twin.plant import RigModel

    rig, model = RigModel.preset("paper-rig"), RigModel.preset("nominal").arm
    tasks = [(sc, rig, model, 0.5, i, {}) for i, sc in enumerate(paper_scenarios()[:3])]
    study._job(tasks[0])
    before = len(simulation._closed_loop.signatures)
    assert list(study._fork_map(_signatures_after_job, tasks[1:], 2)) == [before, before]


def test_paper_cost_measures_the_paper_pipeline_and_leaves_nothing_behind(tmp_path,
                                                                          monkeypatch):
    import tempfile

    from softarm.experiments.study import paper_cost

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    cost = paper_cost(duration=3.5, jobs=2)
    assert set(cost) == {"cpu_s", "wall_s", "simulation_cpu_s", "output_mb"}
    assert 0 < cost["simulation_cpu_s"] < cost["cpu_s"] and cost["wall_s"] > 0
    assert cost["output_mb"] > 1.0               # 12 logs, 7 figures and the report
    assert not list(tmp_path.iterdir())          # the temporary output folder is removed


def test_the_circles_ik_is_solved_before_the_workers_fork(monkeypatch):
    """`_shared_references` leaves every scenario's circle in the IK cache under the key the
    runs look it up with: a run after it solves no IK (the forked workers inherit the cache)."""
    from softarm.experiments import study as st
    from softarm.model import references as refs
    from softarm.twin.plant import RigModel, load_rig

    model = RigModel.preset("nominal").arm
    scenarios = [s for s in st.paper_scenarios() if s.payload_kg == 0.0]     # both speeds
    monkeypatch.setattr(refs, "_IK_CACHE", {})
    st._shared_references(scenarios, model, 4.0, {})
    assert len(refs._IK_CACHE) == 2
    solved = []
    real = refs._path_reference
    monkeypatch.setattr(refs, "_path_reference", lambda *a: solved.append(a) or real(*a))
    rig = load_rig("paper-rig")
    for i, sc in enumerate(scenarios):
        r = st.run_scenario(sc, rig, model, 4.0, i)
        assert r.t.size == 4000
    assert solved == []
    # another duration or step is another key: solved, not taken from the cache
    st.run_scenario(scenarios[0], rig, model, 5.0, 0)
    assert len(solved) == 1


def test_write_paper_returns_the_metrics_its_outputs_show(tmp_path):
    """The metrics are computed once (write_paper) and are those of the results and of
    study.json."""
    from softarm.experiments.study import write_paper

    results, written, outs = write_paper(tmp_path / "out", duration=3.5, seed=1, jobs=1)
    assert len(outs.metrics) == len(results) == 12
    study = json.loads(written["study.json"].read_text())
    for r, m in zip(results, outs.metrics):
        assert m == r.metrics()
        assert study["runs"][r.label]["mean_task_mm"] == pytest.approx(m["mean_task_mm"],
                                                                       rel=1e-12, nan_ok=True)
