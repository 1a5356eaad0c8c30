"""Rig protocol: encoding, the documented test vectors, validation, and robustness of both
receive paths against malformed, duplicated, reordered and flooded packets over real loopback
UDP (127.0.0.1). No timing assertions: the machine is shared and noisy."""

from __future__ import annotations

import math
import random
import re
import socket
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from softarm.rig import protocol as P
from softarm.rig.base import RigStopped, Status
from softarm.rig.server import LoopbackPlant, RigServer
from softarm.rig.udp import UdpRig, parse_url

DOC = Path(__file__).resolve().parents[1] / "docs" / "rig-protocol.md"

#: the field values of the examples in docs/rig-protocol.md §11
SESSION = 0x9ABCDEF0
#: the example shared secret of the authenticated vector (ASCII, 24 bytes)
EXAMPLE_KEY = b"softarm-example-secret!!"
EXAMPLES = {
    "HELLO": lambda: P.encode_hello(0, 1_000_000_000, rate_hz=1000, watchdog_us=50_000, nonce=0x12345678),
    "ACK": lambda: P.encode_ack(0, 2_500_000, 1000, 50_000, 0x12345678, 5000.0, 500000.0, 5000.0,
                                session=SESSION),
    "COMMAND": lambda: P.encode_command(42, 1_000_250_000, (20000.0, 35000.5, 12500.0), ack_seq=43,
                                        echo_rig_t_ns=44_000_000, flags=P.CommandFlag.ARM,
                                        session=SESSION),
    "STATE": lambda: P.encode_state(44, 45_000_000, (1234, -56, 789012), (20010.25, 34990.0, 12480.5),
                                    (20000.0, 35000.5, 12500.0), status=P.Status.ARMED | P.Status.CLAMPED,
                                    cmd_seq=42, cmd_host_t_ns=1_000_250_000, cmd_latency_ns=950_000,
                                    rig_overruns=3),
    "STOP": lambda: P.encode_stop(1, 1_005_000_000, P.StopReason.NORMAL, SESSION),
    "PING": lambda: P.encode_ping(7, 1_000_500_000),
    "PONG": lambda: P.encode_pong(3, 45_100_000, 7, 1_000_500_000),
}
#: authenticated examples (the same packets with the HMAC-SHA256 tag of EXAMPLE_KEY)
AUTH_EXAMPLES = {
    "COMMAND_HMAC": lambda: P.encode_command(42, 1_000_250_000, (20000.0, 35000.5, 12500.0), ack_seq=43,
                                             echo_rig_t_ns=44_000_000, flags=P.CommandFlag.ARM,
                                             session=SESSION, key=EXAMPLE_KEY),
}


def doc_vectors() -> dict[str, bytes]:
    text = DOC.read_text(encoding="utf-8")
    out = {}
    for block in re.findall(r"```hex\n(.*?)```", text, flags=re.S):
        lines = block.strip().splitlines()
        m = re.match(r"#\s*(\w+),\s*(\d+) bytes,\s*CRC-32 0x([0-9a-f]{8})", lines[0])
        assert m, f"bad hex block header {lines[0]!r}"
        data = bytes.fromhex("".join(line.split(":", 1)[1] for line in lines[1:]))
        assert len(data) == int(m[2])
        tag = P.AUTH_TAG_SIZE if m[1].endswith("_HMAC") else 0
        end = len(data) - tag
        assert zlib.crc32(data[:end - 4]) == int(m[3], 16)
        out[m[1]] = data
    return out


def recrc(data: bytes) -> bytes:
    """Fix the CRC of a deliberately altered packet (to reach the checks after the CRC)."""
    return data[:-4] + struct.pack("<I", zlib.crc32(data[:-4]))


# --- encoding --------------------------------------------------------------------------------


def test_crc_definition():
    assert zlib.crc32(b"123456789") == 0xCBF43926


def test_doc_test_vectors_match_encoder_and_decode():
    vectors = doc_vectors()
    assert set(EXAMPLES) == {t.name for t in P.MsgType}
    assert set(vectors) == set(EXAMPLES) | set(AUTH_EXAMPLES)
    for name, make in AUTH_EXAMPLES.items():
        assert make() == vectors[name], f"{name}: encoder output differs from docs/rig-protocol.md"
        plain = vectors[name[:-5]]
        assert vectors[name][:-P.AUTH_TAG_SIZE - 4] == plain[:10] + bytes([32, 0]) + plain[12:-4]
        assert P.decode(vectors[name], EXAMPLE_KEY).body == P.decode(plain).body
        assert P.decode(vectors[name], EXAMPLE_KEY).body.session == SESSION
    for name, make in EXAMPLES.items():
        assert make() == vectors[name], f"{name}: encoder output differs from docs/rig-protocol.md"
        pkt = P.decode(vectors[name])
        assert pkt.type.name == name
        assert len(vectors[name]) == P.PACKET_SIZE[pkt.type]
    st = P.decode(vectors["STATE"])
    assert st.seq == 44 and st.t_ns == 45_000_000
    assert st.flags == P.Status.ARMED | P.Status.CLAMPED
    assert st.body.counts == (1234, -56, 789012)
    assert st.body.pressure == (20010.25, 34990.0, 12480.5)
    assert st.body.cmd_latency_ns == 950_000 and st.body.rig_overruns == 3
    cmd = P.decode(vectors["COMMAND"])
    assert cmd.body.setpoints == (20000.0, 35000.5, 12500.0)
    assert (cmd.body.ack_seq, cmd.body.echo_rig_t_ns, cmd.flags) == (43, 44_000_000, P.CommandFlag.ARM)


def test_round_trips_all_types():
    rng = np.random.default_rng(1)
    for _ in range(50):
        seq = int(rng.integers(0, 2**32))
        t = int(rng.integers(0, 2**63))
        sp = tuple(float(np.float32(v)) for v in rng.uniform(5e3, 5e5, 3))
        pkt = P.decode(P.encode_command(seq, t, sp, ack_seq=seq ^ 1, echo_rig_t_ns=t // 2, flags=3,
                                        session=seq ^ 7))
        assert (pkt.type, pkt.seq, pkt.t_ns, pkt.flags) == (P.MsgType.COMMAND, seq, t, 3)
        assert pkt.body == P.Command(sp, seq ^ 1, t // 2, seq ^ 7)
        counts = tuple(int(c) for c in rng.integers(-2**31, 2**31, 3))
        pkt = P.decode(P.encode_state(seq, t, counts, sp, sp[::-1], status=0x1F, cmd_seq=7,
                                      cmd_host_t_ns=t, cmd_latency_ns=123, rig_overruns=9))
        assert pkt.body == P.State(counts, sp, sp[::-1], 7, t, 123, 9) and pkt.flags == 0x1F
    assert P.decode(P.encode_hello(1, 2, 500, 20_000, 99)).body == P.Hello(500, 20_000, 99)
    ack = P.decode(P.encode_ack(1, 2, 500, 20_000, 99, 5e3, 4e5, 6e3, P.AckReason.BUSY, session=5))
    assert ack.flags == P.AckFlag.REJECTED and ack.body.reason == P.AckReason.BUSY
    # a refusal reveals no limits, rate, watchdog or session
    assert ack.body == P.Ack(0, 0, 99, P.AckReason.BUSY, 0.0, 0.0, 0.0, 0)
    assert P.decode(P.encode_stop(5, 6, P.StopReason.SHUTDOWN, 77)).body == P.Stop(P.StopReason.SHUTDOWN, 77)
    assert P.decode(P.encode_ping(5, 6)).body == P.Ping()
    assert P.decode(P.encode_pong(5, 6, 7, 8)).body == P.Pong(7, 8)
    # unknown latency is the documented sentinel
    st = P.decode(P.encode_state(0, 0, (0, 0, 0), (1, 1, 1), (1, 1, 1)))
    assert st.body.cmd_latency_ns == P.NO_LATENCY


def test_encoders_reject_bad_input():
    with pytest.raises(ValueError, match="finite"):
        P.encode_command(0, 0, (1.0, math.nan, 1.0))
    with pytest.raises(ValueError, match="3 elements"):
        P.encode_command(0, 0, (1.0, 2.0))
    with pytest.raises(ValueError, match="uint32"):
        P.encode_command(2**32, 0, (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="uint64"):
        P.encode_ping(0, -1)
    with pytest.raises(ValueError, match="flag"):
        P.encode_command(0, 0, (1.0, 1.0, 1.0), flags=0x80)


# --- validation ------------------------------------------------------------------------------


def bad_packets() -> dict[str, list[bytes]]:
    """At least one datagram of each ProtocolError kind."""
    cmd = EXAMPLES["COMMAND"]()
    state = EXAMPLES["STATE"]()
    wrong_version = bytearray(cmd)
    wrong_version[4] = 1  # version 1 had no session id
    unknown = bytearray(cmd)
    unknown[5] = 99
    bad_len = bytearray(cmd)
    bad_len[8:10] = struct.pack("<H", 20)
    reserved = bytearray(cmd)
    reserved[10] = 1
    flags = bytearray(state)
    flags[6:8] = struct.pack("<H", 0x0100)
    nan_sp = bytearray(cmd)
    nan_sp[24:28] = struct.pack("<f", math.nan)
    flipped = bytearray(cmd)
    flipped[30] ^= 0x10
    # consistent length and CRC, but 20 payload bytes where COMMAND has 32
    short_payload = recrc(cmd[:8] + struct.pack("<H", 20) + cmd[10:44] + cmd[-4:])
    return {
        "truncated": [cmd[:-1], cmd[:27], b"SA", b""],
        "bad_magic": [b"XARM" + cmd[4:], b"\x00" * 10, b"junk" * 20],
        "wrong_version": [recrc(bytes(wrong_version))],
        "bad_checksum": [bytes(flipped), cmd[:-4] + b"\x00\x00\x00\x00"],
        # a tagged packet at an end without the secret (the decode here has no key)
        "bad_auth": [AUTH_EXAMPLES["COMMAND_HMAC"]()],
        "unknown_type": [recrc(bytes(unknown))],
        "malformed": [
            recrc(bytes(bad_len)),  # declares 20 payload bytes and is 4 bytes longer
            short_payload,
            cmd + b"\x00",  # trailing byte
            recrc(bytes(reserved)),
            recrc(bytes(flags)),
            recrc(bytes(nan_sp)),
        ],
    }


@pytest.mark.parametrize("kind", P.ERROR_KINDS)
def test_each_error_kind(kind):
    for data in bad_packets()[kind]:
        with pytest.raises(P.ProtocolError) as ei:
            P.decode(data)
        assert ei.value.kind == kind, (data.hex(), str(ei.value))


def test_every_single_bit_flip_is_rejected():
    for make in EXAMPLES.values():
        data = make()
        for i in range(len(data) * 8):
            b = bytearray(data)
            b[i // 8] ^= 1 << (i % 8)
            with pytest.raises(P.ProtocolError):
                P.decode(bytes(b))


def test_random_garbage_never_crashes_decode():
    rng = random.Random(5)
    for _ in range(3000):
        n = rng.randrange(0, 120)
        data = bytes(rng.getrandbits(8) for _ in range(n))
        if rng.random() < 0.5 and n >= 6:  # valid-looking start, so later checks are reached
            data = P.MAGIC + bytes([1, rng.randrange(0, 9)]) + data[6:]
        try:
            P.decode(data)
        except P.ProtocolError as exc:
            assert exc.kind in P.ERROR_KINDS
    with pytest.raises(ValueError):
        P.ProtocolError("no_such_kind", "x")


# --- sequence numbers ------------------------------------------------------------------------


def test_seq_arithmetic_wraps():
    assert P.seq_diff(0, 0xFFFFFFFF) == 1
    assert P.seq_diff(0xFFFFFFFF, 0) == -1
    assert P.seq_diff(5, 3) == 2 and P.seq_diff(3, 5) == -2
    assert P.seq_next(0xFFFFFFFF) == 0


def test_seq_tracker_counts():
    tr = P.SeqTracker()
    seqs = [0xFFFFFFFD, 0xFFFFFFFE, 0xFFFFFFFF, 0, 1, 1, 0, 4, 3, 5]
    kinds = [tr.classify(s) for s in seqs]
    N, D, S = P.SeqTracker.NEW, P.SeqTracker.DUPLICATE, P.SeqTracker.STALE
    assert kinds == [N, N, N, N, N, D, S, N, S, N]
    assert (tr.accepted, tr.lost, tr.duplicated, tr.reordered) == (7, 2, 1, 2)
    tr.reset()
    assert tr.classify(12345) == N  # a new session may start anywhere


# --- rig side over loopback ------------------------------------------------------------------


class RawHost:
    """A hand-driven host socket, to send what UdpRig never would."""

    def __init__(self, server: RigServer):
        self.addr = (server.host, server.port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def recv_until(self, pred, timeout=2.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(2048)
            except socket.timeout:
                break
            pkt = P.decode(data)
            if pred(pkt):
                return pkt
        raise AssertionError("expected packet not received")

    def close(self):
        self.sock.close()


def test_server_counts_and_ignores_bad_packets_and_keeps_serving():
    # the OS's socket buffer and a large budget: this test counts every datagram of a burst
    server = RigServer(LoopbackPlant(), rate_hz=1000, rcvbuf_bytes=None, max_rx_per_tick=1000).start()
    host = RawHost(server)
    stranger = RawHost(server)
    try:
        # COMMAND before any HELLO: valid but from a host without a session (dropped unread)
        stranger.send(P.encode_command(0, 1, (1e4, 1e4, 1e4), flags=P.CommandFlag.ARM))
        # the session's host may send garbage too: every datagram from it is validated
        host.send(P.encode_hello(0, 1, 0, 0, 4242))
        ack = host.recv_until(lambda p: p.type is P.MsgType.ACK)
        bad = bad_packets()
        for kind, datagrams in bad.items():
            for d in datagrams:
                if d:  # an empty datagram is legal UDP but not worth a special case
                    host.send(d)
        rng = random.Random(9)
        for _ in range(200):
            host.send(bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 100))))
        # a COMMAND of another session id from the session's own address
        host.send(P.encode_command(0, 1, (1e4, 1e4, 1e4), flags=P.CommandFlag.ARM,
                                   session=ack.body.session ^ 1))
        time.sleep(0.05)
        st = server.stats()
        for kind, datagrams in bad.items():
            assert st[f"cmd_malformed_{kind}"] >= sum(1 for d in datagrams if d), kind
        assert st["cmd_malformed"] >= 200
        assert st["cmd_unexpected"] == 1 and st["cmd_wrong_session"] == 1
        assert not st["armed"]
        host.send(P.encode_stop(1, 2, P.StopReason.NORMAL, ack.body.session))
        time.sleep(0.02)
        with UdpRig(server.url) as rig:  # the server still works
            assert rig.ping(0.5) is not None
            rig.arm()
            rig.write([2e4, 2e4, 2e4])
            s = rig.read(0.5)
            assert s.status & Status.ARMED
    finally:
        host.close()
        stranger.close()
        server.stop()


def test_server_drops_duplicated_reordered_and_flooded_commands():
    # 10 Hz: a burst of commands sent back to back lands within one tick (period 100 ms)
    server = RigServer(LoopbackPlant(), rate_hz=10, watchdog_s=2.0).start()
    host = RawHost(server)
    try:
        host.send(P.encode_hello(0, 1, 0, 0, 777))
        ack = host.recv_until(lambda p: p.type is P.MsgType.ACK)
        assert ack.body.nonce == 777 and ack.body.reason == P.AckReason.OK and ack.body.session
        assert ack.body.rate_hz == 10 and ack.body.watchdog_us == 2_000_000
        session = ack.body.session

        def cmd(seq, p, flags=P.CommandFlag.ARM | P.CommandFlag.CLEAR):
            return P.encode_command(seq, 1000 + seq, (p, p, p), flags=flags, session=session)

        host.send(cmd(100, 2e4))
        host.recv_until(lambda p: p.type is P.MsgType.STATE and p.body.cmd_seq == 100)
        host.send(cmd(100, 9e4))  # duplicate
        host.send(cmd(99, 9e4))  # reordered (older)
        for k in range(20):  # flood: 20 new commands within one tick, newest wins
            host.send(cmd(101 + k, 1e4 + 1e3 * k))
        st = host.recv_until(lambda p: p.type is P.MsgType.STATE and p.body.cmd_seq == 120)
        assert st.body.p_applied == (29000.0,) * 3
        assert st.flags & P.Status.ARMED
        s = server.stats()
        assert s["cmd_duplicated"] == 1
        assert s["cmd_reordered"] == 1
        assert s["cmd_flooded"] >= 18  # 19 unless the burst straddled a tick
        assert s["cmd_lost"] == 0
        # setpoints outside the safe range are clamped and flagged
        host.send(cmd(121, 9e5, P.CommandFlag.ARM))
        st = host.recv_until(lambda p: p.type is P.MsgType.STATE and p.body.cmd_seq == 121)
        assert st.body.p_applied == (server.p_max,) * 3 and st.flags & P.Status.CLAMPED
        # a second host is refused while the first is active
        other = RawHost(server)
        other.send(P.encode_hello(0, 1, 0, 0, 5))
        ack2 = other.recv_until(lambda p: p.type is P.MsgType.ACK)
        assert ack2.flags & P.AckFlag.REJECTED and ack2.body.reason == P.AckReason.BUSY
        assert (ack2.body.p_min, ack2.body.p_max, ack2.body.session) == (0.0, 0.0, 0)  # no limits
        other.close()
        # a STOP of another session is ignored; the session's STOP ends it: vent, disarm
        host.send(P.encode_stop(1, 2, P.StopReason.NORMAL, session ^ 1))
        time.sleep(0.05)
        assert server.client is not None
        host.send(P.encode_stop(2, 2, P.StopReason.NORMAL, session))
        time.sleep(0.05)
        assert server.client is None and not server.stats()["armed"]
    finally:
        host.close()
        server.stop()


def test_server_rejects_unsupported_parameters():
    server = RigServer(LoopbackPlant(), rate_hz=100, watchdog_s=0.5).start()
    host = RawHost(server)
    try:
        host.send(P.encode_hello(0, 1, 50_000, 0, 1))
        ack = host.recv_until(lambda p: p.type is P.MsgType.ACK)
        assert ack.body.reason == P.AckReason.BAD_RATE
        host.send(P.encode_hello(1, 1, 100, 500, 2))  # 0.5 ms < two periods
        ack = host.recv_until(lambda p: p.type is P.MsgType.ACK and p.body.nonce == 2)
        assert ack.body.reason == P.AckReason.BAD_WATCHDOG
    finally:
        host.close()
        server.stop()


def test_server_argument_checks():
    with pytest.raises(ValueError, match="non-loopback"):
        RigServer(LoopbackPlant(), host="0.0.0.0")
    with pytest.raises(TypeError, match="advance"):
        RigServer(object())
    with pytest.raises(ValueError, match="safe_pressure"):
        RigServer(LoopbackPlant(), safe_pressure=1.0)
    with pytest.raises(ValueError):
        parse_url("tcp://127.0.0.1:1")


# --- host side over loopback -----------------------------------------------------------------


class FakeRig:
    """A scripted rig socket: answers the handshake, then sends whatever the test says."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.url = f"udp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.peer = None
        self.session = 0x5E55

    def handshake(self):
        while True:
            data, addr = self.sock.recvfrom(2048)
            pkt = P.decode(data)
            if pkt.type is P.MsgType.HELLO:
                self.peer = addr
                self.sock.sendto(P.encode_ack(0, 1, 1000, 50_000, pkt.body.nonce, 5e3, 5e5, 5e3,
                                              session=self.session), addr)
                return

    def state(self, seq, counts=(1, 2, 3), status=P.Status.ARMED, t_ns=None):
        t_ns = seq * 1_000_000 if t_ns is None else t_ns
        return P.encode_state(seq, t_ns, counts, (5e3, 5e3, 5e3), (5e3, 5e3, 5e3), status=int(status))

    def send(self, data):
        self.sock.sendto(data, self.peer)

    def close(self):
        self.sock.close()


def test_client_counts_and_ignores_bad_duplicated_reordered_flooded_states():
    import threading

    fake = FakeRig()
    t = threading.Thread(target=fake.handshake)
    t.start()
    rig = UdpRig(fake.url, timeout=2.0, read_timeout=0.0)
    t.join()
    try:
        fake.send(fake.state(10, counts=(10, 10, 10)))
        time.sleep(0.01)
        s = rig.read(0.5)
        assert s.fresh and s.seq == 10 and s.counts.tolist() == [10, 10, 10]
        assert s.counts.dtype == np.int64 and s.pressure.shape == (3,)

        bad = bad_packets()
        for datagrams in bad.values():
            for d in datagrams:
                if d:
                    fake.send(d)
        fake.send(fake.state(10, counts=(99, 99, 99)))  # duplicate
        fake.send(fake.state(9, counts=(99, 99, 99)))  # reordered
        fake.send(P.encode_command(0, 0, (1.0, 1.0, 1.0)))  # valid, but not for a host
        time.sleep(0.02)
        s = rig.read(0.0)
        assert not s.fresh and s.seq == 10 and s.counts.tolist() == [10, 10, 10]
        c = rig.counters()
        for kind, datagrams in bad.items():
            assert c[f"malformed_{kind}"] == sum(1 for d in datagrams if d), kind
        assert (c["duplicated"], c["reordered"], c["unexpected"]) == (1, 1, 1)

        for seq in range(11, 16):  # flood: five before one read
            fake.send(fake.state(seq, counts=(seq,) * 3))
        time.sleep(0.02)
        s = rig.read(0.0)
        assert s.fresh and s.seq == 15 and rig.counters()["flooded"] == 4
        fake.send(fake.state(20))  # 16..19 lost
        time.sleep(0.01)
        assert rig.read(0.5).seq == 20
        c = rig.counters()
        assert c["lost"] == 4 and c["accepted"] == 7  # 10, 11..15, 20

        fake.send(fake.state(20 + 2**31))  # half the sequence space away: out of window, dropped
        time.sleep(0.01)
        assert not rig.read(0.0).fresh
        assert rig.counters()["reordered"] == 1 and rig.counters()["out_of_window"] == 1
        fake.send(fake.state(21))  # the real stream goes on
        time.sleep(0.01)
        assert rig.read(0.5).seq == 21

        fake.send(P.encode_stop(0, 0, P.StopReason.SHUTDOWN, fake.session ^ 1))  # not ours
        time.sleep(0.01)
        rig.read(0.0)
        assert rig.counters()["wrong_session"] == 1
        fake.send(P.encode_stop(0, 0, P.StopReason.SHUTDOWN, fake.session))
        time.sleep(0.01)
        with pytest.raises(RigStopped):
            rig.read(0.1)
    finally:
        rig.close()
        fake.close()


def test_client_seq_wrap_over_a_real_server():
    server = RigServer(LoopbackPlant(), rate_hz=1000, initial_seq=2**32 - 50).start()
    try:
        with UdpRig(server.url, initial_seq=2**32 - 50) as rig:
            rig.arm()
            seqs = []
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                s = rig.read(0.01)
                if s.fresh:
                    seqs.append(s.seq)
                rig.write([1e4, 1e4, 1e4])
            assert any(q < 100 for q in seqs) and any(q > 2**32 - 60 for q in seqs)  # it wrapped
            c = rig.counters()
            assert c["reordered"] == 0 and c["duplicated"] == 0
        st = server.stats()
        assert st["cmd_reordered"] == 0 and st["cmd_duplicated"] == 0
    finally:
        server.stop()


def test_connect_timeout_is_clear():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))  # a port nobody answers on
    port = sock.getsockname()[1]
    try:
        from softarm.rig.base import RigTimeout

        with pytest.raises(RigTimeout, match="no ACK"):
            UdpRig(f"udp://127.0.0.1:{port}", timeout=0.2)
    finally:
        sock.close()
