"""Start-up cost: help and commands that plot nothing import neither matplotlib nor pandas.

Each check runs in a fresh interpreter (a test process has imported everything already).
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("matplotlib", "pandas", "pyarrow")


def _modules_after(code: str) -> set:
    probe = (code + "\nimport json, sys\n"
             f"print(json.dumps([m for m in {HEAVY!r} + ('numba',) if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
                         timeout=120)
    assert out.returncode == 0, out.stderr
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["paper", "--help"],
                                  ["track", "--help"], ["identify", "--help"],
                                  ["rig", "--help"], ["run", "--help"], ["excite", "--help"],
                                  ["animate", "--help"], ["bench", "--help"]])
def test_help_imports_no_plotting_or_tables(args):
    code = ("from softarm.cli import main\n"
            "try:\n"
            f"    main({args!r})\n"
            "except SystemExit as exc:\n"
            "    assert exc.code in (0, None), exc.code\n")
    assert not _modules_after(code) & set(HEAVY)


def test_import_softarm_loads_no_numba_until_the_model_is_used():
    assert _modules_after("import softarm") == set()
    code = ("import softarm\nfrom softarm.model.parameters import Arm\n"
            "assert softarm.Arm is Arm and 'Arm' in dir(softarm)\nsoftarm.MultiSectionArm")
    assert _modules_after(code) == {"numba"}     # loaded when the model is first used


def test_streaming_a_log_needs_no_pandas(tmp_path):
    # the rig loop's writer (LogStream) runs in the real-time process: no pandas, no Arrow
    code = ("from softarm.io.logs import LogStream\n"
            f"s = LogStream({str(tmp_path / 'live.csv')!r}, ['t', 'q_1'])\n"
            "s.write_row([0.0, 0.01]); s.close()\n")
    assert not _modules_after(code) & set(HEAVY)


def test_the_rig_entry_point_loads_the_rig_commands_alone():
    """`python -m softarm.cli.rig` is what a rig's real-time machine runs: it must not load the
    full command line (study, calibration, plotting) nor warn about its own import."""
    import subprocess
    import sys

    code = ("import sys, softarm.cli.rig\n"
            "heavy = [m for m in ('softarm.experiments.study', 'softarm.experiments.calibration',"
            " 'softarm.cli._main', 'matplotlib') if m in sys.modules]\n"
            "assert not heavy, heavy\n")
    out = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    out = subprocess.run([sys.executable, "-P", "-W", "error::RuntimeWarning", "-m",
                          "softarm.cli.rig", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and "rig" in out.stdout, out.stderr


@pytest.mark.parametrize("log_format", ["parquet", "csv"])
def test_paper_imports_no_pandas_in_any_process(tmp_path, log_format):
    """`softarm paper` writes its run logs and its table without pandas (issue 12: importing
    it is ~0.3 s of the command's CPU): neither the parent nor a forked worker imports it."""
    seen = tmp_path / "pandas-imported-by.txt"
    out = tmp_path / "out"
    code = f"""
import os, sys
class _Watch:   # the forked workers inherit it: an import of pandas anywhere is recorded
    def find_spec(self, name, path=None, target=None):
        if name == "pandas":
            with open({str(seen)!r}, "a") as fh:
                fh.write(str(os.getpid()) + "\\n")
        return None
sys.meta_path.insert(0, _Watch())
from softarm.cli import main
try:
    main(["paper", "--duration", "3.1", "--out", {str(out)!r}, "--log-format", {log_format!r}])
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
"""
    assert "pandas" not in _modules_after(code)
    assert not seen.exists(), f"pandas imported by process(es) {seen.read_text().split()}"
    suffix = ".parquet" if log_format == "parquet" else ".csv"
    assert (out / "table.csv").is_file() and len(list((out / "runs").glob(f"*{suffix}"))) == 12
