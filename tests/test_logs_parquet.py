"""Parquet logs and the Arrow CSV writer: exact round trips, metadata, reader errors, paths."""

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_logs import make_log  # noqa: E402

from softarm.io.logs import (  # noqa: E402
    FORMAT, PARQUET_META_KEY, ExperimentLog, LogFormatError, find_log, log_stem,
)


def _hard_floats(n, seed=1):
    """float64 values that need 17 digits, subnormals, extremes, signed zero, integers."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(n) * 10.0 ** rng.integers(-300, 300, n)
    x[:12] = [0.1 + 0.2, 5e-324, -5e-324, 2.2250738585072014e-308, 1.7976931348623157e308,
              -0.0, 0.0, 1e22, 1e16, 123456789012345678.0, 3.0, -7.0]
    return x


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_float64_round_trip_is_bit_exact(tmp_path, fmt):
    n = 20_000
    x = _hard_floats(n)
    log = ExperimentLog.from_arrays(np.arange(n) / 1000.0, hard=x, smooth=np.sin(np.arange(n)),
                                    meta={"source": "simulated", "seed": 3})
    path, side = log.write(tmp_path / "run", format=fmt)
    assert path.suffix == f".{fmt}" and (side is None) == (fmt == "parquet")
    back = ExperimentLog.read(path)
    for c in ("t", "hard", "smooth"):
        a, b = log.data[c].to_numpy(), back.data[c].to_numpy()
        assert b.dtype == np.float64 and a.tobytes() == b.tobytes(), c   # bits, -0.0 included


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_every_column_type_round_trips(tmp_path, fmt):
    log = make_log()
    path, _ = log.write(tmp_path / f"run.{fmt}")
    back = ExperimentLog.read(path, require=("p_cmd", "q", "cam"))
    pd.testing.assert_frame_equal(back.data, log.data, check_exact=True)
    assert back.data["counts_1"].dtype == np.int64 and back.data["tick"].dtype == np.int64
    assert back.data["fresh"].dtype == bool
    assert np.isnan(back.data["x_cam"].to_numpy()[1:62]).all()      # blank tracker rows
    assert back.meta["format"] == FORMAT and back.meta["units"]["spare"] == "V"
    assert back.meta["extra"] == {"K": [538.18] * 3} and back.meta["seed"] == 0


def test_parquet_and_csv_carry_the_same_metadata(tmp_path):
    log = make_log()
    csv_path, json_path = log.write(tmp_path / "a.csv")
    pq_path, none = log.write(tmp_path / "a.parquet")
    assert none is None and not (tmp_path / "a.json").read_text() == ""
    stored = json.loads(pq.read_schema(pq_path).metadata[PARQUET_META_KEY.encode()])
    assert stored == json.loads(json_path.read_text())
    assert ExperimentLog.read(pq_path).meta == ExperimentLog.read(csv_path).meta


def test_csv_writer_formats_like_the_format_says(tmp_path):
    """Shortest round-trip floats, integral floats with '.0', blank NaN, True/False."""
    log = ExperimentLog.from_arrays(np.array([0.0, 0.001]), flag=np.array([True, False]),
                                    x=np.array([3.0, 0.1 + 0.2]), n=np.array([4, -5]),
                                    cam=np.array([[np.nan] * 3, [0.1, 0.2, 0.3]]))
    path, _ = log.write(tmp_path / "f.csv")
    lines = path.read_text().splitlines()
    assert lines == ["t,x_cam,y_cam,z_cam,flag,x,n", "0.0,,,,True,3.0,4",
                     "0.001,0.1,0.2,0.3,False,0.30000000000000004,-5"]


def test_text_extra_columns_still_round_trip_in_csv(tmp_path):
    log = ExperimentLog.from_arrays(np.array([0.0, 0.001]),
                                    note=np.array(["a, quoted \"x\"", "plain"], dtype=object))
    for fmt in ("csv", "parquet"):
        back = ExperimentLog.read(log.write(tmp_path / "n", format=fmt)[0])
        assert list(back.data["note"]) == ["a, quoted \"x\"", "plain"], fmt


def test_parquet_is_smaller_than_csv(tmp_path):
    log = make_log(n=5000)
    csv_size = log.write(tmp_path / "s.csv")[0].stat().st_size
    pq_size = log.write(tmp_path / "s.parquet")[0].stat().st_size
    assert pq_size < 0.6 * csv_size


def test_format_and_suffix_must_agree(tmp_path):
    log = make_log(n=20)
    with pytest.raises(ValueError, match="suffix says csv"):
        log.write(tmp_path / "x.csv", format="parquet")
    with pytest.raises(ValueError, match="log format must be one of"):
        log.write(tmp_path / "x", format="xlsx")
    assert log.write(tmp_path / "x.json", format="parquet")[0].name == "x.parquet"


def test_find_log_and_stem(tmp_path):
    log = make_log(n=20)
    log.write(tmp_path / "only.parquet")
    log.write(tmp_path / "both.parquet")
    log.write(tmp_path / "both.csv")
    assert find_log(tmp_path / "only") == tmp_path / "only.parquet"
    assert find_log(tmp_path / "both") == tmp_path / "both.csv"          # CSV first
    assert find_log(tmp_path / "both.json") == tmp_path / "both.csv"
    assert find_log(tmp_path / "none") is None and find_log(tmp_path / "x.parquet") is None
    assert ExperimentLog.read(tmp_path / "only").meta["rig"] == log.meta["rig"]
    assert log_stem("runs/AP-F-1.parquet") == "AP-F-1" == log_stem("runs/AP-F-1")


def _write_table(path, columns, meta=None):
    table = pa.table(columns)
    if meta is not None:
        table = table.replace_schema_metadata({PARQUET_META_KEY: meta})
    pq.write_table(table, path)
    return path


def test_parquet_reader_errors_name_file_column_and_row(tmp_path):
    t = np.arange(5) / 100
    p = _write_table(tmp_path / "str.parquet", {"t": t, "q_1": ["a"] * 5, "q_2": t, "q_3": t})
    with pytest.raises(LogFormatError, match=r"column 'q_1' in .*str.parquet must be numeric"):
        ExperimentLog.read(p, require=("q",))
    q = np.full(5, 0.01)
    q[3] = np.nan
    p = _write_table(tmp_path / "nan.parquet", {"t": t, "q_1": q, "q_2": q + 0, "q_3": q + 0})
    with pytest.raises(LogFormatError, match=r"column 'q_1' in .*nan.parquet row 4 is missing"):
        ExperimentLog.read(p, require=("q",))
    with pytest.warns(UserWarning, match="skipped 1 bad row"):
        back = ExperimentLog.read(p, require=("q",), drop_bad_rows=True)
    assert len(back) == 4 and back.meta["skipped_rows"]["rows"] == [4]
    p = _write_table(tmp_path / "back.parquet", {"t": t[::-1].copy()})
    with pytest.raises(LogFormatError, match=r"'t' in .*back.parquet row 2 is not strictly"):
        ExperimentLog.read(p)
    p = _write_table(tmp_path / "frac.parquet", {"t": t, "counts_1": t, "counts_2": t,
                                                 "counts_3": t})
    with pytest.raises(LogFormatError, match=r"row 2 is not an integer count"):
        ExperimentLog.read(p)
    p = _write_table(tmp_path / "meta.parquet", {"t": t}, meta=b'{"format": "other"}')
    with pytest.raises(LogFormatError, match=r"schema metadata 'softarm-log'.*unknown format"):
        ExperimentLog.read(p)
    (tmp_path / "junk.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(LogFormatError, match="not a readable Parquet file"):
        ExperimentLog.read(tmp_path / "junk.parquet")
    p = _write_table(tmp_path / "empty.parquet", {"t": np.zeros(0)})
    with pytest.raises(LogFormatError, match="no data rows"):
        ExperimentLog.read(p)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ExperimentLog.read(tmp_path / "missing.parquet")


def test_foreign_parquet_is_imported_with_mapping_and_units(tmp_path):
    t_ms = np.arange(50, dtype=np.int64)
    p = _write_table(tmp_path / "theirs.parquet",
                     {"time_ms": t_ms, "P1": np.full(50, 40.0), "P2": np.full(50, 50.0),
                      "P3": np.full(50, 60.0)})
    log = ExperimentLog.read(p, mapping={"time_ms": "t", "P1": "p_cmd_1", "P2": "p_cmd_2",
                                         "P3": "p_cmd_3"},
                             units={"time_ms": "ms", "P1": "kPa", "P2": "kPa", "P3": "kPa"},
                             require=("p_cmd",))
    assert log.t[1] == 1e-3 and log.p_cmd[0].tolist() == [4e4, 5e4, 6e4]
    assert log.meta["source"] == "recorded" and log.meta["converted_from_units"]["t"] == "ms"


def test_incomplete_parquet_is_refused_unless_allowed(tmp_path):
    meta = dict(ExperimentLog.read(make_log(n=20).write(tmp_path / "c.csv")[0]).meta,
                complete=False)
    t = np.arange(20) / 1000.0
    p = _write_table(tmp_path / "inc.parquet", {"t": t}, meta=json.dumps(meta).encode())
    with pytest.raises(LogFormatError, match="incomplete log"):
        ExperimentLog.read(p)
    assert ExperimentLog.read(p, allow_incomplete=True).meta["complete"] is False
