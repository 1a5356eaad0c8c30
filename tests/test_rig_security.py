"""Rig session security and flood resistance over real loopback sockets (bounded traffic).

Assertions are on behaviour and counters, never on timing figures (those are in
``softarm bench --only rig``)."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from click.testing import CliRunner

from softarm.rig import protocol as P
from softarm.rig.base import RigError, RigTimeout, Status
from softarm.rig.flood import vent_latency_trial
from softarm.rig.server import LoopbackPlant, RigServer, read_secret
from softarm.rig.udp import UdpRig

KEY = b"0123456789abcdef-test-key"


def applied_after(rig, value, tries=50):
    """Write ``value`` until a STATE shows it applied; return that STATE (or the last one)."""
    s = None
    for _ in range(tries):
        rig.write([value] * 3)
        s = rig.read(0.02)
        if s.fresh and np.all(s.p_applied == value):
            return s
    return s


def test_hmac_session_end_to_end_and_mismatches_are_dropped():
    server = RigServer(LoopbackPlant(), rate_hz=500, secret=KEY).start()
    try:
        with UdpRig(server.url, secret=KEY) as rig:
            rig.arm()
            s = applied_after(rig, 3e4)
            assert s.status & Status.ARMED and np.all(s.p_applied == 3e4)
            assert rig.ping(0.5) is not None
        # no secret, or another one: the HELLO is dropped, so there is no answer at all
        with pytest.raises(RigTimeout):
            UdpRig(server.url, timeout=0.2)
        with pytest.raises(RigTimeout):
            UdpRig(server.url, timeout=0.2, secret=b"another-secret-of-16+")
        st = server.stats()
        assert st["cmd_malformed_bad_auth"] >= 2 and st["authenticated"]
    finally:
        server.stop()


def test_non_loopback_bind_requires_a_secret():
    with pytest.raises(ValueError, match="shared secret"):
        RigServer(LoopbackPlant(), host="0.0.0.0", allow_remote=True)
    from softarm.cli.rig import rig

    r = CliRunner().invoke(rig, ["serve", "--sim", "--host", "0.0.0.0", "--port", "0"])
    assert r.exit_code == 2 and "--host" in r.output and "secret" in r.output, r.output


def test_secret_sources(tmp_path, monkeypatch):
    f = tmp_path / "secret"
    f.write_bytes(KEY + b"\n")
    assert read_secret(str(f)) == KEY
    monkeypatch.setenv("SOFTARM_RIG_SECRET", KEY.decode())
    assert read_secret(None) == KEY
    f.write_bytes(b"short\n")
    with pytest.raises(ValueError, match="16 bytes"):
        read_secret(str(f))
    from softarm.cli.rig import run

    r = CliRunner().invoke(run, ["--rig", "udp://127.0.0.1:9", "--secret-file", str(tmp_path / "nope")])
    assert r.exit_code == 2 and "--secret-file" in r.output, r.output


def test_takeover_only_after_the_silence_timeout_and_it_is_reported():
    events = []
    server = RigServer(LoopbackPlant(), rate_hz=500, watchdog_s=0.05, takeover_s=0.3,
                       on_event=events.append).start()
    try:
        first = UdpRig(server.url)
        first.arm()
        applied_after(first, 2e4)
        # the first host is alive: a second one is refused
        with pytest.raises(RigError, match="busy"):
            UdpRig(server.url, timeout=0.3)
        time.sleep(0.45)  # first host silent for longer than the takeover timeout
        with UdpRig(server.url) as second:
            second.arm()
            assert applied_after(second, 4e4).status & Status.ARMED
            # the first host's commands carry the old session id: ignored, not applied
            first.write([9e4] * 3)
            time.sleep(0.02)
            s = second.read(0.05)
            assert np.all(s.p_applied != 9e4)
        assert server.stats()["takeovers"] == 1
        assert server.stats()["cmd_unexpected"] >= 1  # the old host's address is now foreign
        assert any("taken over" in e and "of silence" in e for e in events), events
        first.close()
    finally:
        server.stop()


def test_a_huge_sequence_jump_from_the_session_cannot_lock_it_out():
    server = RigServer(LoopbackPlant(), rate_hz=500, watchdog_s=0.2).start()
    try:
        with UdpRig(server.url) as rig:
            rig.arm()
            applied_after(rig, 2e4)
            normal = rig._cmd_seq
            rig._cmd_seq = (normal + 2**30) & 0xFFFFFFFF  # one wild command (5e5 Pa) ...
            rig.write([5e5] * 3)
            rig._cmd_seq = normal  # ... then the real stream goes on
            s = applied_after(rig, 3e4)
            assert np.all(s.p_applied == 3e4) and s.status & Status.ARMED
            assert not s.status & Status.WATCHDOG_TRIPPED
        st = server.stats()
        assert st["cmd_out_of_window"] == 1 and st["cmd_resyncs"] == 0
    finally:
        server.stop()


def test_tracker_window_and_resync():
    tr = P.SeqTracker(window=8)
    N, S, O = P.SeqTracker.NEW, P.SeqTracker.STALE, P.SeqTracker.OUT_OF_WINDOW
    assert [tr.classify(x) for x in (100, 101, 5000, 102, 95, 50)] == [N, N, O, N, S, O]
    # a sender that really renumbered is followed after two consecutive packets
    assert [tr.classify(x) for x in (9000, 9001, 9002)] == [O, N, N]
    assert (tr.out_of_window, tr.resyncs) == (3, 1)


def ipv6_loopback_available() -> bool:
    if not socket.has_ipv6:
        return False
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not ipv6_loopback_available(), reason="no IPv6 loopback on this machine")
def test_ipv6_loopback_works():
    server = RigServer(LoopbackPlant(), host="::1", rate_hz=500).start()
    try:
        assert server.url.startswith("udp://[::1]:")
        with UdpRig(server.url) as rig:
            assert rig.ping(0.5) is not None
            rig.arm()
            assert applied_after(rig, 2e4).status & Status.ARMED
    finally:
        server.stop()


def test_flood_from_another_port_is_counted_and_the_rig_still_vents():
    n = 20_000
    r = vent_latency_trial(n, watchdog_s=0.01)
    st = r["server"]
    assert r["sent"] == n
    assert np.isfinite(r["vent_ms"])  # the watchdog vented despite the flood
    assert st["watchdog_trips"] >= 1 and st["cmd_wrong_session"] == 0
    # every flood datagram is accounted for: read and dropped as foreign, or dropped by the
    # kernel at the full queue (a few may still sit in the queue when the server stops)
    dropped = st["kernel_drops"] if st["kernel_drops"] is not None else 0
    assert n - 200 <= st["cmd_unexpected"] + dropped <= n + 10
    assert st["cmd_malformed"] == 0  # nothing of the flood was even decoded
