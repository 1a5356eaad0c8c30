"""Issue 10 "done when": a bounded, seeded fuzz of the three inputs softarm parses from outside.

Valid rig TOML files, experiment logs (CSV + JSON sidecar) and rig datagrams are mutated at
random (seeded, a fixed number of cases each); every case must end in a clean error
(`ValueError` for rig files, `LogFormatError` for logs, `ProtocolError` for datagrams) or in a
correct result, never in another exception. The case counts are module constants (quoted in
the issue's closing note): N_TOML + N_LOG + N_DATAGRAM = 650 cases (the TOML cases also
read as arm files), a few seconds.
"""

import json
import math
import random
import warnings
from importlib import resources

import numpy as np
import pytest

from softarm.io.logs import ExperimentLog, LogFormatError
from softarm.model.parameters import Arm
from softarm.twin.plant import RigModel, load_rig
from softarm.rig import protocol as pr

N_TOML, N_LOG, N_DATAGRAM = 200, 150, 300

_TOKENS = ["inf", "-inf", "nan", "0", "-1", "1e300", "-1e300", "1e-320", "0.5", "600.5", '"5"',
           '""', "true", "[]", "[1, 2]", "[1, 2, 3, 4]", "[[1]]", "{a = 1}", "1979-05-27",
           "99999999999999999999", "-0.0", "5", "[nan, 1, 1]", '"x\\u0000y"', "0x10", "1_000",
           '"a\\"b"', "'c:\\dir'", '"é"']


def _mutate_toml(text: str, rng: random.Random) -> bytes:
    lines = text.splitlines()
    op = rng.randrange(7)
    i = rng.randrange(len(lines))
    if op <= 2 and "=" in lines[i]:  # a value replaced (most cases: the typed checks)
        key = lines[i].split("=")[0]
        lines[i] = f"{key}= {rng.choice(_TOKENS)}"
    elif op == 3:
        del lines[i]
    elif op == 4:
        lines.insert(i, lines[rng.randrange(len(lines))])  # duplicate key or table
    elif op == 5:
        lines.insert(i, rng.choice(["[bogus]", "x = 1", "[regulator.sub]", "name = 5",
                                    "stiffness = " + "[" * rng.randrange(3, 40)
                                    + "]" * rng.randrange(3, 40)]))
    raw = bytearray("\n".join(lines).encode())
    if op == 6 or rng.random() < 0.15:  # a few raw byte flips (also non-UTF-8 bytes)
        for _ in range(rng.randrange(1, 4)):
            raw[rng.randrange(len(raw))] = rng.randrange(256)
    return bytes(raw)


def _check_rig(rig: RigModel) -> None:
    # a correct result: every packed vector finite, and it writes a file that reads back
    for v in (rig.arm.vector, rig.regulator.vector, rig.actuator.vector, rig.encoder.vector,
              rig.limits_vector):
        assert np.all(np.isfinite(v))
    assert isinstance(rig.name, str)


def test_fuzz_rig_toml(tmp_path):
    rng = random.Random(20261215)
    base = resources.files("softarm.presets").joinpath("paper-rig.toml").read_text()
    outcomes = {"ok": 0, "error": 0}
    for case in range(N_TOML):
        f = tmp_path / f"case{case}.toml"
        f.write_bytes(_mutate_toml(base, rng))
        try:  # the same file as a --model arm file: a clean error or an arm
            assert isinstance(Arm.from_toml(f, base=Arm()), Arm)
        except ValueError as exc:
            assert str(f) in str(exc) and len(str(exc)) < 2000, str(exc)[:300]
        try:
            rig = load_rig(f)
        except ValueError as exc:
            msg = str(exc)
            assert str(f) in msg and len(msg) < 2000, (case, msg[:300])
            outcomes["error"] += 1
            continue
        _check_rig(rig)
        back = RigModel.from_toml(_write(tmp_path / f"back{case}.toml", rig.to_toml()))
        assert back == rig, case
        outcomes["ok"] += 1
    assert outcomes["ok"] > 10 and outcomes["error"] > 50, outcomes


def _write(path, text):
    path.write_text(text)
    return path


def _valid_log(tmp_path):
    rng = np.random.default_rng(3)
    n = 40
    log = ExperimentLog.from_arrays(
        np.arange(n) / 1000.0, p_cmd=rng.uniform(5e3, 1e5, (n, 3)),
        p_meas=rng.uniform(5e3, 1e5, (n, 3)), q=rng.uniform(0, 0.05, (n, 3)),
        counts=rng.integers(-500, 500, (n, 3)),
        meta={"source": "simulated", "seed": 0, "rig": "paper-rig"})
    csv_path, json_path = log.write(tmp_path / "valid")
    return log, csv_path.read_text(), json.loads(json_path.read_text())


_CELLS = ["", "nan", "inf", "-inf", "1e999", "0x10", "0_0307", "abc", "1,5", "+", "--1",
          "9" * 400, "1e-400", "true", " 1", "1 ", "\"1\"", "NaN", "9223372036854775808", "-0"]
_JSON_VALUES = [None, True, 0, -1, 1e308, "x", "", [], {}, [1, 2], {"a": {"b": {"c": 1}}},
                "mm", "Pa", float("nan"), 2**70, [[[[[[[[[[1]]]]]]]]]]]


def _mutate_log(csv_text: str, meta: dict, rng: random.Random):
    lines = csv_text.splitlines()
    meta = json.loads(json.dumps(meta))
    op = rng.randrange(8)
    if op == 0:  # one cell
        r = rng.randrange(len(lines))
        cells = lines[r].split(",")
        cells[rng.randrange(len(cells))] = rng.choice(_CELLS)
        lines[r] = ",".join(cells)
    elif op == 1:  # a row dropped, duplicated or swapped
        r = rng.randrange(1, len(lines))
        choice = rng.randrange(3)
        if choice == 0:
            del lines[r]
        elif choice == 1:
            lines.insert(r, lines[r])
        else:
            s = rng.randrange(1, len(lines))
            lines[r], lines[s] = lines[s], lines[r]
    elif op == 2:  # the header
        cells = lines[0].split(",")
        cells[rng.randrange(len(cells))] = rng.choice(["t", "q_1", "", "x y", "q_9", "t"])
        lines[0] = ",".join(cells)
    elif op == 3:  # truncated file
        text = "\n".join(lines)
        return text[:rng.randrange(len(text))].encode(), json.dumps(meta).encode()
    elif op in (4, 5):  # a sidecar value
        keys = list(meta)
        k = rng.choice(keys + ["units", "sample_rate_hz", "counts_to_m", "complete"])
        meta[k] = rng.choice(_JSON_VALUES + [{"q_1": rng.choice(["mm", "m", "kPa", 5, None])}])
    elif op == 6:  # a sidecar key removed, or the sidecar garbled
        if rng.random() < 0.5 and meta:
            del meta[rng.choice(list(meta))]
        else:
            raw = bytearray(json.dumps(meta).encode())
            raw[rng.randrange(len(raw))] = rng.randrange(256)
            return "\n".join(lines).encode() + b"\n", bytes(raw)
    raw = bytearray(("\n".join(lines) + "\n").encode())
    if op == 7:
        for _ in range(rng.randrange(1, 4)):
            raw[rng.randrange(len(raw))] = rng.randrange(256)
    return bytes(raw), json.dumps(meta).encode()


def test_fuzz_experiment_logs(tmp_path):
    rng = random.Random(7)
    log, csv_text, meta = _valid_log(tmp_path)
    outcomes = {"ok": 0, "error": 0}
    for case in range(N_LOG):
        csv_raw, json_raw = _mutate_log(csv_text, meta, rng)
        stem = tmp_path / f"case{case}"
        stem.with_suffix(".csv").write_bytes(csv_raw)
        stem.with_suffix(".json").write_bytes(json_raw)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # (guessed-unit notes are warnings, not errors)
            try:
                back = ExperimentLog.read(stem.with_suffix(".csv"))
            except LogFormatError as exc:
                assert "case" in str(exc) or len(str(exc)) < 2000, str(exc)[:300]
                outcomes["error"] += 1
                continue
        # a correct result: strictly increasing finite time, the sidecar a dict
        t = back.data["t"].to_numpy(dtype=float)
        assert np.all(np.isfinite(t)) and np.all(np.diff(t) > 0), case
        assert isinstance(back.meta, dict)
        outcomes["ok"] += 1
    assert outcomes["ok"] > 5 and outcomes["error"] > 30, outcomes


def _valid_datagrams(key):
    return [
        pr.encode_hello(1, 10, 1000, 50000, 7, key=key),
        pr.encode_command(5, 123, (1e5, 2e5, 3e5), ack_seq=4, session=9, key=key),
        pr.encode_state(6, 456, (1, -2, 3), (1e5, 1e5, 1e5), (1e5, 1e5, 1e5), key=key),
        pr.encode_stop(7, 789, key=key),
        pr.encode_ping(8, 1000, key=key),
        pr.encode_pong(9, 1001, 8, 1000, key=key),
    ]


@pytest.mark.parametrize("key", [None, b"k" * 16])
def test_fuzz_datagrams(key):
    import zlib

    rng = random.Random(11 if key is None else 12)
    valid = _valid_datagrams(key)
    alen = pr.AUTH_TAG_SIZE if key is not None else 0
    kinds = {}
    for case in range(N_DATAGRAM // 2):
        src = bytearray(rng.choice(valid))
        op = rng.randrange(5)
        if op == 0:
            buf = src[:rng.randrange(len(src))]
        elif op == 1:
            buf = src + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        else:
            buf = bytearray(src)
            for _ in range(rng.randrange(1, 4)):
                # mostly in the header and payload, where the per-type checks look
                buf[rng.randrange(len(buf) - pr.CRC_SIZE - alen)] = rng.randrange(256)
            if op >= 3:  # re-sealed: the CRC (and tag) match the altered bytes
                end = len(buf) - pr.CRC_SIZE - alen
                pr.CRC.pack_into(buf, end, zlib.crc32(buf[:end]))
                if key is not None:
                    import hmac
                    buf[end + pr.CRC_SIZE:] = hmac.digest(key, bytes(buf[:end + pr.CRC_SIZE]),
                                                          "sha256")
        try:
            pkt = pr.decode(bytes(buf), key=key)
        except pr.ProtocolError as exc:
            assert exc.kind in pr.ERROR_KINDS
            kinds[exc.kind] = kinds.get(exc.kind, 0) + 1
            continue
        # a correct result: a packet whose floats are finite
        kinds["ok"] = kinds.get("ok", 0) + 1
        assert isinstance(pkt, pr.Packet)
        for v in pkt.body if isinstance(pkt.body, tuple) else ():
            for x in (v if isinstance(v, tuple) else (v,)):
                if isinstance(x, float):
                    assert math.isfinite(x)
    # the fuzz reached the per-type checks, not only the checksum
    assert kinds.get("bad_checksum", 0) > 5 and kinds.get("malformed", 0) + kinds.get(
        "unknown_type", 0) + kinds.get("wrong_version", 0) + kinds.get("ok", 0) > 10, kinds
