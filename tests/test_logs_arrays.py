"""The pandas-free writers: `softarm.io.logs.write_arrays` (a run's log from its arrays) writes
the files the DataFrame-based writer wrote, byte for byte; `softarm.io.reports.study_rows` /
`_csv_text` (the study table) write a table.csv that reads back as `study_table`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from softarm.control import make_controller
from softarm.io import logs
from softarm.io.logs import ExperimentLog, LogFormatError, write_arrays
from softarm.io.reports import (_TABLE_COLUMNS, _csv_cell, _csv_text, _markdown, study_rows,
                                study_table)
from softarm.model.payloads import Payload
from softarm.model.references import Circle
from softarm.twin.simulation import simulate

CREATED = "2026-01-02T03:04:05+00:00"   # pinned, so that two writes are comparable


@pytest.fixture(scope="module")
def run():
    # loose payload: payload_pos_* columns; AP: controller-state extras (Khat_*, Dhat_*)
    return simulate(make_controller("ap"), "paper-rig", Circle(omega=3.0),
                    payload=Payload.loose(0.2), duration=1.3, ramp=0.2, seed=4)


def _arrays(run):
    meta, columns = run._log_columns()
    # and a boolean and an integer extra column (the Parquet writer's other branches)
    columns |= {"flag": run.t > 0.5, "tick": np.arange(run.t.size, dtype=np.int32)}
    return {**meta, "created": CREATED}, columns


# ---- the writers as they were before write_arrays (DataFrame in, pa.array on its columns)

def _old_write_csv(data: pd.DataFrame, path: Path) -> None:
    kinds = [data[c].dtype.kind for c in data.columns]
    assert all(k in "fiub" for k in kinds)
    columns = []
    for c, kind in zip(data.columns, kinds):
        values = data[c].to_numpy()
        if kind == "f":
            text = pc.cast(pa.array(values.astype(np.float64, copy=False), from_pandas=True),
                           pa.string())
            integral = pc.match_substring_regex(text, r"^-?[0-9]+$")
            text = pc.if_else(integral, pc.binary_join_element_wise(text, ".0", ""), text)
        elif kind == "b":
            text = pa.array(np.where(values, "True", "False"))
        else:
            text = pa.array(values)
        columns.append(text)
    table = pa.table(columns, names=[str(c) for c in data.columns])
    with open(path, "wb") as fh:
        fh.write((",".join(map(str, data.columns)) + "\n").encode("utf-8"))
        pacsv.write_csv(table, fh, pacsv.WriteOptions(include_header=False,
                                                      quoting_style="none"))


def _old_write_parquet(data: pd.DataFrame, meta: dict, path: Path, precision: str) -> None:
    arrays, dictionary, encoding = [], [], {}
    n = len(data)
    for c in data.columns:
        values = data[c].to_numpy()
        kind = values.dtype.kind
        if kind == "f" and precision == "float32" and c != "t":
            values = values.astype(np.float32)
        arrays.append(pa.array(values))
        if kind in "iu":
            encoding[c] = "DELTA_BINARY_PACKED"
        elif kind in "fb" and np.unique(values).size <= max(n // 4, 1):
            dictionary.append(c)
        elif kind == "f":
            encoding[c] = "BYTE_STREAM_SPLIT"
    table = pa.table(arrays, names=list(data.columns)).replace_schema_metadata(
        {logs.PARQUET_META_KEY: json.dumps(meta, default=logs._json_default)})
    pq.write_table(table, path, compression="zstd", compression_level=logs._PARQUET_ZSTD_LEVEL,
                   use_dictionary=dictionary or False, column_encoding=encoding or None)


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_parquet_from_arrays_is_the_file_the_dataframe_writer_wrote(run, tmp_path, precision):
    meta, columns = _arrays(run)
    new, side = write_arrays(tmp_path / "new", run.t, columns, meta=meta, format="parquet",
                             precision=precision)
    assert side is None and new.name == "new.parquet"
    log = ExperimentLog.from_arrays(run.t, meta=meta, **columns)
    via_log, _ = log.write(tmp_path / "log.parquet", precision=precision)
    stored = json.loads(pq.read_schema(new).metadata[logs.PARQUET_META_KEY.encode()])
    assert stored["created"] == CREATED and stored["precision"] == precision
    _old_write_parquet(log.data, stored, tmp_path / "old.parquet", precision)
    assert new.read_bytes() == (tmp_path / "old.parquet").read_bytes()
    assert new.read_bytes() == via_log.read_bytes()
    back = ExperimentLog.read(new)
    assert list(back.data.columns) == list(log.data.columns)
    assert {"payload_pos_1", "Khat_1", "saturated", "counts_1"} <= set(back.data.columns)


def test_csv_from_arrays_is_the_file_the_dataframe_writer_wrote(run, tmp_path):
    meta, columns = _arrays(run)
    csv_path, json_path = write_arrays(tmp_path / "new.csv", run.t, columns, meta=meta)
    log = ExperimentLog.from_arrays(run.t, meta=meta, **columns)
    _old_write_csv(log.data, tmp_path / "old.csv")
    assert csv_path.read_bytes() == (tmp_path / "old.csv").read_bytes()
    via_csv, via_json = log.write(tmp_path / "log.csv")
    assert csv_path.read_bytes() == via_csv.read_bytes()
    assert json_path.read_bytes() == via_json.read_bytes()
    back = ExperimentLog.read(csv_path)
    for c in log.data.columns:   # and it reads back: floats bit for bit (int32 as int64)
        a, b = back.data[c].to_numpy(), log.data[c].to_numpy()
        assert a.tobytes() == b.tobytes() if b.dtype.kind == "f" else np.array_equal(a, b), c


def test_csv_cells_of_awkward_floats_are_the_old_writers(tmp_path):
    # whole numbers Arrow prints as digits ("3" -> "3.0"), in exponent form ("1e+16": left
    # as is), signed zeros, infinities and NaN (blank) in an extra column
    odd = np.array([0.0, 3.0, -0.0, -42.0, 123456.0, 1e14, 1e15, 1e16, 2.0**53, 1e21, 1.5,
                    np.nan, np.inf, -np.inf, 5e-324, 1e-7, 1e-5, 0.1 + 0.2])
    t = np.arange(odd.size) * 1e-3
    for extra in (odd, odd[::-1].copy(), np.full(odd.size, 0.25), np.zeros(odd.size)):
        path, _ = write_arrays(tmp_path / "new.csv", t, {"odd": extra, "p_cmd_1": t * 0 + 1})
        log = ExperimentLog.from_arrays(t, odd=extra, p_cmd_1=t * 0 + 1)
        _old_write_csv(log.data, tmp_path / "old.csv")
        assert path.read_bytes() == (tmp_path / "old.csv").read_bytes()
        if extra is odd:
            cells = [line.split(",")[2] for line in path.read_text().splitlines()[1:]]
            assert cells[:5] == ["0.0", "3.0", "-0.0", "-42.0", "123456.0"]
            assert cells[7] == "1e+16" and cells[11:14] == ["", "inf", "-inf"]


@pytest.mark.parametrize("fmt,precision", [("csv", "float64"), ("parquet", "float64"),
                                            ("parquet", "float32")])
def test_save_writes_the_log_to_log_would(run, tmp_path, fmt, precision):
    out = run.save(tmp_path, log_format=fmt, log_precision=precision)
    ref_path, _ = run.to_log().write(tmp_path / "ref" / run.label, fmt, precision=precision)
    back, ref = ExperimentLog.read(out["log"]), ExperimentLog.read(ref_path)
    pd.testing.assert_frame_equal(back.data, ref.data, check_exact=True)
    assert {k: v for k, v in back.meta.items() if k != "created"} == \
        {k: v for k, v in ref.meta.items() if k != "created"}


@pytest.mark.parametrize("fmt,precision", [("csv", "float64"), ("parquet", "float32")])
def test_multisection_save_writes_the_log_to_log_would(tmp_path, fmt, precision):
    from softarm.experiments.multisection_study import MSScenario, run_scenario
    from softarm.twin.multisection_sim import MultiSectionRig

    rig = MultiSectionRig.preset("two-section")
    res = run_scenario(MSScenario("ap", "circle", 1.0, 0.0), rig, rig.arm, 0.4, seed=2)
    log = res.save(tmp_path, log_format=fmt, log_precision=precision)["log"]
    ref_path, _ = res.to_log().write(tmp_path / "ref" / res.label, fmt, precision=precision)
    back, ref = ExperimentLog.read(log), ExperimentLog.read(ref_path)
    pd.testing.assert_frame_equal(back.data, ref.data, check_exact=True)
    assert {k: v for k, v in back.meta.items() if k != "created"} == \
        {k: v for k, v in ref.meta.items() if k != "created"}


def test_write_arrays_takes_any_text_column_name_and_refuses_others(tmp_path):
    """A mapping: even a column named like a keyword ("meta", "format") is a column, in the
    fast path and in the pandas fallback (text cells); a name that is not text is refused."""
    t = np.arange(3) * 1e-3
    for name, values in (("meta", np.array([1.0, 2.0, 3.0])), ("format", np.array(["a", "b", "c"]))):
        path, _ = write_arrays(tmp_path / f"log-{name}.parquet", t, {name: values})
        back = ExperimentLog.read(path)
        assert back.data[name].tolist() == values.tolist()
    with pytest.raises(LogFormatError, match="column names must be text"):
        write_arrays(tmp_path / "bad", t, {5: np.zeros(3)})
    with pytest.raises(LogFormatError, match="column names must be text"):
        logs._validated_columns(t, {("a",): np.zeros(3)})


def test_text_columns_and_quoted_names_go_through_pandas_as_before(tmp_path):
    t = np.arange(4) * 1e-3
    for name, extra in (("note", np.array(["a", "b,c", 'd"e', ""], dtype=object)),
                        ("numpy_text", np.array(["a", "b,c", 'd"e', ""])),
                        ("a,b", np.array([1.5, np.nan, 2.0, 3.0])),
                        ("when", np.arange(4).astype("datetime64[ms]"))):
        meta = {"created": CREATED}
        new, new_json = write_arrays(tmp_path / f"new-{name}", t, {name: extra}, meta=meta)
        ref, ref_json = ExperimentLog.from_arrays(t, meta=meta, **{name: extra}).write(
            tmp_path / f"ref-{name}")
        assert new.read_bytes() == ref.read_bytes(), name
        assert new_json.read_bytes() == ref_json.read_bytes(), name
        a, _ = write_arrays(tmp_path / f"n-{name}.parquet", t, {name: extra}, meta=meta)
        b, _ = ExperimentLog.from_arrays(t, meta=meta, **{name: extra}).write(
            tmp_path / f"r-{name}.parquet")
        assert a.read_bytes() == b.read_bytes(), name


@pytest.mark.parametrize("bad", [
    dict(t=[0.0, 0.0], columns={}),
    dict(t=[[0.0]], columns={}),
    dict(t=[0.0, 1.0], columns={"q": np.zeros((2, 2))}),
    dict(t=[0.0, 1.0], columns={"q": np.zeros((2, 3)), "q_1": np.zeros(2)}),
    dict(t=[0.0, 1.0], columns={"q_1": [0.0, np.inf]}),
    dict(t=[0.0, 1.0], columns={"counts": np.full((2, 3), 0.5)}),
    dict(t=[0.0, 1.0], columns={"cam": [[0.0, np.nan, 0.0], [0.0, 0.0, 0.0]]}),
    dict(t=[0.0, 1.0], columns={"extra": np.zeros(3)}),
    dict(t=[0.0, 1.0], columns={}, meta={"source": "dreamt"}),
    dict(t=[0.0, 1.0], columns={}, meta={"extra": []}),
    dict(t=[0.0, 1.0], columns={}, format="xlsx"),
    dict(t=[0.0, 1.0], columns={}, precision="float32"),
])
def test_write_arrays_refuses_what_from_arrays_and_write_refuse(tmp_path, bad):
    kw = {k: bad[k] for k in ("format", "precision") if k in bad}
    with pytest.raises((LogFormatError, ValueError)) as ref:
        ExperimentLog.from_arrays(bad["t"], meta=bad.get("meta"), **bad["columns"]).write(
            tmp_path / "ref", kw.get("format"), precision=kw.get("precision", "float64"))
    with pytest.raises(type(ref.value)) as new:
        write_arrays(tmp_path / "new", bad["t"], bad["columns"], meta=bad.get("meta"), **kw)
    assert str(new.value).replace("new", "ref") == str(ref.value)
    assert not list(tmp_path.iterdir())


# ---- the study table

class _Fake:
    def __init__(self, label, message="completed", saturated=0, omega=1.0, mode="none"):
        self.label, self.message = label, message
        self.meta = {"path": {"omega": omega}, "payload": {"mass": 0.2, "mode": mode}}
        self.stable = "unstable" not in message
        self._sat = saturated

    def metrics(self):
        m = {"mean_task_mm": 1 / 3, "std_task_mm": 0.1 + 0.2, "rms_task_mm": 1e16,
             "max_task_mm": 2.0, "mean_actuator_mm": 5e-324, "mean_task_true_mm": math.nan}
        return m | {"stable": self.stable, "saturated_ticks": self._sat}


@pytest.mark.parametrize("sats", [(0, 3, 7), (0, None, 2), (None, None, None)])
def test_table_csv_reads_back_as_study_table(sats):
    """table.csv (written without pandas) is what pandas reads back as `study_table`: every
    cell, bit for bit for the floats (shortest round-trip text), blank for a missing value;
    and table.md marks a count the run did not log."""
    import io

    runs = [_Fake("AP-F-1", saturated=sats[0]),
            _Fake("PDFL-L5-3", "unstable: diverged, at t = 1 s", sats[1], mode="loose"),
            _Fake("AP-X-9", 'a "quoted"\nstatus, with a comma', sats[2], omega=3.0,
                  mode="rigid")]
    rows = study_rows(runs)
    text = _csv_text(rows, _TABLE_COLUMNS)
    back = pd.read_csv(io.StringIO(text), keep_default_na=False, na_values=[""])
    want = pd.read_csv(io.StringIO(study_table(runs).to_csv(index=False)),
                       keep_default_na=False, na_values=[""])
    pd.testing.assert_frame_equal(back, want, check_exact=True, check_dtype=False)
    assert back["status"].tolist() == [r.message for r in runs]
    assert back["rms_task_mm"].tolist() == [1e16] * 3 and back["mean_actuator_mm"][0] == 5e-324
    assert ("n/a (not logged)" in _markdown(rows)) == (None in sats)


def test_csv_cells():
    assert [_csv_cell(v) for v in (None, math.nan, np.float64(math.nan), 0.1 + 0.2, -0.0,
                                   1e16, np.float32(0.5), math.inf, True, np.bool_(False), 3,
                                   np.int64(-4), "x, y", "")] == \
        ["", "", "", "0.30000000000000004", "-0.0", "1e+16", "0.5", "inf", "True", "False",
         "3", "-4", "x, y", ""]
    assert _csv_text([], ["a", "b"]) == "a,b\n"
