"""End to end: `softarm paper` and `softarm track` on a short duration write every file."""

import pandas as pd
from click.testing import CliRunner

from softarm.cli import main
from softarm.reports import orderings
from softarm.study import PAPER_TABLE_II, paper_scenarios


def test_paper_scenarios_follow_the_boxplot_codes():
    labels = [s.label for s in paper_scenarios()]
    assert labels == list(PAPER_TABLE_II)


def test_paper_command_writes_every_file(tmp_path):
    out = tmp_path / "paper"
    result = CliRunner().invoke(main, ["paper", "--out", str(out), "--duration", "3.5",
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
    assert len(list((out / "runs").glob("*.csv"))) == 12
    md = (out / "table.md").read_text()
    assert "| PDFL-L5-3 |" in md and "unstable" in md.split("| PDFL-L5-3 |")[1].splitlines()[0]
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "PDFL-L5-3" in html


def test_track_command_one_scenario(tmp_path):
    out = tmp_path / "track"
    result = CliRunner().invoke(main, ["track", "--controller", "pdfl", "--omega", "3",
                                       "--payload", "0.2", "--rigid", "--duration", "3.5",
                                       "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert (out / "fig-R2-3.png").exists() and (out / "runs" / "PDFL-R2-3.csv").exists()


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
