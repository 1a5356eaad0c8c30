"""Host-side :class:`~softarm.rig.base.AbstractRig` over the UDP rig protocol."""

from __future__ import annotations

import math
import random
import select
import socket
import struct
import time
import urllib.parse
from typing import Callable

import numpy as np

from . import protocol as P
from .base import (
    N_ACTUATORS,
    P_MAX_PA,
    P_MIN_PA,
    AbstractRig,
    RigError,
    RigStopped,
    RigTimeout,
    Sample,
    Status,
)

__all__ = ["UdpRig", "parse_url", "bench_round_trip"]

_NS = 1_000_000_000
_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0)
_perf_ns = time.perf_counter_ns
_isfinite = math.isfinite
_T_STATE, _T_PONG, _T_ACK, _T_STOP = P.MsgType.STATE, P.MsgType.PONG, P.MsgType.ACK, P.MsgType.STOP
_ARM = int(P.CommandFlag.ARM)
_F64 = np.dtype(np.float64)
_SO_RCVTIMEO = getattr(socket, "SO_RCVTIMEO", None)
#: SO_RCVTIMEO is set this much [µs] short of a ping deadline (kernel timer granularity)
_RCVTIMEO_MARGIN_US = 5_000


def parse_url(url: str) -> tuple[str, int]:
    """Split ``udp://host:port`` (``udp://[::1]:port`` for IPv6) into (host, port).

    Raises
    ------
    ValueError
        With the expected form, if the URL is not a ``udp://`` URL with a port.
    """
    try:
        u = urllib.parse.urlsplit(url)
        port = u.port
    except ValueError:  # e.g. a port out of range or an unbracketed IPv6 address
        port = None
        u = None
    if u is None or u.scheme != "udp" or not u.hostname or port is None:
        raise ValueError(f"rig URL must look like udp://127.0.0.1:47000 (IPv6: udp://[::1]:47000),"
                         f" got {url!r}")
    return u.hostname, port


class UdpRig(AbstractRig):
    """Connect to a rig server (:class:`~softarm.rig.server.RigServer` or firmware) over UDP.

    The constructor performs the HELLO/ACK handshake (unless ``connect=False``; then call
    :meth:`connect`). The rig applies setpoints only after :meth:`arm`; while armed it needs a
    COMMAND (i.e. :meth:`write`) at least every watchdog period or it vents and latches
    WATCHDOG_TRIPPED.

    Parameters
    ----------
    url : str
        ``udp://host:port`` of the rig.
    rate_hz : float or None
        Requested rig tick rate [Hz] (None: the rig's default). The rate in force is
        :attr:`rate_hz` after connecting.
    watchdog_s : float or None
        Requested rig watchdog [s] (None: the rig's default).
    timeout : float
        [s] for the handshake, :meth:`arm` and the first STATE.
    read_timeout : float
        [s] default wait for a fresh STATE in :meth:`read`.
    p_range : (float, float)
        [Pa] host-side clamp, intersected with the range the rig reports.
    safe_pressure : float or None
        [Pa] pressure for :meth:`safe` (None: the rig's safe pressure).
    late_threshold_s : float or None
        A STATE is counted late when its transit exceeds the fastest transit seen by more than
        this (None: two rig periods). The host time is when the host *read* the datagram, so
        this measures the age of the data when the host got it (network + socket queue).
    connect : bool
        Perform the handshake now.
    initial_seq : int
        First COMMAND sequence number.
    secret : bytes or None
        Shared secret of the rig (>= 16 bytes): every datagram is then authenticated with an
        HMAC-SHA256 tag both ways (see ``docs/rig-protocol.md``).
    """

    def __init__(
        self,
        url: str,
        *,
        rate_hz: float | None = None,
        watchdog_s: float | None = None,
        timeout: float = 1.0,
        read_timeout: float = 0.1,
        p_range: tuple[float, float] = (P_MIN_PA, P_MAX_PA),
        safe_pressure: float | None = None,
        late_threshold_s: float | None = None,
        connect: bool = True,
        initial_seq: int = 0,
        secret: bytes | None = None,
    ):
        self._key = P._check_key(secret)
        for name, v in (("rate_hz", rate_hz), ("watchdog_s", watchdog_s)):
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be None or a positive finite number, got {v!r}")
        self.url = url
        self.host, self.port = parse_url(url)
        self._req_rate = int(round(rate_hz)) if rate_hz else 0
        self._req_wd_us = int(round(watchdog_s * 1e6)) if watchdog_s else 0
        self.timeout = float(timeout)
        self.read_timeout = float(read_timeout)
        self._host_p_range = (float(p_range[0]), float(p_range[1]))
        self._user_safe = safe_pressure
        self._late_thr_user = late_threshold_s
        self.p_min, self.p_max = self._host_p_range
        self.safe_pressure = float(safe_pressure) if safe_pressure is not None else self.p_min
        self.rate_hz = math.nan
        self.watchdog_s = math.nan

        self.link = P.LinkCounters()
        self.state_tracker = P.SeqTracker()
        self._cmd_seq = initial_seq & 0xFFFFFFFF
        self._tx_seq = 0
        self._sock: socket.socket | None = None
        self._rx_buf = bytearray(2048)
        self._rx_mv = memoryview(self._rx_buf)
        tag = P.AUTH_TAG_SIZE if self._key is not None else 0
        self._cmd_buf = bytearray(P.PACKET_SIZE[P.MsgType.COMMAND] + tag)
        self._cmd_mv = memoryview(self._cmd_buf)
        self._ping_buf = bytearray(P.PACKET_SIZE[P.MsgType.PING] + tag)
        self._ping_mv = memoryview(self._ping_buf)
        self._rcvtimeo_us = -1  # SO_RCVTIMEO in force on the socket (-1: unknown)
        self._armed = False
        #: writes with at least one setpoint clamped to [p_min, p_max] (``counters()["clamped"]``)
        self.clamped_writes = 0
        self._connected = False
        self._rig_stop: int | None = None
        self._ack: P.Packet | None = None
        self._session = 0
        self._nonce = 0
        self._pong: dict[int, int] = {}
        self._reset_stream()
        if connect:
            self.connect()

    def _reset_stream(self) -> None:
        self._fresh: tuple | None = None  # (packet, rx_ns) newest unread STATE
        self._latest: P.Packet | None = None  # newest STATE, read or not
        self._last_sample: Sample | None = None
        self._last_cmd_seq_seen: int | None = None
        self._min_transit: int | None = None
        self._fresh_rtt_ns = -1
        self.state_tracker.reset()

    # -- connection ---------------------------------------------------------------------------

    def connect(self) -> None:
        """Open the socket and run the HELLO/ACK handshake.

        Raises
        ------
        RigTimeout
            No ACK within ``timeout`` (is the server running? right port?).
        RigError
            The rig refused the session (busy, unsupported rate or watchdog).
        """
        if self._sock is None:
            try:
                fam, _, _, _, addr = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)[0]
            except socket.gaierror as exc:
                raise RigError(f"cannot resolve the rig address {self.host!r} of {self.url}: {exc}") from None
            self._sock = socket.socket(fam, socket.SOCK_DGRAM)
            # connect() filters datagrams to the rig's address and lets send() skip the lookup
            self._sock.connect(addr)
            # Blocking fd: ping() waits in recv() itself (one syscall instead of select + recv);
            # every other receive and every send passes MSG_DONTWAIT, so nothing else blocks.
            self._blocking_rx = bool(_DONTWAIT) and _SO_RCVTIMEO is not None
            self._sock.setblocking(self._blocking_rx)
            self._rcvtimeo_us = -1
        self._nonce = random.getrandbits(32)
        self._session = 0
        self._ack = None
        self._rig_stop = None
        deadline = time.perf_counter() + self.timeout
        try:
            hello = P.encode_hello(0, 0, self._req_rate, self._req_wd_us, self._nonce)
        except ValueError:
            raise RigError(f"cannot ask the rig for rate {self._req_rate} Hz / watchdog "
                           f"{self._req_wd_us} µs: out of the protocol's range") from None
        del hello
        while self._ack is None:
            self._send(P.encode_hello(self._next_tx(), time.perf_counter_ns(), self._req_rate,
                                      self._req_wd_us, self._nonce, key=self._key))
            self._wait(lambda: self._ack is not None, min(0.05, max(0.0, deadline - time.perf_counter())))
            if self._ack is None and time.perf_counter() >= deadline:
                raise RigTimeout(
                    f"no ACK from rig at {self.url} within {self.timeout:g} s "
                    f"(is `softarm rig serve` running on that port? same shared secret, or none "
                    f"on both ends? protocol version {P.VERSION}?)"
                )
        a: P.Ack = self._ack.body
        if a.reason != P.AckReason.OK:
            why = {P.AckReason.BUSY: "busy with another host",
                   P.AckReason.BAD_RATE: f"rate {self._req_rate} Hz not supported",
                   P.AckReason.BAD_WATCHDOG: f"watchdog {self._req_wd_us} µs not supported"}
            raise RigError(f"rig at {self.url} refused the session: {why.get(a.reason, f'reason {a.reason}')}")
        self._session = a.session
        self.rate_hz = float(a.rate_hz)
        self.watchdog_s = a.watchdog_us * 1e-6
        self.p_min = max(self._host_p_range[0], a.p_min)
        self.p_max = min(self._host_p_range[1], a.p_max)
        self.safe_pressure = float(self._user_safe) if self._user_safe is not None else float(a.p_safe)
        self._late_thr_ns = int(
            (self._late_thr_user if self._late_thr_user is not None else 2.0 / self.rate_hz) * _NS
        )
        self._reset_stream()
        self._connected = True

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def armed(self) -> bool:
        """Whether this host asks the rig to apply setpoints (not the rig's own status)."""
        return self._armed

    def arm(self, timeout: float | None = None) -> None:
        """Ask the rig to apply setpoints (clearing latched faults) and wait until it confirms.

        Sends safe-pressure COMMANDs with ARM|CLEAR until a STATE reports ARMED.

        Raises
        ------
        RigError
            If the rig does not report ARMED within ``timeout`` [s] (default ``self.timeout``).
        """
        self._require_connected()
        timeout = self.timeout if timeout is None else timeout
        deadline = time.perf_counter() + timeout
        safe = np.full(N_ACTUATORS, self.safe_pressure)
        self._armed = True
        while True:
            sent_seq = self._cmd_seq
            self._send_command(safe, P.CommandFlag.ARM | P.CommandFlag.CLEAR)

            def confirmed() -> bool:
                s = self._latest
                return (s is not None and P.seq_diff(s.body.cmd_seq, sent_seq) >= 0
                        and bool(s.flags & Status.ARMED))

            if self._wait(confirmed, 0.01):
                return
            if time.perf_counter() >= deadline:
                self._armed = False
                st = Status(self._latest.flags) if self._latest is not None else "no STATE received"
                raise RigError(f"rig at {self.url} did not confirm ARM within {timeout:g} s (status: {st})")

    def disarm(self, timeout: float = 0.1) -> bool:
        """Vent to the safe pressure and disarm; returns True if the rig confirmed within ``timeout``."""
        self._armed = False
        if self._sock is None:
            return False
        safe = np.full(N_ACTUATORS, self.safe_pressure)
        sent_seq = self._cmd_seq
        for _ in range(3):  # redundancy against loss: the last word must be "vent"
            self._send_command(safe, 0)

        def confirmed() -> bool:
            s = self._latest
            return (s is not None and P.seq_diff(s.body.cmd_seq, sent_seq) >= 0
                    and not s.flags & Status.ARMED)

        return self._wait(confirmed, timeout)

    def close(self) -> None:
        """Disarm, send STOP and close the socket (idempotent)."""
        if self._sock is None:
            return
        try:
            if self._connected:
                if self._armed:
                    self.disarm()
                for _ in range(2):
                    self._send(P.encode_stop(self._next_tx(), time.perf_counter_ns(), P.StopReason.NORMAL,
                                             self._session, key=self._key))
        finally:
            self._sock.close()
            self._sock = None
            self._connected = False

    def _require_connected(self) -> None:
        if not self._connected or self._sock is None:
            raise RigError(f"not connected to {self.url} (call connect())")

    # -- I/O ----------------------------------------------------------------------------------

    def read(self, timeout: float | None = None) -> Sample:
        """Newest STATE as a :class:`Sample`.

        Waits up to ``timeout`` [s] (default ``read_timeout``) for a STATE newer than the one
        returned last; if none comes, returns that one again with ``fresh=False``. STATEs
        superseded before being read are counted as ``flooded``.

        Raises
        ------
        RigStopped
            The rig sent STOP.
        RigTimeout
            No STATE has been received at all.
        """
        self._require_connected()
        self._drain()
        if self._fresh is None:
            t = self.read_timeout if timeout is None else timeout
            if t > 0:
                self._wait(lambda: self._fresh is not None or self._rig_stop is not None, t)
        if self._rig_stop is not None:
            raise RigStopped(f"rig at {self.url} ended the session (STOP reason {self._rig_stop})")
        if self._fresh is not None:
            pkt, rx_ns = self._fresh
            self._fresh = None
            b: P.State = pkt.body
            rtt = self._fresh_rtt_ns
            self._fresh_rtt_ns = -1
            s = Sample(
                t=pkt.t_ns * 1e-9,
                seq=pkt.seq,
                counts=np.array(b.counts, dtype=np.int64),
                pressure=np.array(b.pressure, dtype=float),
                status=Status(pkt.flags),
                p_applied=np.array(b.p_applied, dtype=float),
                cmd_seq=b.cmd_seq,
                fresh=True,
                rx_t=rx_ns * 1e-9,
                cmd_latency=b.cmd_latency_ns * 1e-9 if b.cmd_latency_ns != P.NO_LATENCY else math.nan,
                rtt=rtt * 1e-9 if rtt >= 0 else math.nan,
            )
            self._last_sample = s
            return s
        if self._last_sample is None:
            raise RigTimeout(f"no STATE received from rig at {self.url}")
        return self._last_sample.stale()

    def write(self, setpoints_pa) -> np.ndarray:
        """Send three pressure setpoints.

        Parameters
        ----------
        setpoints_pa : array_like, shape (3,)
            [Pa]; clamped to ``[p_min, p_max]``: the returned values are what was sent, and
            each write that clamped a setpoint is counted (`clamped_writes`, the
            ``"clamped"`` entry of `counters`, which `run_loop` reports per run).

        Returns
        -------
        ndarray, shape (3,)
            The values sent (float32 on the wire).

        Raises
        ------
        ValueError
            Wrong shape or a non-finite value.
        """
        if not self._connected or self._sock is None:
            self._require_connected()
        if type(setpoints_pa) is np.ndarray and setpoints_pa.dtype == _F64 and setpoints_pa.shape == (3,):
            a, b, c = setpoints_pa.tolist()  # the common case, without numpy calls on 3 values
        else:
            sp = np.asarray(setpoints_pa, dtype=float)
            if sp.shape != (N_ACTUATORS,):
                raise ValueError(f"setpoints must have shape (3,), got {sp.shape}")
            a, b, c = sp.tolist()
        if not (_isfinite(a) and _isfinite(b) and _isfinite(c)):
            raise ValueError(f"setpoints must be finite, got {np.array((a, b, c))}")
        lo, hi = self.p_min, self.p_max
        if not (lo <= a <= hi and lo <= b <= hi and lo <= c <= hi):
            self.clamped_writes += 1
            a = lo if a < lo else hi if a > hi else a
            b = lo if b < lo else hi if b > hi else b
            c = lo if c < lo else hi if c > hi else c
        self._send_command3(a, b, c, _ARM if self._armed else 0)
        return np.array((a, b, c))

    def ping(self, timeout: float = 0.1) -> float | None:
        """Link round trip [s] of one PING/PONG (no rig tick involved); None if lost."""
        if not self._connected or self._sock is None:
            self._require_connected()
        seq = self._tx_seq
        self._tx_seq = (seq + 1) & 0xFFFFFFFF
        pong = self._pong
        t0 = _perf_ns()
        P._pack_ping_into(self._ping_buf, self._ping_mv, seq, t0, self._key)
        self._send(self._ping_buf)
        if not self._blocking_rx:
            if self._wait(lambda: seq in pong, timeout):
                return (pong.pop(seq) - t0) * 1e-9
            return None
        # Wait in recv() itself, bounded by SO_RCVTIMEO. The kernel rounds that timer up to its
        # tick (a few ms), so it is set well short of the deadline and the last few ms (only
        # reached when the PONG is late or lost) are waited in select() as everywhere else.
        sock, buf, c = self._sock, self._rx_buf, self.link
        deadline = t0 + int(timeout * _NS)
        while seq not in pong:
            rem_us = (deadline - _perf_ns()) // 1000
            if rem_us <= _RCVTIMEO_MARGIN_US * 2:
                self._wait(lambda: seq in pong, max(rem_us, 0) * 1e-6)
                break
            target = rem_us - _RCVTIMEO_MARGIN_US
            if not (target // 2 <= self._rcvtimeo_us <= target):  # else: still good, no syscall
                v = target * 9 // 10
                sock.setsockopt(socket.SOL_SOCKET, _SO_RCVTIMEO,
                                struct.pack("ll", v // 1_000_000, v % 1_000_000))
                self._rcvtimeo_us = v
            try:
                nbytes = sock.recv_into(buf)
            except (BlockingIOError, InterruptedError, TimeoutError):
                continue
            except OSError:  # ICMP port unreachable surfaces here on a connected socket
                c.rx_errors += 1
                continue
            self._handle(nbytes, _perf_ns())
        if seq in pong:
            return (pong.pop(seq) - t0) * 1e-9
        return None

    def counters(self) -> dict:
        """Packet counters: sent, received, accepted (STATE), lost (seq gaps), late,
        duplicated, reordered, flooded (superseded before read), malformed (+ per kind),
        unexpected, send/rx errors; and ``clamped``, the writes whose setpoints were clamped."""
        d = self.link.as_dict(self.state_tracker)
        d["clamped"] = self.clamped_writes
        return d

    # -- internals ----------------------------------------------------------------------------

    def _next_tx(self) -> int:
        s = self._tx_seq
        self._tx_seq = (s + 1) & 0xFFFFFFFF
        return s

    def _send(self, pkt) -> None:
        try:
            self._sock.send(pkt, _DONTWAIT)
            self.link.sent += 1
        except OSError:  # e.g. ECONNREFUSED after the rig vanished: keep going, counted
            self.link.send_errors += 1

    def _send_command(self, sp: np.ndarray, flags: int) -> None:
        self._send_command3(float(sp[0]), float(sp[1]), float(sp[2]), int(flags))

    def _send_command3(self, a: float, b: float, c: float, flags: int) -> None:
        """COMMAND with finite, clamped setpoints (validated by the caller)."""
        seq = self._cmd_seq
        self._cmd_seq = (seq + 1) & 0xFFFFFFFF
        last = self._latest
        if last is not None:
            ack_seq, echo = last.seq, last.t_ns
        else:
            ack_seq = echo = 0
        P._pack_command_into(self._cmd_buf, self._cmd_mv, seq, _perf_ns(), a, b, c, ack_seq, echo, flags,
                             self._session, self._key)
        self._send(self._cmd_buf)

    def _wait(self, pred: Callable[[], bool], timeout: float) -> bool:
        """Drain packets until ``pred()`` or ``timeout`` [s] elapsed; returns ``pred()``."""
        if pred():
            return True
        deadline = time.perf_counter() + timeout
        while True:
            rem = deadline - time.perf_counter()
            if rem <= 0:
                self._drain()
                return pred()
            r, _, _ = select.select((self._sock,), (), (), rem)
            if r:
                self._drain()
                if pred():
                    return True

    def _drain(self) -> None:
        sock, buf, c, handle = self._sock, self._rx_buf, self.link, self._handle
        while True:
            try:
                nbytes = sock.recv_into(buf, 0, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable surfaces here on a connected socket
                c.rx_errors += 1
                return
            handle(nbytes, _perf_ns())

    def _handle(self, nbytes: int, rx_ns: int) -> None:
        """Validate and dispatch one received datagram of ``nbytes`` in the receive buffer."""
        c = self.link
        c.received += 1
        try:
            pkt = P.decode(self._rx_mv[:nbytes], self._key)
        except P.ProtocolError as exc:
            c.malformed[exc.kind] += 1
            return
        t = pkt[0]
        if t is _T_STATE:
            self._on_state(pkt, rx_ns)
        elif t is _T_PONG:
            pong = self._pong
            pong[pkt[4][0]] = rx_ns
            if len(pong) > 64:  # answers nobody waits for any more
                pong.clear()
        elif t is _T_ACK:
            if pkt.body.nonce == self._nonce and self._ack is None:
                self._ack = pkt
            else:
                c.unexpected += 1
        elif t is _T_STOP:
            if pkt.body.session != self._session:
                c.wrong_session += 1
            elif self._connected:
                self._rig_stop = pkt.body.reason
        else:
            c.unexpected += 1

    def _on_state(self, pkt: P.Packet, rx_ns: int) -> None:
        if not self._connected:
            self.link.unexpected += 1
            return
        if self.state_tracker.classify(pkt.seq) != 0:  # not SeqTracker.NEW
            return
        # Late: transit beyond the fastest seen (the min absorbs the host/rig clock offset).
        transit = rx_ns - pkt.t_ns
        if self._min_transit is None or transit < self._min_transit:
            self._min_transit = transit
        elif transit - self._min_transit > self._late_thr_ns:
            self.link.late += 1
        if self._fresh is not None:
            self.link.flooded += 1
        b: P.State = pkt.body
        if b.cmd_host_t_ns and b.cmd_seq != self._last_cmd_seq_seen:
            self._last_cmd_seq_seen = b.cmd_seq
            self._fresh_rtt_ns = rx_ns - b.cmd_host_t_ns
        self._fresh = (pkt, rx_ns)
        self._latest = pkt


def bench_round_trip(
    n: int = 2000,
    *,
    url: str | None = None,
    plant_factory: Callable | None = None,
    rate_hz: float = 1000.0,
    n_commands: int | None = None,
) -> dict:
    """Packet round trip over loopback against a :class:`~softarm.rig.server.RigServer`.

    Two figures, neither including a controller step:

    * ``ping_*``: PING -> PONG, answered by the rig as soon as it reads the datagram (link +
      both ends' receive paths);
    * ``cmd_*``: COMMAND -> the first STATE reporting it applied (adds the wait for the rig's
      next tick, 0..1 period).

    Parameters
    ----------
    n : int
        Number of PINGs (sequential: each waits for its PONG, 0.1 s timeout).
    url : str or None
        Rig to measure; None starts a server in a child process.
    plant_factory : callable or None
        Plant for that server (default :class:`~softarm.rig.server.LoopbackPlant`).
    rate_hz : float
        Rig tick rate for the command figure [Hz].
    n_commands : int or None
        Number of COMMANDs for the ``cmd_*`` figures (default ``min(n, 1000)``).

    Returns
    -------
    dict
        ``p50_us``, ``p99_us``, ``max_us``, ``mean_us``, ``lost`` (ping), ``cmd_p50_us``,
        ``cmd_p99_us``, ``cmd_lost`` and ``n``.
    """
    from .server import served

    with served(url, plant_factory, rate_hz) as url:
        with UdpRig(url, rate_hz=rate_hz, watchdog_s=1.0) as rig:
            for _ in range(min(50, n)):  # warm-up (caches, lazy imports)
                rig.ping()
            rtts = []
            lost = 0
            for _ in range(n):
                r = rig.ping()
                if r is None:
                    lost += 1
                else:
                    rtts.append(r)
            cmd = []
            cmd_lost = 0
            nc = min(n, 1000) if n_commands is None else n_commands
            period = 1.0 / rig.rate_hz
            rig.arm()
            for _ in range(nc):
                rig.read(0)
                rig.write(np.full(N_ACTUATORS, rig.safe_pressure))
                s = rig.read(5 * period)
                while s.fresh and not math.isfinite(s.rtt):
                    s = rig.read(5 * period)
                if s.fresh:
                    cmd.append(s.rtt)
                else:
                    cmd_lost += 1
            rig.disarm()
    a = np.array(rtts) * 1e6
    c = np.array(cmd) * 1e6
    pct = (lambda x, q: float(np.percentile(x, q)) if x.size else math.nan)
    return {
        "n": n,
        "p50_us": pct(a, 50),
        "p99_us": pct(a, 99),
        "max_us": float(a.max()) if a.size else math.nan,
        "mean_us": float(a.mean()) if a.size else math.nan,
        "lost": lost,
        "cmd_n": nc,
        "cmd_p50_us": pct(c, 50),
        "cmd_p99_us": pct(c, 99),
        "cmd_lost": cmd_lost,
    }
