"""Log reader on hostile input: only LogFormatError naming the file, never another exception
or a silent reinterpretation; and the streamed (incomplete) log of an interrupted run."""

import json
import math

import numpy as np
import pytest

from softarm.io.logs import ExperimentLog, LogFormatError, LogStream


def good_log(tmp_path, n=50, name="run"):
    t = np.arange(n) / 1000.0
    log = ExperimentLog.from_arrays(t, p_cmd=np.full((n, 3), 2e4), q=np.full((n, 3), 0.0307),
                                    counts=np.full((n, 3), 1200, dtype=np.int64))
    return log.write(tmp_path / name)


def edit_sidecar(json_path, **changes):
    meta = json.loads(json_path.read_text())
    meta.update(changes)
    json_path.write_text(json.dumps(meta))


def expect_error(path, *words, **kw):
    with pytest.raises(LogFormatError) as ei:
        ExperimentLog.read(path, **kw)
    msg = str(ei.value)
    assert path.name in msg or path.with_suffix(".json").name in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


def test_non_utf8_csv_and_sidecar_are_format_errors(tmp_path):
    csv, side = good_log(tmp_path)
    raw = csv.read_bytes().split(b"\n")
    raw[3] = raw[3].replace(b"0.0307", b"0.03\xff7")
    csv.write_bytes(b"\n".join(raw))
    expect_error(csv, "UTF-8", "line 4")
    csv2, side2 = good_log(tmp_path, name="b")
    side2.write_bytes(side2.read_bytes().replace(b'"rig"', b'"r\xe9g"'))
    expect_error(csv2, "UTF-8")


@pytest.mark.parametrize("key, value, word", [
    ("sample_rate_hz", "fast", "sample_rate_hz"),
    ("sample_rate_hz", 0, "sample_rate_hz"),
    ("sample_rate_hz", math.nan, "sample_rate_hz"),
    ("sample_rate_hz", True, "sample_rate_hz"),
    ("units", {"q_1": 5}, "units"),
    ("units", {"q_1": ["m"]}, "units"),
    ("source", ["recorded"], "source"),
    ("rig", {"a": 1}, "rig"),
    ("extra", [1, 2], "extra"),
    ("created", 12, "created"),
])
def test_bad_sidecar_types_are_format_errors(tmp_path, key, value, word):
    csv, side = good_log(tmp_path)
    edit_sidecar(side, **{key: value})
    expect_error(csv, word)


def test_deeply_nested_sidecar_is_refused(tmp_path):
    csv, side = good_log(tmp_path)
    meta = json.loads(side.read_text())
    side.write_text(json.dumps(meta)[:-1] + ', "deep": ' + "[" * 100_000 + "]" * 100_000 + "}")
    expect_error(csv, "nest")


def test_sidecar_units_pass_the_plausibility_check(tmp_path):
    # the values are metres (0.0307 m); a sidecar claiming mm would silently divide by 1000
    csv, side = good_log(tmp_path)
    meta = json.loads(side.read_text())
    meta["units"]["q_1"] = "mm"
    side.write_text(json.dumps(meta))
    expect_error(csv, "q_1", "mm")
    # a plausible non-SI sidecar unit is still honoured
    csv2, side2 = good_log(tmp_path, name="b")
    text = csv2.read_text().splitlines()
    head = text[0].split(",")
    j = head.index("q_1")
    rows = [r.split(",") for r in text[1:]]
    for r in rows:
        r[j] = "30.7"
    csv2.write_text("\n".join([text[0]] + [",".join(r) for r in rows]) + "\n")
    meta = json.loads(side2.read_text())
    meta["units"]["q_1"] = "mm"
    side2.write_text(json.dumps(meta))
    back = ExperimentLog.read(csv2)
    assert back.q[0, 0] == pytest.approx(0.0307)


def replace_cell(csv, column, line, text):
    lines = csv.read_text().splitlines()
    head = lines[0].split(",")
    row = lines[line - 1].split(",")
    row[head.index(column)] = text
    lines[line - 1] = ",".join(row)
    csv.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("cell", ["0_0307", "٠.٠٣", " 0x10", "1_000"])
def test_python_float_leniency_is_not_accepted(tmp_path, cell):
    csv, _ = good_log(tmp_path)
    replace_cell(csv, "q_1", 5, cell)
    expect_error(csv, "line 5", "not a number")


def test_integer_overflow_in_counts_is_an_error(tmp_path):
    csv, _ = good_log(tmp_path)
    replace_cell(csv, "counts_2", 7, "99999999999999999999999")
    expect_error(csv, "counts_2", "line 7")
    csv2, _ = good_log(tmp_path, name="b")
    replace_cell(csv2, "counts_1", 3, "1e300")
    expect_error(csv2, "counts_1", "line 3")


@pytest.mark.parametrize("rate", [0.0, math.nan, -1000.0, math.inf])
def test_sample_rate_zero_or_nan_refused_by_from_arrays(rate):
    with pytest.raises(LogFormatError, match="sample_rate_hz"):
        ExperimentLog.from_arrays(np.arange(5) / 1e3, meta={"sample_rate_hz": rate})


# --- streamed logs -------------------------------------------------------------------------


def test_stream_writes_a_log_the_reader_round_trips(tmp_path):
    cols = ["t", "q_1", "q_2", "q_3", "counts_1", "counts_2", "counts_3", "stop", "rtt_us"]
    with LogStream(tmp_path / "s", cols, meta={"sample_rate_hz": 1000.0}) as st:
        for i in range(20):
            st.write_row([i * 1e-3, 0.01, 0.1 + 0.2, 1e-5, i, -i, 3, 0, math.nan if i % 2 else 12.5])
        st.close(extra={"stop_reason": "completed"})
    back = ExperimentLog.read(tmp_path / "s.csv")
    assert back.meta["complete"] is True and back.meta["extra"]["stop_reason"] == "completed"
    assert back.q[3, 1] == 0.1 + 0.2 and back.data["counts_2"].tolist() == [-i for i in range(20)]
    assert np.isnan(back.data["rtt_us"][1]) and back.data["rtt_us"][0] == 12.5


def test_truncated_stream_is_reported_incomplete(tmp_path):
    cols = ["t", "q_1", "q_2", "q_3", "tick", "stop"]
    st = LogStream(tmp_path / "k", cols, meta={"sample_rate_hz": 1000.0})
    for i in range(30):
        st.write_row([i * 1e-3, 0.01, 0.02, 0.03, i, 0])
    st.flush()
    st._fh.write("0.03,0.01,0.0")  # a row cut by the kill, and no close()
    st._fh.flush()
    msg = expect_error(tmp_path / "k.csv", "incomplete")
    assert "allow_incomplete" in msg
    back = ExperimentLog.read(tmp_path / "k.csv", allow_incomplete=True)
    assert len(back) == 30 and back.meta["complete"] is False and "incomplete" in back.meta
    # a loop log without any sidecar (tick and stop columns, no stop row) is incomplete too
    (tmp_path / "k.json").unlink()
    expect_error(tmp_path / "k.csv", "incomplete")
