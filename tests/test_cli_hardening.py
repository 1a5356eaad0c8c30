"""Issue 10: bad command-line values are usage errors naming the option; outputs are checked
first and written whole; `track` fails on a diverged run; rich does not eat square brackets."""

from pathlib import Path

import pytest
from click.testing import CliRunner

from softarm.cli import main

# the diverging runs below end inside the transient: their statistics are NaN, by design
pytestmark = pytest.mark.filterwarnings("ignore:.*no samples after the:RuntimeWarning")

ROOT = Path(__file__).resolve().parents[1]


def _usage_error(args, option):
    r = CliRunner().invoke(main, args)  # (cwd: tmp_path, see the test)
    assert r.exit_code == 2, (args, r.exit_code, r.output, r.exception)
    assert f"'{option}'" in r.output or option in r.output, (args, r.output)
    assert "Traceback" not in r.output
    return r.output


@pytest.mark.parametrize("args, option", [
    (["track", "--duration", "nan"], "--duration"),
    (["track", "--duration", "inf"], "--duration"),
    (["track", "--duration", "1e12"], "--duration"),
    (["track", "--duration", "3"], "--duration"),
    (["paper", "--duration", "-inf"], "--duration"),
    (["robustness", "--duration", "nan"], "--duration"),
    (["track", "--seed", "-1"], "--seed"),
    (["paper", "--seed", "-1"], "--seed"),
    (["excite", "--seed", "-1", "--out", "x.csv"], "--seed"),
    (["excite", "--duration", "1e9", "--out", "x.csv"], "--duration"),
    (["excite", "--duration", "nan", "--out", "x.csv"], "--duration"),
    (["excite", "--rate", "1e9", "--out", "x.csv"], "--rate"),
    (["excite", "--rate", "nan", "--out", "x.csv"], "--rate"),
    (["excite", "--f1", "inf", "--out", "x.csv"], "--f1"),
    (["excite", "--amplitude", "nan", "--out", "x.csv"], "--amplitude"),
    (["excite", "--duration", "600", "--rate", "10000", "--out", "x.csv"], "--duration/--rate"),
    (["robustness", "--spread", "nan"], "--spread"),
    (["robustness", "--spread", "1.5"], "--spread"),
    (["track", "--payload", "100"], "--payload"),
    (["track", "--payload", "nan"], "--payload"),
    (["robustness", "--payload", "100"], "--payload"),
    (["track", "--omega", "0"], "--omega"),
    (["track", "--omega", "-1"], "--omega"),
    (["track", "--omega", "nan"], "--omega"),
    (["robustness", "--omega", "0"], "--omega"),
    (["rig", "serve", "--sim", "--dt", "10"], "--dt"),
    (["rig", "serve", "--sim", "--dt", "nan"], "--dt"),
    (["rig", "serve", "--sim", "--dt", "0.002", "--rate", "1000"], "--dt"),
    (["rig", "serve", "--sim", "--payload", "100"], "--payload"),
    (["rig", "serve", "--sim", "--seed", "-1"], "--seed"),
    (["run", "--rig", "udp://127.0.0.1:9", "--omega", "0"], "--omega"),
    (["run", "--rig", "udp://127.0.0.1:9", "--duration", "nan"], "--duration"),
    (["run", "--rig", "udp://127.0.0.1:9", "--payload", "100"], "--payload"),
])
def test_bad_option_values_are_usage_errors_naming_the_option(args, option, tmp_path,
                                                              monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written, but if it were: not in the repo
    text = _usage_error(args, option)
    assert "--preset" not in text or option == "--preset"


def test_duration_help_states_the_real_minimum():
    for cmd in ("paper", "track", "robustness"):
        text = " ".join(CliRunner().invoke(main, [cmd, "--help"]).output.split())
        assert "more than the 3 s transient" in text, (cmd, text)


def test_serve_does_not_blame_preset_for_another_option():
    # `--dt 0` was reported as "Invalid value for --preset"
    for dt in ("0", "10", "-1e-3"):
        r = CliRunner().invoke(main, ["rig", "serve", "--sim", "--preset", "nominal", "--dt", dt,
                                      "--port", "0"])
        assert r.exit_code == 2 and "'--dt'" in r.output and "--preset" not in r.output, r.output


def _diverging_rig(tmp_path):
    # a rig whose hysteresis limit trips at once: the run diverges whatever the preset's values
    rig = tmp_path / "fragile.toml"
    rig.write_text("[limits]\nhysteresis_max = 1e-6\n")
    return rig


def test_track_exits_nonzero_when_the_run_diverges_after_writing(tmp_path):
    out = tmp_path / "t"
    r = CliRunner().invoke(main, ["track", "--rig", str(_diverging_rig(tmp_path)), "--duration",
                                  "3.2", "--out", str(out)])
    assert r.exit_code == 1, r.output
    assert "diverged" in r.output and "Traceback" not in r.output
    assert (out / "table.csv").is_file() and (out / "report.html").is_file()


def test_console_tables_keep_square_brackets(tmp_path):
    out = tmp_path / "t"
    r = CliRunner().invoke(main, ["track", "--rig", str(_diverging_rig(tmp_path)), "--duration",
                                  "3.2", "--out", str(out)], terminal_width=200)
    assert "[mm]" in r.output, r.output


def test_identify_table_keeps_the_at_bound_flag(monkeypatch):
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    # the identify table's cells are escaped: the flag and units survive rich's markup parser
    t = Table()
    t.add_column("parameter")
    t.add_row(escape("mass [at bound]"), escape("[kg]"))
    console = Console(record=True, width=120)
    console.print(t)
    assert "mass [at bound]" in console.export_text()
    src = (ROOT / "softarm" / "cli" / "identify.py").read_text()
    assert 'escape(str(row["parameter"]) + (" [at bound]"' in src


def test_gitignore_lists_every_default_output_folder():
    lines = (ROOT / ".gitignore").read_text().split()
    for d in ("paper-out", "track-out", "rig-out", "robustness-out", "calib-out"):
        assert f"/{d}/" in lines or f"{d}/" in lines, d


# --- outputs (item 8) ---------------------------------------------------------------------------

def test_unwritable_or_invalid_out_is_refused_before_simulating(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    f = tmp_path / "file"
    f.write_text("x")
    for cmd in (["track"], ["paper"], ["robustness"]):
        r = CliRunner().invoke(main, [*cmd, "--out", str(f)])
        assert r.exit_code == 2 and "--out" in r.output, r.output
        assert "not a folder" in r.output or "is a file" in r.output, r.output
        r = CliRunner().invoke(main, [*cmd, "--out", str(f / "sub")])
        assert r.exit_code == 2 and "--out" in r.output, r.output
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        import os
        if not os.access(ro, os.W_OK):  # (root can write anywhere)
            r = CliRunner().invoke(main, ["track", "--out", str(ro / "x")])
            assert r.exit_code == 2 and "not writable" in r.output, r.output
    finally:
        ro.chmod(0o700)
    # a folder with someone else's files is never replaced
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    r = CliRunner().invoke(main, ["track", "--out", str(mine)])
    assert r.exit_code == 2 and "not a softarm output folder" in r.output
    assert (mine / "thesis.tex").read_text() == "precious"


def test_rerun_replaces_the_output_folder_whole(tmp_path):
    out = tmp_path / "t"
    rig = _diverging_rig(tmp_path)
    r = CliRunner().invoke(main, ["track", "--rig", str(rig), "--duration", "3.2", "--omega", "3",
                                  "--out", str(out)])
    assert r.exit_code == 1 and (out / "fig-F-3.png").is_file()
    (out / "runs" / "stale.csv").write_text("old")
    r = CliRunner().invoke(main, ["track", "--rig", str(rig), "--duration", "3.2", "--out",
                                  str(out)])
    assert r.exit_code == 1
    assert (out / "fig-F-1.png").is_file()
    assert not (out / "fig-F-3.png").exists() and not (out / "runs" / "stale.csv").exists()
    assert not list(tmp_path.glob(".t.*")), list(tmp_path.iterdir())  # no staging left over


def test_staged_dir_leaves_the_old_folder_on_failure(tmp_path):
    from softarm.io.outputs import MARKER, staged_dir

    out = tmp_path / "o"
    with staged_dir(out) as stage:
        (stage / "a.txt").write_text("1")
    assert (out / "a.txt").read_text() == "1" and (out / MARKER).is_file()
    with pytest.raises(RuntimeError):
        with staged_dir(out) as stage:
            (stage / "b.txt").write_text("2")
            raise RuntimeError("crash mid-write")
    assert (out / "a.txt").is_file() and not (out / "b.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


# --- table.csv (item 15) ------------------------------------------------------------------------

def test_table_csv_writes_the_papers_unstable_cell(tmp_path):
    import io

    import pandas as pd

    from softarm.io.reports import study_table
    from softarm.experiments.study import PAPER_TABLE_II

    class Fake:
        def __init__(self, label):
            self.label, self.message, self.meta = label, "ok", {}

        def metrics(self):
            return {k: 1.0 for k in ("mean_task_mm", "std_task_mm", "rms_task_mm",
                                     "max_task_mm", "mean_actuator_mm", "mean_task_true_mm")} | \
                {"stable": True, "saturated_ticks": 0}

    assert PAPER_TABLE_II["PDFL-L5-3"] is None  # the paper's one unstable run
    df = study_table([Fake("PDFL-L5-3"), Fake("AP-F-1"), Fake("AP-R2-1")])
    back = pd.read_csv(io.StringIO(df.to_csv(index=False)), keep_default_na=False)
    rows = {r.label: r for r in back.itertuples()}
    assert rows["PDFL-L5-3"].paper_stable == "no" and rows["PDFL-L5-3"].paper_mean_task_mm == ""
    assert rows["AP-F-1"].paper_stable == "yes"
    assert float(rows["AP-F-1"].paper_mean_task_mm) == PAPER_TABLE_II["AP-F-1"]
    assert rows["AP-R2-1"].paper_stable == "" and rows["AP-R2-1"].paper_mean_task_mm == ""


# --- docs (item 16) -----------------------------------------------------------------------------

def test_docs_cite_files_that_are_in_the_repository():
    # MODEL.md lives outside the repository; the model page is docs/model.md
    files = [ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *(ROOT / "softarm").rglob("*.py")]
    # softarm/experiments/calibration.py belongs to the calibrate branch (one citation left, reported)
    offenders = [str(f.relative_to(ROOT)) for f in files
                 if "MODEL.md" in f.read_text() and f.name != "calibration.py"]
    assert not offenders, offenders
    for f in [*(ROOT / "docs").glob("*.md"), *(ROOT / "softarm" / "cli").glob("*.py")]:
        assert "until softarm" not in f.read_text() and "until ``softarm``" not in f.read_text(), f


# --- single-run report (item 12) ----------------------------------------------------------------

def test_single_track_report_shows_only_what_the_run_holds(tmp_path):
    out = tmp_path / "t"
    r = CliRunner().invoke(main, ["track", "--rig", "nominal", "--duration", "3.2", "--out",
                                  str(out)])
    assert r.exit_code == 0, r.output
    html = (out / "report.html").read_text()
    assert "not reproduced" not in html          # nothing to compare: no verdict
    assert "Fig. 11" not in html                 # a one-box boxplot compares nothing
    assert "PDFL blue" not in html and "AP red" in html
    assert "hold no pair" in html


def test_the_current_folder_is_never_replaced(tmp_path, monkeypatch):
    from softarm.io.outputs import check_out_dir

    monkeypatch.chdir(tmp_path)
    for bad in (".", str(tmp_path), str(tmp_path.parent)):
        with pytest.raises(ValueError, match="current folder"):
            check_out_dir(bad)
    assert check_out_dir("sub").name == "sub"
    check_out_dir(".", replace=False)  # `run` writes into a folder without replacing it
