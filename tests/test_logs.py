"""Experiment-log format: exact round trip, import of foreign logs, and every input error."""

import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from tolerances import EXACT  # noqa: E402

from softarm.io.logs import (  # noqa: E402
    CANONICAL_COLUMNS, COLUMN_GROUPS, DEFAULT_COUNTS_TO_M, FORMAT, ExperimentLog,
    LogFormatError,
)


def make_log(n=500, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 1000.0
    cam = np.full((n, 3), np.nan)
    cam[::62] = rng.uniform(-0.2, 0.4, (len(range(0, n, 62)), 3))
    return ExperimentLog.from_arrays(
        t, p_cmd=rng.uniform(5e3, 1.1e5, (n, 3)), p_meas=rng.uniform(5e3, 1.1e5, (n, 3)),
        q=rng.uniform(0, 0.07, (n, 3)), qd=rng.normal(0, 0.1, (n, 3)),
        counts=rng.integers(-5000, 5000, (n, 3)), cam=cam,
        # Values that need all 17 digits, subnormals and large exponents must survive too.
        spare=np.concatenate([[0.1 + 0.2, 5e-324, 1.7976931348623157e308, -0.0],
                              rng.standard_normal(n - 4)]),
        tick=np.arange(n, dtype=np.int64), fresh=rng.random(n) < 0.5,
        meta={"source": "simulated", "seed": 0, "rig": "sim", "extra": {"K": [538.18] * 3},
              "units": {"spare": "V"}})


def write_csv(path, text):
    path.write_text(text)
    return path


def test_canonical_table_covers_the_format():
    assert len(CANONICAL_COLUMNS) == sum(len(g.columns) for g in COLUMN_GROUPS)
    assert CANONICAL_COLUMNS["p_cmd_2"].unit == "Pa"
    assert CANONICAL_COLUMNS["z_cam"].unit == "m" and CANONICAL_COLUMNS["z_cam"].blanks
    assert DEFAULT_COUNTS_TO_M == pytest.approx(2 * math.pi * 0.005 / 2400, rel=EXACT)


def test_round_trip_is_exact(tmp_path):
    log = make_log()
    csv_path, json_path = log.write(tmp_path / "run")
    assert csv_path.name == "run.csv" and json_path.name == "run.json"
    back = ExperimentLog.read(csv_path, require=("p_cmd", "q", "cam"))
    pd.testing.assert_frame_equal(back.data, log.data, check_exact=True)
    assert back.data["counts_1"].dtype == np.int64
    assert back.data["tick"].dtype == np.int64 and back.data["fresh"].dtype == bool
    assert back.meta == json.loads(json_path.read_text())
    assert back.meta["format"] == FORMAT and back.meta["units"]["spare"] == "V"
    assert back.meta["extra"] == {"K": [538.18] * 3}


def test_accessors_shapes_and_camera_rows(tmp_path):
    log = make_log(n=200)
    assert log.t.shape == (200,) and log.q.shape == (200, 3)
    np.testing.assert_array_equal(log.p_cmd[:, 1], log.data["p_cmd_2"].to_numpy())
    t_cam, xyz = log.camera()
    np.testing.assert_array_equal(t_cam, log.t[::62])
    assert xyz.shape == (4, 3) and not np.isnan(xyz).any()
    assert log.meta["sample_rate_hz"] == 1000.0
    with pytest.raises(LogFormatError, match="no column 'tau_1'"):
        log.group("tau")


def test_from_arrays_rejects_bad_shapes_and_time():
    t = np.arange(5) / 100
    with pytest.raises(LogFormatError, match=r"q must have shape \(N, 3\) = \(5, 3\)"):
        ExperimentLog.from_arrays(t, q=np.zeros((5, 2)))
    with pytest.raises(LogFormatError, match="not strictly increasing"):
        ExperimentLog.from_arrays(t[[0, 2, 1, 3, 4]], q=np.zeros((5, 3)))
    with pytest.raises(LogFormatError, match="source"):
        ExperimentLog.from_arrays(t, meta={"source": "guessed"})


def test_import_with_mapping_and_units(tmp_path):
    path = write_csv(tmp_path / "matlab.csv",
                     "time_ms,P1,P2,P3,enc1,enc2,enc3,l1,l2,l3,flow\n"
                     "0,60,61,62,0,10,-20,1.5,2.5,3.5,7\n"
                     "1,60.5,61,62,1,11,-21,1.6,2.6,3.6,8\n"
                     "2,61,61,62,2,12,-22,1.7,2.7,3.7,9\n")
    mapping = {"time_ms": "t", "P1": "p_cmd_1", "P2": "p_cmd_2", "P3": "p_cmd_3",
               "enc1": "q_true_1", "enc2": "q_true_2", "enc3": "q_true_3",
               "l1": "q_1", "l2": "q_2", "l3": "q_3"}
    units = {"time_ms": "ms", "P1": "kPa", "P2": "kPa", "P3": "kPa", "enc1": "counts",
             "enc2": "counts", "enc3": "counts", "l1": "mm", "l2": "mm", "l3": "mm"}
    log = ExperimentLog.read(path, mapping, units, require=("t", "p_cmd", "q"),
                             counts_to_m=1e-3)
    np.testing.assert_allclose(log.t, [0, 1e-3, 2e-3], rtol=EXACT, atol=0)
    np.testing.assert_allclose(log.p_cmd[1], [60.5e3, 61e3, 62e3], rtol=EXACT)
    np.testing.assert_allclose(log.q[2], [1.7e-3, 2.7e-3, 3.7e-3], rtol=EXACT)
    np.testing.assert_allclose(log.group("q_true")[2], [2e-3, 12e-3, -22e-3], rtol=EXACT)
    np.testing.assert_array_equal(log.data["flow"].to_numpy(), [7.0, 8.0, 9.0])
    assert log.meta["converted_from_units"]["p_cmd_1"] == "kPa"
    assert log.meta["source"] == "recorded"


def test_default_counts_factor_is_the_lpd3806(tmp_path):
    path = write_csv(tmp_path / "c.csv", "t,l1,l2,l3\n0,0,100,2000\n0.001,1,101,2001\n")
    log = ExperimentLog.read(path, {"l1": "q_1", "l2": "q_2", "l3": "q_3"},
                             {"l1": "counts", "l2": "counts", "l3": "counts"}, require=("q",))
    np.testing.assert_allclose(log.q[0], np.array([0, 100, 2000]) * DEFAULT_COUNTS_TO_M,
                               rtol=EXACT)


def test_units_from_header_brackets_and_suffixes(tmp_path):
    path = write_csv(tmp_path / "h.csv",
                     "t [ms],p_cmd_1_kPa,p_cmd_2 [bar],p_cmd_3_psi,x_cam [mm],y_cam_mm,"
                     "z_cam [mm],q_1 [mm],q_2 [mm],q_3 [mm]\n"
                     "0,60,0.6,10,,,,1,2,3\n"
                     "1,61,0.61,11,100,200,300,1,2,3\n")
    log = ExperimentLog.read(path, require=("p_cmd", "cam", "q"))
    np.testing.assert_allclose(log.t, [0, 1e-3], rtol=EXACT, atol=0)
    np.testing.assert_allclose(log.p_cmd[1], [61e3, 0.61e5, 11 * 6894.757293168361],
                               rtol=EXACT)
    t_cam, xyz = log.camera()
    np.testing.assert_allclose(xyz, [[0.1, 0.2, 0.3]], rtol=EXACT)
    assert list(log.data.columns[:4]) == ["t", "p_cmd_1", "p_cmd_2", "p_cmd_3"]


def test_suffix_of_another_quantity_is_not_a_unit(tmp_path):
    # 'p_cmd_1_m' is not a pressure unit: the column stays an extra, so p_cmd is missing.
    path = write_csv(tmp_path / "s.csv", "t,p_cmd_1_m\n0,1\n0.001,2\n")
    log = ExperimentLog.read(path)
    assert "p_cmd_1_m" in log.data.columns and not log.has("p_cmd")


def test_blank_tracker_cells_are_legal(tmp_path):
    path = write_csv(tmp_path / "cam.csv", "t,q_1,q_2,q_3,x_cam,y_cam,z_cam\n"
                     "0,0.01,0.02,0.03,,,\n0.001,0.01,0.02,0.03,0.1,0.2,0.3\n"
                     "0.002,0.01,0.02,0.03,NaN,NaN,NaN\n")
    log = ExperimentLog.read(path, require=("q", "cam"))
    t_cam, _ = log.camera()
    np.testing.assert_array_equal(t_cam, [0.001])


def error_of(path, **kw):
    with pytest.raises(LogFormatError) as info:
        ExperimentLog.read(path, **kw)
    return str(info.value)


def test_missing_column_suggests_closest_name(tmp_path):
    path = write_csv(tmp_path / "run.csv", "t,p_cmd_1,p_cmd_2,p_cmd_3,q1,q_2,q_3\n"
                     "0,6e4,6e4,6e4,0.01,0.01,0.01\n")
    msg = error_of(path, require=("p_cmd", "q"))
    assert msg == (f"column 'q_1' missing in {path}; did you mean 'q1'? "
                   "(pass mapping={'q1': 'q_1'})")
    path2 = write_csv(tmp_path / "r2.csv", "time,q1,q2,q3\n0,0.01,0.01,0.01\n")
    assert "column 't' missing" in error_of(path2)
    assert "columns 'q_1', 'q_2', 'q_3' missing" in error_of(
        write_csv(tmp_path / "r3.csv", "t,a\n0,1\n"), require=("q",))


def test_non_numeric_cell_names_line_and_text(tmp_path):
    rows = "".join(f"{i / 1000},{6e4}\n" for i in range(4810))
    path = write_csv(tmp_path / "run.csv", "t,p_cmd_1\n" + rows[:-1] + "\n4.81,nan?\n")
    # The header is line 1, so the 4811th data row is line 4812.
    assert error_of(path) == "column 'p_cmd_1' in " + str(path) + \
        " line 4812 is not a number: 'nan?'"


def test_nan_and_blank_in_required_columns(tmp_path):
    path = write_csv(tmp_path / "n.csv", "t,q_1,q_2,q_3\n0,0.01,0.01,0.01\n"
                     "0.001,NaN,0.01,0.01\n")
    assert "column 'q_1' in " in error_of(path, require=("q",))
    assert "line 3 is NaN ('NaN')" in error_of(path, require=("q",))
    path = write_csv(tmp_path / "b.csv", "t,q_1,q_2,q_3\n0,0.01,0.01,0.01\n0.001,0.01,,0.01\n")
    assert "column 'q_2' in " + str(path) + " line 3 is blank" in error_of(path)


def test_time_must_increase_strictly(tmp_path):
    path = write_csv(tmp_path / "t.csv", "t,q_1\n0,0.01\n0.001,0.01\n0.001,0.01\n")
    msg = error_of(path)
    assert msg.startswith(f"column 't' in {path} line 4 is not strictly increasing")


def test_empty_and_header_only(tmp_path):
    assert error_of(write_csv(tmp_path / "e.csv", "")).endswith("is empty (expected a header"
                                                                 " of column names on line 1)")
    assert "header but no data rows" in error_of(write_csv(tmp_path / "h.csv", "t,q_1\n"))


def test_structural_errors(tmp_path):
    assert "line 3 has 3 fields, the header has 2" in error_of(
        write_csv(tmp_path / "f.csv", "t,q_1\n0,1\n0.001,1,2\n"))
    assert "column 't' appears twice" in error_of(write_csv(tmp_path / "d.csv", "t,t\n0,0\n"))
    assert "comma-separated" in error_of(write_csv(tmp_path / "s.csv", "t;q_1\n0;1\n"))
    assert "line 3 is blank" in error_of(write_csv(tmp_path / "b.csv", "t\n0\n\n1\n"))


def test_mapping_and_units_errors(tmp_path):
    path = write_csv(tmp_path / "m.csv", "time,P1\n0,60\n0.001,60\n")
    assert "mapping names column 'tme', which is not in" in error_of(
        path, mapping={"tme": "t"})
    assert "did you mean 'p_cmd_1'?" in error_of(path, mapping={"time": "t", "P1": "p_cmd1"})
    assert "unit 'furlong' (argument) is not a pressure unit" in error_of(
        path, mapping={"time": "t", "P1": "p_cmd_1"}, units={"P1": "furlong"})
    path = write_csv(tmp_path / "c.csv", "t [ms],q_1\n0,0.01\n1,0.01\n")
    assert "conflicting units 's' (argument), 'ms' (header)" in error_of(path, units={"t": "s"})


def test_implausible_units_are_caught(tmp_path):
    path = write_csv(tmp_path / "run.csv", "t,q_1\n0,12.5\n0.001,42.0\n")
    assert error_of(path).startswith(f"column 'q_1' in {path}: values up to 42.0 declared as m"
                                     " look like mm")
    path = write_csv(tmp_path / "p.csv", "t,P1\n0,60000\n0.001,61000\n")
    assert "values up to 61000.0 declared as kPa look like Pa" in error_of(
        path, mapping={"P1": "p_cmd_1"}, units={"P1": "kPa"})
    path = write_csv(tmp_path / "pa.csv", "t,p_cmd_1\n0,60\n0.001,61\n")
    assert "declared as Pa look like kPa" in error_of(path)
    path = write_csv(tmp_path / "ts.csv", "t,q_1\n0,0.01\n1,0.01\n2,0.01\n")
    assert "median time step 1.0 declared as s looks like ms" in error_of(path)
    path = write_csv(tmp_path / "tm.csv", "t_ms,q_1\n0,0.01\n0.001,0.01\n")
    assert "declared as ms looks like s" in error_of(path)
    # The same file reads when the checks are off.
    assert len(ExperimentLog.read(path, check_units=False)) == 2


def test_sidecar_format_and_version_are_checked(tmp_path):
    csv_path, json_path = make_log(n=20).write(tmp_path / "run.csv")
    meta = json.loads(json_path.read_text())
    json_path.write_text(json.dumps({**meta, "format_version": 2}))
    assert error_of(csv_path) == (f"{json_path}: unknown format_version 2"
                                  " (this softarm reads version 1)")
    json_path.write_text(json.dumps({**meta, "format": "other-log"}))
    assert "unknown format 'other-log'" in error_of(csv_path)
    json_path.write_text(json.dumps({**meta, "sample_rate_hz": 16.0}))
    assert "sample_rate_hz 16.0 does not match" in error_of(csv_path)


def test_drop_bad_rows_counts_and_reports(tmp_path):
    path = write_csv(tmp_path / "bad.csv", "t,q_1,q_2,q_3\n"
                     "0,0.01,0.01,0.01\n0.001,x,0.01,0.01\n0.002,0.01,0.01,0.01\n"
                     "0.0015,0.01,0.01,0.01\n0.003,0.01,,0.01\n0.004,0.01,0.01,0.01\n")
    with pytest.raises(LogFormatError, match="line 3 is not a number: 'x'"):
        ExperimentLog.read(path, require=("q",))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = ExperimentLog.read(path, require=("q",), drop_bad_rows=True)
    assert log.meta["skipped_rows"]["count"] == 3
    assert log.meta["skipped_rows"]["lines"] == [3, 5, 6]
    np.testing.assert_array_equal(log.t, [0, 0.002, 0.004])
    assert len(caught) == 1 and "skipped 3 bad row(s) at lines 3, 5, 6" in str(caught[0].message)


def test_partial_tracker_row_is_an_error(tmp_path):
    path = write_csv(tmp_path / "pc.csv", "t,x_cam,y_cam,z_cam\n0,,,\n0.001,0.1,,0.3\n")
    assert "line 3: tracker row is partly blank (x_cam, z_cam given" in error_of(path)
    path = write_csv(tmp_path / "nc.csv", "t,x_cam,y_cam,z_cam\n0,,,\n0.001,,,\n")
    assert "tracker columns x_cam, y_cam, z_cam are all blank" in error_of(
        path, require=("cam",))


def test_unknown_require_group():
    with pytest.raises(ValueError, match="unknown column group 'pressure'"):
        ExperimentLog.read("nowhere.csv", require=("pressure",))
