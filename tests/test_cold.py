"""`softarm bench --only cold` runs the first-ever `softarm track` as a fresh install would:
nothing cached, neither numba's kernels nor matplotlib's font list."""

import os
import subprocess
import sys

from softarm.bench import BENCHMARKS, UNITS, first_run_env


def test_the_first_run_env_has_empty_numba_and_matplotlib_caches(tmp_path):
    env = first_run_env(str(tmp_path))
    assert env["NUMBA_CACHE_DIR"].startswith(str(tmp_path))
    assert env["MPLCONFIGDIR"].startswith(str(tmp_path))
    # both tools take them: numba's cache and matplotlib's font list land there
    code = ("import numba.core.config as c, matplotlib as m; "
            "print(c.CACHE_DIR); print(m.get_cachedir())")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    numba_dir, mpl_dir = out.stdout.split()
    assert numba_dir == env["NUMBA_CACHE_DIR"]
    assert mpl_dir == env["MPLCONFIGDIR"]
    assert os.listdir(mpl_dir) == [] or all(n.startswith("fontlist") for n in
                                           os.listdir(mpl_dir))


def test_the_other_variables_are_kept(tmp_path, monkeypatch):
    monkeypatch.setenv("SOFTARM_TEST_MARK", "kept")
    assert first_run_env(str(tmp_path))["SOFTARM_TEST_MARK"] == "kept"


def test_the_cold_bench_reports_the_load_with_its_figures():
    assert "cold" in BENCHMARKS
    for key in ("track_cold_s", "track_cold_cpu_s", "track_warm_s", "track_cold_load"):
        assert key in UNITS
