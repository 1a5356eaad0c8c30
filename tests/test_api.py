"""softarm.api: lazy exposure, argument errors, and the commands agreeing with the functions."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

import softarm
from softarm import api


def test_import_softarm_stays_cheap_and_exposes_the_api_lazily():
    code = ("import sys, softarm\n"
            "heavy = [m for m in ('matplotlib', 'pandas', 'softarm.api') if m in sys.modules]\n"
            "f = softarm.track\n"
            "after = [m for m in ('matplotlib', 'pandas') if m in sys.modules]\n"
            "print(heavy, after, f.__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split("\n")[0]
    assert out == "[] [] softarm.api"
    for name in softarm._API:
        assert getattr(softarm, name) is getattr(api, name)
    assert set(softarm._API) <= set(dir(softarm))
    with pytest.raises(AttributeError, match="no_such"):
        softarm.no_such


@pytest.mark.parametrize("call, word", [
    (lambda: api.track(duration=2.0), "duration"),
    (lambda: api.track(duration=float("nan")), "duration"),
    (lambda: api.track("pid"), "controller"),
    (lambda: api.track(omega=0.0), "omega"),
    (lambda: api.track(payload_kg=3.0), "payload_kg"),
    (lambda: api.track(seed=-1), "seed"),
    (lambda: api.paper(jobs=0), "jobs"),
    (lambda: api.paper(rig="no-such-rig"), "no-such-rig"),
    (lambda: api.excite("sawtooth"), "signal"),
    (lambda: api.excite(actuator=4), "actuator"),
    (lambda: api.excite(duration=600.0, rate=10000.0), "samples"),
    (lambda: api.excite(f1=float("inf")), "f1"),
    (lambda: api.excite("multisine", duration=1.0, f0=0.1, f1=0.5), "harmonic"),
    (lambda: api.excite(offset_kpa=20.0, amplitude_kpa=50.0, duration=1.0), "regulator minimum"),
    (lambda: api.run_robustness(samples=0), "samples"),
    (lambda: api.run_robustness(spread=0.95), "spread"),
    (lambda: api.serve_sim(dt=0.01), "dt"),
])
def test_bad_arguments_raise_value_errors_naming_them(call, word):
    with pytest.raises(ValueError, match=word):
        call()


def test_validate_kinematics_of_a_missing_log(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        api.validate_kinematics(tmp_path / "nope.csv")


def test_load_model_presets_files_and_arms(tmp_path):
    from softarm.twin.plant import RigModel

    nominal = RigModel.preset("nominal").arm
    assert api.load_model("nominal") == nominal
    assert api.load_model("paper-rig") == RigModel.preset("paper-rig").arm
    assert api.load_model(nominal) is nominal
    f = tmp_path / "arm.toml"
    f.write_text("mass = 1.5\n")
    assert api.load_model(f) == nominal.replace(mass=1.5)   # missing keys from nominal
    with pytest.raises((ValueError, OSError)):
        api.load_model(tmp_path / "missing.toml")


def test_excite_command_writes_what_the_function_returns(tmp_path):
    from softarm.cli.excite import excite
    from softarm.io.logs import ExperimentLog

    args = ["--signal", "multisine", "--actuator", "all", "--duration", "2", "--f0", "0.5",
            "--camera", "--seed", "4", "--out", str(tmp_path / "cli.csv")]
    r = CliRunner().invoke(excite, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    res = api.excite("multisine", actuator="all", duration=2.0, f0=0.5, camera=True, seed=4)
    files = res.save(tmp_path / "api.csv")
    assert set(files) == {"csv", "json", "png"} and files["png"].stat().st_size > 0
    cli, fn = (ExperimentLog.read(tmp_path / n) for n in ("cli.csv", "api.csv"))
    pd.testing.assert_frame_equal(cli.to_pandas(), fn.to_pandas())
    assert res.camera_frames == int(np.sum(~np.isnan(fn.group("cam")[:, 0]))) > 0
    assert f"{res.camera_frames} tracker frames" in r.output
    side = json.loads((tmp_path / "cli.json").read_text())
    assert side["extra"]["excite_options"]["rig_spec"] == "paper-rig"   # the command's options
    side = json.loads((tmp_path / "api.json").read_text())
    assert side["extra"]["excite_options"]["signal"] == "multisine"     # the call's arguments
    assert side["extra"]["programme"]["kind"] == "multisine"
    # a folder gets excitation.csv
    assert res.save(tmp_path / "d", figures=False)["csv"] == tmp_path / "d" / "excitation.csv"


def test_study_result_indexing_and_track_result_views():
    res = api.track("pdfl", omega=1.0, duration=3.5, seed=1)
    assert isinstance(res, api.StudyResult) and len(res) == 1
    assert res["PDFL-F-1"] is res.run is res[0] and res.labels == ["PDFL-F-1"]
    with pytest.raises(KeyError, match="PDFL-F-1"):
        res["AP-F-1"]
    ticks = res.to_pandas()
    assert len(ticks) == res.run.t.size and "q_meas_1" in ticks
    table = res.table()
    assert list(table["label"]) == ["PDFL-F-1"]
    assert table["mean_task_mm"].iloc[0] == pytest.approx(res.metrics()["mean_task_mm"])
    assert res.settings["model"] == "nominal"
