"""float32 and float64 storage of Parquet logs (``ExperimentLog.write(precision=...)``,
``--log-precision``): what is stored, what reads back, what the metadata says, and that the
study's numbers do not depend on it."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from softarm.io.logs import (LOG_PRECISIONS, ExperimentLog, LogFormatError,
                             study_log_precision)

DATA = Path(__file__).parent / "data" / "logs-v1"


def v1_arrays(n: int = 200) -> dict:
    """A small log's columns (seeded): smooth signals plus sensor-like noise, quantised
    counts, tracker rows on every 50th sample, a float and an integer extra column.
    ``tests/data/logs-v1`` holds this log as written by softarm before float32 logs existed
    (format_version 1, no ``precision`` key)."""
    rng = np.random.default_rng(12)
    t = np.arange(n) * 1e-3
    q = 0.05 + 0.02 * np.sin(np.outer(t, [3.0, 5.0, 7.0])) + rng.normal(0, 1e-5, (n, 3))
    cam = np.full((n, 3), np.nan)
    cam[::50] = rng.normal(0, 0.05, (len(cam[::50]), 3))
    return {"t": t, "p_cmd": 2e5 + 1e5 * np.cos(np.outer(t, [1.0, 2.0, 3.0])),
            "p_meas": 2e5 + rng.normal(0, 300.0, (n, 3)), "q": q,
            "qd": rng.normal(0, 0.01, (n, 3)), "counts": np.round(q / 1.309e-5),
            "cam": cam, "Khat_1": rng.normal(10, 1, n), "tick": np.arange(n, dtype=np.int64)}


def make_log() -> ExperimentLog:
    cols = v1_arrays()
    return ExperimentLog.from_arrays(cols.pop("t"), meta={"source": "simulated", "seed": 12},
                                     **cols)


def _float32(a: np.ndarray) -> np.ndarray:
    return a.astype(np.float32).astype(np.float64)


def test_float64_parquet_and_csv_round_trip_bit_for_bit(tmp_path):
    log = make_log()
    for name in ("run.parquet", "run.csv"):
        path, _ = log.write(tmp_path / name, precision="float64")
        back = ExperimentLog.read(path)
        assert back.meta["precision"] == "float64"
        for c in log.data.columns:
            a, b = log.data[c].to_numpy(), back.data[c].to_numpy()
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), (name, c)


def test_float32_parquet_stores_float32_and_reads_back_the_float32_values(tmp_path):
    log = make_log()
    path, side = log.write(tmp_path / "run.parquet", precision="float32")
    assert side is None
    schema = pq.read_schema(path)
    types = {f.name: str(f.type) for f in schema}
    assert types["t"] == "double"                         # time stays exact
    assert types["counts_1"] == types["tick"] == "int64"  # integers stay integers
    assert all(types[c] == "float" for c in ("p_cmd_1", "p_meas_2", "q_3", "qd_1", "x_cam",
                                             "Khat_1"))
    assert json.loads(schema.metadata[b"softarm-log"])["precision"] == "float32"
    back = ExperimentLog.read(path)
    assert back.meta["precision"] == "float32"
    for c in log.data.columns:
        a, b = log.data[c].to_numpy(), back.data[c].to_numpy()
        if a.dtype.kind == "f" and c != "t":
            a = _float32(a)   # the nearest float32, widened exactly: no looser tolerance
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), c
    # the rounding is real, and within float32's half step (2**-24 relative)
    q = log.q
    assert not np.array_equal(back.q, q)
    assert np.all(np.abs(back.q - q) <= 2.0**-24 * np.abs(q))
    assert np.isnan(back.group("cam")).sum() == np.isnan(log.group("cam")).sum()


def test_float32_parquet_is_smaller_and_rewrites_as_float64_exactly(tmp_path):
    log = make_log()
    p64, _ = log.write(tmp_path / "a.parquet", precision="float64")
    p32, _ = log.write(tmp_path / "b.parquet", precision="float32")
    assert p32.stat().st_size < 0.8 * p64.stat().st_size
    # a float32 log read and written as float64 keeps its (widened) values and says float64
    back = ExperimentLog.read(p32)
    p, _ = back.write(tmp_path / "c.parquet")
    again = ExperimentLog.read(p)
    assert again.meta["precision"] == "float64"
    assert again.q.tobytes() == back.q.tobytes()


def test_write_refuses_bad_precisions(tmp_path):
    log = make_log()
    assert LOG_PRECISIONS == ("float32", "float64")
    with pytest.raises(ValueError, match="log precision must be one of float32, float64"):
        log.write(tmp_path / "run.parquet", precision="float16")
    with pytest.raises(ValueError, match="a CSV log is always float64"):
        log.write(tmp_path / "run.csv", precision="float32")
    assert not any(tmp_path.iterdir())


def test_study_log_precision_defaults():
    assert study_log_precision("parquet") == "float32"
    assert study_log_precision("csv") == "float64"
    assert study_log_precision("parquet", "float64") == "float64"
    # worded for both an API caller (keywords) and the command line (options)
    with pytest.raises(ValueError, match=re.escape(
            "log_precision='float32' (--log-precision float32) needs log_format='parquet' "
            "(--log-format parquet)")):
        study_log_precision("csv", "float32")
    with pytest.raises(ValueError, match="log precision must be one of"):
        study_log_precision("parquet", "double")
    with pytest.raises(ValueError, match="log format must be one of"):
        study_log_precision("xlsx")


@pytest.mark.parametrize("name", ["run.parquet", "run.csv"])
def test_logs_written_before_float32_existed_read_back_bit_for_bit(name):
    """tests/data/logs-v1 was written by softarm b7631b7 (float64, no 'precision' key):
    the reader returns its values exactly and reports no precision it was not told."""
    back = ExperimentLog.read(DATA / name)
    assert "precision" not in back.meta and back.meta["format_version"] == 1
    log = make_log()
    assert list(back.data.columns) == list(log.data.columns)
    for c in log.data.columns:
        a, b = log.data[c].to_numpy(), back.data[c].to_numpy()
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), (name, c)


def test_a_bad_precision_in_the_metadata_is_refused(tmp_path):
    shutil.copy(DATA / "run.csv", tmp_path / "run.csv")
    meta = json.loads((DATA / "run.json").read_text())
    (tmp_path / "run.json").write_text(json.dumps({**meta, "precision": "float16"}))
    with pytest.raises(LogFormatError, match="'precision' must be one of 'float32', 'float64',"
                                             " got 'float16'"):
        ExperimentLog.read(tmp_path / "run.csv")


def test_paper_tables_do_not_depend_on_the_log_precision(tmp_path):
    """The metrics, table.csv and Table II come from the float64 runs in memory, before
    storage: float32 and float64 logs give byte-identical tables and metrics files."""
    from softarm.experiments.study import write_paper

    outs = {}
    for precision in ("float32", "float64"):
        out = tmp_path / precision
        write_paper(out, duration=3.5, seed=3, jobs=1, log_precision=precision)
        outs[precision] = out
        log = ExperimentLog.read(out / "runs" / "AP-L2-3.parquet")
        assert log.meta["precision"] == precision
    a, b = outs["float32"], outs["float64"]
    assert (a / "table.csv").read_bytes() == (b / "table.csv").read_bytes()
    assert (a / "table.md").read_bytes() == (b / "table.md").read_bytes()
    metrics = sorted(p.name for p in (a / "runs").glob("*-metrics.json"))
    assert len(metrics) == 12
    for m in metrics:
        assert (a / "runs" / m).read_bytes() == (b / "runs" / m).read_bytes(), m
    assert (json.loads((a / "study.json").read_text())["runs"]
            == json.loads((b / "study.json").read_text())["runs"])
    # the stored logs do differ (float32 is smaller): the equality above is not vacuous
    sa = sum(p.stat().st_size for p in (a / "runs").glob("*.parquet"))
    sb = sum(p.stat().st_size for p in (b / "runs").glob("*.parquet"))
    assert sa < 0.6 * sb
