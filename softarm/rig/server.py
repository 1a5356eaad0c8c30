"""Rig-side UDP server: runs a plant in real time and speaks the rig protocol.

:class:`RigServer` is what a microcontroller or real-time target would implement (see
``docs/rig-protocol.md``), written against a *plant* object so that the same server drives a
simulated arm (``softarm rig serve --sim``) or, with a driver implementing the plant interface,
real hardware:

* ``plant.reset() -> None`` -- start a session from rest;
* ``plant.advance(dt_s, setpoints_pa) -> None`` -- apply ``setpoints_pa`` (ndarray (3,) [Pa])
  for ``dt_s`` seconds (the real elapsed time: a multiple of the tick period when the server
  fell behind); the plant must not keep a reference to the array;
* ``plant.read() -> (counts, pressure_pa)`` -- encoder counts (3 ints) and regulator pressure
  readings (3 floats [Pa]).

Each tick (absolute deadlines on ``perf_counter_ns``): take the newest valid COMMAND of the
session received since the previous tick, arm/disarm/clear as it asks, trip the watchdog if the session is armed
and the last valid COMMAND is older than the watchdog time, clamp the setpoints to the safe
range (or use the safe pressure when not armed), advance the plant, read it and send one STATE.
Between ticks it waits in ``select`` on the socket, answering the session's PING at once and
queuing COMMANDs, but reads at most ``max_rx_per_tick`` datagrams per tick: under a flood the
rest waits in (or overflows) a small kernel queue, so ticks, STATE and the watchdog keep their
deadlines. Datagrams from an address other than the session's are dropped unread unless they
are a HELLO. Every bad datagram is counted and dropped; nothing a peer sends can stop the
server. The threat model is in ``docs/rig-protocol.md`` §1.
"""

from __future__ import annotations

import ipaddress
import json
import math
import os
import pickle
import contextlib
import secrets
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Any, Callable

import numpy as np

from . import protocol as P
from .base import N_ACTUATORS, P_MAX_PA, P_MIN_PA, SAFE_PRESSURE_PA
from .realtime import try_sched_fifo, try_timer_slack

__all__ = ["RigServer", "LoopbackPlant", "RigProcess", "spawn_server", "serve"]

_NS = 1_000_000_000
#: default: a new host takes over a session only after it has been silent this long [s]
_TAKEOVER_S = 1.0
_RATE_RANGE_HZ = (1, 10_000)
#: tick wake-up lateness histogram bin edges [ns]: <50 µs, <100, <200, <500, <1000, >= 1 ms
_LATE_EDGES_NS = (50_000, 100_000, 200_000, 500_000, 1_000_000)
_WATCHDOG_RANGE_US = (1_000, 10_000_000)
_perf_ns = time.perf_counter_ns
_T_COMMAND, _T_PING, _T_HELLO, _T_STOP = P.MsgType.COMMAND, P.MsgType.PING, P.MsgType.HELLO, P.MsgType.STOP
_isfinite = math.isfinite
_I32 = 2**31
_ST_ARMED, _ST_WATCHDOG, _ST_CLAMPED, _ST_FAULT, _ST_OVERRUN = (
    int(P.Status.ARMED), int(P.Status.WATCHDOG_TRIPPED), int(P.Status.CLAMPED),
    int(P.Status.FAULT), int(P.Status.OVERRUN))
_CF_ARM, _CF_CLEAR = int(P.CommandFlag.ARM), int(P.CommandFlag.CLEAR)


class LoopbackPlant:
    """Minimal stand-in plant for link tests and benchmarks (not the soft-arm model).

    Pressures follow the setpoints with a first-order lag ``tau_s``; the elongation is the
    static spring deflection ``p * A_eff / K`` converted to encoder counts.

    Parameters
    ----------
    tau_s : float
        Regulator lag [s].
    a_eff : float
        Effective area [m^2].
    k : float
        Stiffness [N/m].
    m_per_count : float
        Encoder resolution [m/count] (5 mm rotor, 600 ppr, x4).
    """

    def __init__(self, tau_s: float = 0.03, a_eff: float = 2.6e-4, k: float = 538.18,
                 m_per_count: float = 2 * math.pi * 0.005 / (4 * 600)):
        self.tau_s, self.a_eff, self.k, self.m_per_count = tau_s, a_eff, k, m_per_count
        self.reset()

    def reset(self) -> None:
        self.p = np.full(N_ACTUATORS, SAFE_PRESSURE_PA)
        self.t = 0.0

    def advance(self, dt_s: float, setpoints_pa) -> None:
        a = 1.0 - math.exp(-dt_s / self.tau_s)
        self.p += a * (np.asarray(setpoints_pa, dtype=float) - self.p)
        self.t += dt_s

    def read(self):
        q = self.p * self.a_eff / self.k
        return np.rint(q / self.m_per_count).astype(np.int64), self.p.copy()


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return host == "localhost"


def _udp_addr(host: str, port: int) -> tuple[int, tuple]:
    """(address family, sockaddr) of ``host`` (IPv4 or IPv6 literal, or a name)."""
    infos = socket.getaddrinfo(host.strip("[]"), port, type=socket.SOCK_DGRAM)
    fam, _, _, _, addr = infos[0]
    return fam, addr


def _url(host: str, port: int) -> str:
    return f"udp://[{host}]:{port}" if ":" in host else f"udp://{host}:{port}"


def kernel_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped for ``sock`` because its queue was full (Linux), else None.

    Read from the ``drops`` column of ``/proc/net/udp`` / ``udp6`` for the socket's inode.
    """
    try:
        inode = str(os.fstat(sock.fileno()).st_ino)
    except OSError:
        return None
    for name in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(name) as fh:
                next(fh)
                for line in fh:
                    f = line.split()
                    if len(f) >= 13 and f[9] == inode:
                        return int(f[12])
        except (OSError, ValueError, StopIteration):
            continue
    return None


def read_secret(path: str | None = None, env: str = "SOFTARM_RIG_SECRET") -> bytes | None:
    """The shared secret from a file (``path``) or, if None, the environment variable ``env``.

    A file's trailing newline is dropped. Returns None when neither is given.

    Raises
    ------
    ValueError
        If the file cannot be read or the secret is shorter than 16 bytes.
    """
    if path is not None:
        try:
            key = open(path, "rb").read().rstrip(b"\r\n")
        except OSError as exc:
            raise ValueError(f"cannot read the secret file {path}: {exc.strerror}") from None
        where = f"secret file {path}"
    else:
        v = os.environ.get(env)
        if not v:
            return None
        key, where = v.encode(), f"${env}"
    if len(key) < 16:
        raise ValueError(f"{where}: the shared secret must be at least 16 bytes, got {len(key)}")
    return key


class RigServer:
    """Serve a plant over UDP at a fixed tick rate.

    Parameters
    ----------
    plant : object
        Implements ``reset()``, ``advance(dt_s, setpoints_pa)``, ``read()`` (module docstring).
    host : str
        Address to bind (IPv4 or IPv6). A non-loopback address requires ``secret``: without it
        anyone who can reach the port can drive the regulators.
    port : int
        UDP port; 0 picks a free one (see :attr:`port`).
    rate_hz : float
        Tick (STATE) rate [Hz]; a HELLO may request another one within 1-10000 Hz.
    watchdog_s : float
        [s] longest gap between valid COMMANDs while armed before falling back to the safe
        pressure and latching WATCHDOG_TRIPPED (a HELLO may request another value).
    safe_pressure : float
        [Pa] applied whenever not armed.
    p_range : (float, float)
        [Pa] setpoints outside are clamped (status CLAMPED).
    reset_on_connect : bool
        Call ``plant.reset()`` on each accepted HELLO (a simulated rig starts every session
        from rest; a real rig cannot).
    allow_remote : bool
        Kept for compatibility; a non-loopback ``host`` needs ``secret`` in any case.
    secret : bytes or None
        Shared secret (>= 16 bytes): every datagram then carries an HMAC-SHA256 tag and any
        datagram without a valid one is dropped (``malformed_bad_auth``).
    takeover_s : float
        [s] a HELLO from another address takes over the session only after the session's host
        has been silent this long (never less than the watchdog); the takeover is reported
        (``on_event``, :attr:`events`, ``takeovers``).
    max_rx_per_tick : int
        Datagrams read per tick at most (plus 16 just before the tick); the rest wait in the
        kernel queue (``rcvbuf_bytes``), which drops what overflows (``kernel_drops``).
    rcvbuf_bytes : int or None
        SO_RCVBUF of the socket (small: under a flood the newest datagrams matter, not a
        backlog); None keeps the OS default.
    on_event : callable or None
        ``f(line)`` for session events (takeover, session start/stop).
    initial_seq : int
        First STATE sequence number (tests use values near 2**32 to exercise the wrap).
    overrun_tol_s : float
        A tick that starts later than this after its deadline counts as an overrun.
    realtime : bool
        Run the server thread under SCHED_FIFO (``rt_priority``) when permitted. The timer
        slack of the thread is set to 1 ns in any case (select() wakes ~50 µs late otherwise).
    """

    def __init__(
        self,
        plant,
        host: str = "127.0.0.1",
        port: int = 0,
        rate_hz: float = 1000.0,
        watchdog_s: float = 0.05,
        safe_pressure: float = SAFE_PRESSURE_PA,
        p_range: tuple[float, float] = (P_MIN_PA, P_MAX_PA),
        *,
        reset_on_connect: bool = True,
        allow_remote: bool = False,
        initial_seq: int = 0,
        overrun_tol_s: float = 2e-4,
        realtime: bool = False,
        rt_priority: int = 40,
        secret: bytes | None = None,
        takeover_s: float = _TAKEOVER_S,
        max_rx_per_tick: int = 64,
        rcvbuf_bytes: int | None = 32768,
        on_event: Callable[[str], None] | None = None,
    ):
        missing = [n for n in ("reset", "advance", "read") if not callable(getattr(plant, n, None))]
        if missing:
            raise TypeError(
                f"plant must implement reset(), advance(dt_s, setpoints_pa) and read(); "
                f"{type(plant).__name__} lacks {', '.join(missing)}"
            )
        self._key = P._check_key(secret)
        if self._key is None and not _is_loopback(host):
            raise ValueError(
                f"refusing to bind the rig server to non-loopback address {host!r} without a "
                "shared secret: anyone reaching the port could drive the regulators (give "
                "secret=..., `softarm rig serve --secret-file PATH` or $SOFTARM_RIG_SECRET)"
            )
        if not (int(max_rx_per_tick) >= 1):
            raise ValueError(f"max_rx_per_tick must be >= 1, got {max_rx_per_tick}")
        if not (takeover_s > 0 and math.isfinite(takeover_s)):
            raise ValueError(f"takeover_s must be a positive number of seconds, got {takeover_s}")
        p_min, p_max = float(p_range[0]), float(p_range[1])
        if not (0 < p_min < p_max):
            raise ValueError(f"p_range must satisfy 0 < p_min < p_max, got {p_range}")
        if not (p_min <= safe_pressure <= p_max):
            raise ValueError(f"safe_pressure {safe_pressure} Pa is outside p_range {p_range}")
        self._check_rate(rate_hz)
        self._check_watchdog(watchdog_s, rate_hz)
        self.plant = plant
        self.p_min, self.p_max, self.safe_pressure = p_min, p_max, float(safe_pressure)
        self.reset_on_connect = reset_on_connect
        self._realtime, self._rt_priority = bool(realtime), int(rt_priority)
        #: what the loop thread obtained (SCHED_FIFO, timer slack), filled when it starts
        self.realtime_status = "not started"
        self._overrun_tol_ns = int(overrun_tol_s * _NS)
        self._set_rate(rate_hz)
        self._watchdog_ns = int(round(watchdog_s * _NS))
        # a HELLO asking for 0 gets these, not whatever the previous session negotiated
        self._default_rate_hz = self.rate_hz
        self._default_watchdog_us = round(watchdog_s * 1e6)

        fam, addr = _udp_addr(host, port)
        self._sock = socket.socket(fam, socket.SOCK_DGRAM)
        if rcvbuf_bytes is not None:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf_bytes))
        self._sock.bind(addr)
        self._sock.setblocking(False)
        self.host, self.port = self._sock.getsockname()[:2]
        self._rx_budget = int(max_rx_per_tick)
        self._takeover_ns = int(takeover_s * _NS)
        self._on_event = on_event
        #: session events (takeovers, starts, stops): (rig time [s], text)
        self.events: list[tuple[float, str]] = []
        self._session = 0
        self._nonce = 0
        self.takeovers = 0
        self.rx_budget_exhausted = 0
        self._rx_buf = bytearray(2048)
        self._rx_mv = memoryview(self._rx_buf)
        tag = P.AUTH_TAG_SIZE if self._key is not None else 0
        self._pong_buf = bytearray(P.PACKET_SIZE[P.MsgType.PONG] + tag)
        self._pong_mv = memoryview(self._pong_buf)
        self._state_buf = bytearray(P.PACKET_SIZE[P.MsgType.STATE] + tag)
        self._state_mv = memoryview(self._state_buf)

        self.link = P.LinkCounters()
        self.cmd_tracker = P.SeqTracker()
        self._state_seq = initial_seq & 0xFFFFFFFF
        self._tx_seq = 0  # ACK/PONG/STOP numbering (not loss-tracked)
        self._epoch_ns = time.perf_counter_ns()
        self._running = False
        self._done = threading.Event()
        self._done.set()
        self._thread: threading.Thread | None = None
        self._client: tuple | None = None
        self._client_last_rx_ns = 0
        self._reset_session()

        # statistics
        self.ticks = 0
        self.missed_ticks = 0
        self.overruns = 0
        self.watchdog_trips = 0
        self.faults = 0
        self.clamped_ticks = 0
        self.commands_applied = 0
        self.hellos = self.rejected_hellos = self.stops = self.pings = 0
        self.last_fault = ""
        self._late_hist = [0] * (len(_LATE_EDGES_NS) + 1)

    # -- configuration ------------------------------------------------------------------------

    @staticmethod
    def _check_rate(rate_hz: float) -> None:
        if not (_RATE_RANGE_HZ[0] <= rate_hz <= _RATE_RANGE_HZ[1]):
            raise ValueError(f"rate_hz must be within {_RATE_RANGE_HZ} Hz, got {rate_hz}")

    @staticmethod
    def _check_watchdog(watchdog_s: float, rate_hz: float) -> None:
        if not (2.0 / rate_hz <= watchdog_s <= _WATCHDOG_RANGE_US[1] * 1e-6):
            raise ValueError(
                f"watchdog_s must be between two tick periods ({2.0 / rate_hz:g} s) and "
                f"{_WATCHDOG_RANGE_US[1] * 1e-6:g} s, got {watchdog_s}"
            )

    def _set_rate(self, rate_hz: float) -> None:
        self.rate_hz = float(rate_hz)
        self._period_ns = int(round(_NS / rate_hz))

    def _reset_session(self) -> None:
        self._armed = False
        self._latched = 0  # WATCHDOG_TRIPPED / FAULT bits
        self._pending: P.Packet | None = None
        self._pending_rx_ns = 0
        self._last_cmd_rx_ns = 0
        self._cmd_sp = (self.safe_pressure,) * N_ACTUATORS
        self._cmd_seq = 0
        self._cmd_host_t_ns = 0
        self._cmd_latency_ns = P.NO_LATENCY
        self._overrun_flag = False
        self.cmd_tracker.reset()
        self._applied = np.full(N_ACTUATORS, self.safe_pressure)
        self._counts = np.zeros(N_ACTUATORS, dtype=np.int64)
        self._pressure = np.full(N_ACTUATORS, self.safe_pressure)

    @property
    def url(self) -> str:
        """``udp://host:port`` (``udp://[::1]:port`` for IPv6) for :class:`~softarm.rig.udp.UdpRig`."""
        return _url(self.host, self.port)

    @property
    def session(self) -> int:
        """Id of the session in force (0: none)."""
        return self._session

    def _event(self, text: str) -> None:
        self.events.append((self._rig_ns() * 1e-9, text))
        del self.events[:-100]
        if self._on_event is not None:
            try:
                self._on_event(text)
            except Exception:  # a broken printer must not stop the rig
                pass

    @property
    def watchdog_s(self) -> float:
        return self._watchdog_ns / _NS

    @property
    def client(self) -> tuple | None:
        """Address of the host holding the session, or None."""
        return self._client

    def _rig_ns(self) -> int:
        return time.perf_counter_ns() - self._epoch_ns

    # -- running ------------------------------------------------------------------------------

    def start(self) -> "RigServer":
        """Run the server loop in a daemon thread; returns self.

        Running the host loop in the same process works for logic tests, but the GIL couples
        the two loops' timing; use :func:`spawn_server` (own process) for timing work.
        """
        if self._thread is not None:
            raise RuntimeError("server already started")
        self._running = True
        self._done.clear()
        self._thread = threading.Thread(target=self._loop, name="softarm-rig-server", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> dict:
        """Stop the loop (thread or :meth:`serve_forever`), close the socket, return :meth:`stats`."""
        self._running = False
        # the loop notices within one tick period; never close the socket under it
        if self._loop_ident != threading.get_ident():
            self._done.wait(timeout)
        self.close()
        return self.stats()

    def serve_forever(self) -> None:
        """Run the server loop in the calling thread until :meth:`stop` or KeyboardInterrupt."""
        self._running = True
        self._done.clear()
        self._loop()

    _final_drops: int | None = None

    def close(self) -> None:
        """Close the socket (once the loop has ended; idempotent)."""
        if self._done.is_set() and self._sock.fileno() != -1:
            self._final_drops = kernel_drops(self._sock)
            self._sock.close()

    def __enter__(self) -> "RigServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    _loop_ident: int | None = None

    def _loop(self) -> None:
        sock = self._sock
        sel = [sock]
        self._loop_ident = threading.get_ident()
        restores = []
        slack_ok, slack_detail, r = try_timer_slack(1)
        restores.append(r)
        parts = [f"timer slack 1 ns {'granted' if slack_ok else 'NOT granted (' + slack_detail + ')'}"]
        if self._realtime:
            fifo_ok, fifo_detail, r = try_sched_fifo(self._rt_priority)
            restores.append(r)
            parts.insert(0, f"SCHED_FIFO {'granted' if fifo_ok else 'NOT granted'} ({fifo_detail})")
        else:
            parts.insert(0, "SCHED_FIFO not requested")
        self.realtime_status = "; ".join(parts)
        if self._on_event is not None:
            self._event(f"real-time: {self.realtime_status}")
        try:
            self.plant.reset()
            deadline = time.perf_counter_ns() + self._period_ns
            while self._running:
                # Wait for the deadline in select() so commands are taken as they arrive.
                budget = self._rx_budget
                while True:
                    rem = deadline - time.perf_counter_ns()
                    if rem <= 0:
                        break
                    if budget <= 0:
                        # Budget spent: leave the rest queued until the tick (the small kernel
                        # queue drops what overflows) instead of letting a flood eat the tick.
                        self.rx_budget_exhausted += 1
                        time.sleep(rem * 1e-9)
                        continue
                    r, _, _ = select.select(sel, (), (), rem * 1e-9)
                    if r:
                        budget -= self._drain(budget)
                    if self._rate_changed:
                        self._rate_changed = False
                        deadline = time.perf_counter_ns() + self._period_ns
                period = self._period_ns
                late = time.perf_counter_ns() - deadline
                hist = self._late_hist
                for b, edge in enumerate(_LATE_EDGES_NS):
                    if late < edge:
                        hist[b] += 1
                        break
                else:
                    hist[-1] += 1
                n = 1
                if late >= period:
                    # Skip ahead (advancing the plant by the real elapsed time) instead of
                    # bursting ticks to catch up.
                    skipped = late // period
                    self.missed_ticks += skipped
                    n += skipped
                if late > self._overrun_tol_ns:
                    self.overruns += 1
                    self._overrun_flag = True
                self._drain(16)  # what arrived at the deadline, within a small reserve
                self._tick(n)
                deadline += n * period
        finally:
            self._running = False
            if self._client is not None:
                self._send(P.encode_stop(self._next_tx(), self._rig_ns(), P.StopReason.SHUTDOWN,
                                         self._session, key=self._key), self._client)
            for r in reversed(restores):
                r()
            self._loop_ident = None
            self._done.set()

    _rate_changed = False

    # -- receive path -------------------------------------------------------------------------

    def _drain(self, limit: int) -> int:
        """Read and handle at most ``limit`` datagrams; returns how many were read."""
        sock, buf, mv, c = self._sock, self._rx_buf, self._rx_mv, self.link
        decode, PErr, key = P.decode, P.ProtocolError, self._key
        n = 0
        while n < limit:
            try:
                nbytes, addr = sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                return n
            except OSError:
                c.rx_errors += 1
                return n
            n += 1
            rx_ns = _perf_ns()
            c.received += 1
            if addr != self._client and (nbytes < 6 or buf[5] != 1):
                # not the session's host and not a HELLO: dropped unread (cheap under a flood)
                c.unexpected += 1
                continue
            try:
                pkt = decode(mv[:nbytes], key)
            except PErr as exc:
                c.malformed[exc.kind] += 1
                continue
            t = pkt[0]
            if t is _T_COMMAND:
                self._on_command(pkt, addr, rx_ns)
            elif t is _T_PING:
                # answer at once, from a preallocated buffer (our own, valid values)
                self.pings += 1
                self._client_last_rx_ns = rx_ns
                tx = self._tx_seq
                self._tx_seq = (tx + 1) & 0xFFFFFFFF
                P._pack_pong_into(self._pong_buf, self._pong_mv, tx, _perf_ns() - self._epoch_ns,
                                  pkt[2], pkt[3], key)
                self._send(self._pong_buf, addr)
            elif t is _T_HELLO:
                self._on_hello(pkt, addr, rx_ns)
            elif t is _T_STOP:
                if pkt[4][1] != self._session:
                    c.wrong_session += 1
                    continue
                self.stops += 1
                self._event(f"session {self._session:08x} of {_fmt(addr)} stopped by its host")
                self._client = None
                self._session = 0
                self._reset_session()
            else:
                c.unexpected += 1
        return n

    def _on_command(self, pkt: P.Packet, addr, rx_ns: int) -> None:
        if pkt[4][3] != self._session:  # a COMMAND of another (e.g. an earlier) session
            self.link.wrong_session += 1
            return
        self._client_last_rx_ns = rx_ns
        if self.cmd_tracker.classify(pkt.seq) == 0:  # SeqTracker.NEW
            if self._pending is not None:
                self.link.flooded += 1
            self._pending = pkt
            self._pending_rx_ns = rx_ns

    def _on_hello(self, pkt: P.Packet, addr, rx_ns: int) -> None:
        self.hellos += 1
        h: P.Hello = pkt.body
        reason = P.AckReason.OK
        rate = h.rate_hz or self._default_rate_hz
        wd_us = h.watchdog_us or self._default_watchdog_us
        other = self._client is not None and addr != self._client
        silent_ns = rx_ns - self._client_last_rx_ns
        if not other and self._session and h.nonce == self._nonce:
            # the host repeated its HELLO before our ACK reached it: same session, same answer
            self._client_last_rx_ns = rx_ns
            self._send(P.encode_ack(self._next_tx(), self._rig_ns(), int(round(self.rate_hz)),
                                    round(self._watchdog_ns / 1000), h.nonce, self.p_min, self.p_max,
                                    self.safe_pressure, P.AckReason.OK, self._session, key=self._key),
                       addr)
            return
        if other and silent_ns < max(self._takeover_ns, self._watchdog_ns):
            reason = P.AckReason.BUSY
        elif not (_RATE_RANGE_HZ[0] <= rate <= _RATE_RANGE_HZ[1]):
            reason = P.AckReason.BAD_RATE
        elif not (max(_WATCHDOG_RANGE_US[0], 2e6 / rate) <= wd_us <= _WATCHDOG_RANGE_US[1]):
            reason = P.AckReason.BAD_WATCHDOG
        if reason == P.AckReason.OK:
            if other:
                self.takeovers += 1
                self._event(f"session {self._session:08x} of {_fmt(self._client)} taken over by "
                            f"{_fmt(addr)} after {silent_ns * 1e-9:.3f} s of silence (takeover "
                            f"timeout {max(self._takeover_ns, self._watchdog_ns) * 1e-9:g} s)")
            self._client = addr
            self._client_last_rx_ns = rx_ns
            self._session = secrets.randbits(32) or 1
            self._nonce = h.nonce
            self._reset_session()
            self._event(f"session {self._session:08x} started by {_fmt(addr)}")
            if rate != self.rate_hz:
                self._set_rate(rate)
                self._rate_changed = True
            self._watchdog_ns = int(wd_us) * 1000
            if self.reset_on_connect:
                self.plant.reset()
        else:
            self.rejected_hellos += 1
        # a rejected ACK carries zeros (encode_ack): no limits for an unknown address
        ack = P.encode_ack(
            self._next_tx(), self._rig_ns(), int(round(self.rate_hz)), round(self._watchdog_ns / 1000),
            h.nonce, self.p_min, self.p_max, self.safe_pressure, reason, self._session, key=self._key,
        )
        self._send(ack, addr)

    # -- tick ---------------------------------------------------------------------------------

    def _tick(self, n: int) -> None:
        now = _perf_ns() - self._epoch_ns
        cmd = self._pending
        if cmd is not None:
            self._pending = None
            self._last_cmd_rx_ns = self._pending_rx_ns
            flags = cmd[1]
            if flags & _CF_CLEAR:
                self._latched = 0
            if flags & _CF_ARM:
                if not self._latched:
                    self._armed = True
            else:
                self._armed = False
            body = cmd[4]  # P.Command
            self._cmd_sp = body[0]
            self._cmd_seq = cmd[2]
            self._cmd_host_t_ns = cmd[3]
            echo = body[2]
            if echo:
                self._cmd_latency_ns = max(0, now - echo)
            self.commands_applied += 1
        status = 0
        if self._armed and _perf_ns() - self._last_cmd_rx_ns > self._watchdog_ns:
            self._armed = False
            self._latched |= _ST_WATCHDOG
            self.watchdog_trips += 1
        applied = self._applied
        if self._armed:
            lo, hi = self.p_min, self.p_max
            a0, a1, a2 = self._cmd_sp
            if a0 < lo:
                a0 = lo
                status = _ST_CLAMPED
            elif a0 > hi:
                a0 = hi
                status = _ST_CLAMPED
            if a1 < lo:
                a1 = lo
                status = _ST_CLAMPED
            elif a1 > hi:
                a1 = hi
                status = _ST_CLAMPED
            if a2 < lo:
                a2 = lo
                status = _ST_CLAMPED
            elif a2 > hi:
                a2 = hi
                status = _ST_CLAMPED
            applied[0] = a0
            applied[1] = a1
            applied[2] = a2
            if status:
                self.clamped_ticks += 1
        else:
            applied[:] = self.safe_pressure
        try:
            self.plant.advance(n * self._period_ns / _NS, applied.copy())
            counts, pressure = self.plant.read()
            counts = np.asarray(counts)
            pressure = np.asarray(pressure, dtype=float)
            if counts.shape != (N_ACTUATORS,) or pressure.shape != (N_ACTUATORS,):
                raise ValueError(f"plant.read() shapes {counts.shape}, {pressure.shape}, expected (3,), (3,)")
            q0, q1, q2 = pressure.tolist()
            if not (_isfinite(q0) and _isfinite(q1) and _isfinite(q2)):
                raise ValueError(f"plant.read() returned non-finite pressure {pressure}")
            k0, k1, k2 = counts.tolist()
            if abs(k0) >= _I32 or abs(k1) >= _I32 or abs(k2) >= _I32:
                raise ValueError(f"plant.read() counts {counts} do not fit int32")
            self._counts[:] = counts
            self._pressure[:] = pressure
        except Exception as exc:  # a plant error must not stop the rig: vent and latch FAULT
            self.faults += 1
            self.last_fault = f"{type(exc).__name__}: {exc}"
            self._armed = False
            self._latched |= _ST_FAULT
            applied[:] = self.safe_pressure
        self.ticks += 1
        if self._armed:
            status |= _ST_ARMED
        status |= self._latched
        if self._overrun_flag:
            status |= _ST_OVERRUN
            self._overrun_flag = False
        if self._client is not None:
            seq = self._state_seq
            self._state_seq = (seq + 1) & 0xFFFFFFFF
            P._pack_state_into(
                self._state_buf, self._state_mv, seq, _perf_ns() - self._epoch_ns, int(status),
                self._counts.tolist(), self._pressure.tolist(), applied.tolist(),
                self._cmd_seq, self._cmd_host_t_ns, self._cmd_latency_ns, self.overruns,
                key=self._key,
            )
            self._send(self._state_buf, self._client)

    def _next_tx(self) -> int:
        s = self._tx_seq
        self._tx_seq = (s + 1) & 0xFFFFFFFF
        return s

    def _send(self, pkt: bytes, addr) -> None:
        try:
            self._sock.sendto(pkt, addr)
            self.link.sent += 1
        except OSError:
            self.link.send_errors += 1

    # -- statistics ---------------------------------------------------------------------------

    def stats(self) -> dict:
        """Counters and statistics since the server was created (flat dict of numbers)."""
        d = {
            "rate_hz": self.rate_hz,
            "watchdog_s": self.watchdog_s,
            "ticks": self.ticks,
            "missed_ticks": self.missed_ticks,
            "overruns": self.overruns,
            "watchdog_trips": self.watchdog_trips,
            "faults": self.faults,
            "clamped_ticks": self.clamped_ticks,
            "commands_applied": self.commands_applied,
            "hellos": self.hellos,
            "rejected_hellos": self.rejected_hellos,
            "stops": self.stops,
            "pings": self.pings,
            "armed": self._armed,
            "latched": int(self._latched),
            "last_fault": self.last_fault,
            "realtime": self.realtime_status,
            "takeovers": self.takeovers,
            "rx_budget_exhausted": self.rx_budget_exhausted,
            "kernel_drops": (kernel_drops(self._sock) if self._sock.fileno() != -1
                             else self._final_drops),
            "authenticated": self._key is not None,
        }
        names = ("lt50us", "lt100us", "lt200us", "lt500us", "lt1ms", "ge1ms")
        d.update({f"lateness_{k}": v for k, v in zip(names, self._late_hist)})
        d.update(self.link.as_dict(self.cmd_tracker, prefix="cmd_"))
        return d


# --- running in a child process ------------------------------------------------------------
#
# A fresh interpreter (subprocess, not multiprocessing) so that scripts without an
# ``if __name__ == "__main__"`` guard, notebooks and pytest can all start one. The factory and
# the server arguments travel pickled on stdin; the child answers "READY <port>" on stdout,
# serves until a line (or EOF) on stdin, then answers "STATS <json>".


def _child_main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops us via stdin
    raw = sys.stdin.buffer
    n = int.from_bytes(raw.read(8), "little")
    try:
        plant_factory, kwargs = pickle.loads(raw.read(n))
        server = RigServer(plant_factory(), **kwargs)
    except BaseException as exc:
        print(f"ERROR {type(exc).__name__}: {exc}", flush=True)
        return 1
    server.start()
    print(f"READY {server.port}", flush=True)
    raw.readline()  # any line, or EOF when the parent dies
    stats = server.stop()
    print("STATS " + json.dumps(stats), flush=True)
    return 0


def _fmt(addr) -> str:
    if addr is None:
        return "nobody"
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


class RigProcess:
    """Handle to a :class:`RigServer` running in a child process (see :func:`spawn_server`)."""

    def __init__(self, proc: subprocess.Popen, port: int, host: str):
        self._proc, self.port, self.host = proc, port, host
        self.final_stats: dict | None = None

    @property
    def url(self) -> str:
        return _url(self.host, self.port)

    @property
    def pid(self) -> int:
        return self._proc.pid

    def stop(self, timeout: float = 5.0) -> dict:
        """Stop the server, wait for the child and return its final :meth:`RigServer.stats`."""
        if self.final_stats is not None:
            return self.final_stats
        stats: dict = {}
        try:
            out, _ = self._proc.communicate(b"stop\n", timeout=timeout)
            for line in out.decode(errors="replace").splitlines():
                if line.startswith("STATS "):
                    stats = json.loads(line[6:])
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(timeout)
        except (OSError, ValueError):
            pass
        self.final_stats = stats
        return stats

    def __enter__(self) -> "RigProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def spawn_server(
    plant_factory: Callable[[], Any],
    *,
    ready_timeout: float = 30.0,
    **server_kwargs,
) -> RigProcess:
    """Start a :class:`RigServer` in its own process (so its timing is independent of ours).

    Parameters
    ----------
    plant_factory : callable
        Picklable zero-argument callable returning the plant: a class, or
        ``functools.partial`` of a module-level class or function, importable in a fresh
        interpreter (the child gets this process's ``sys.path``).
    ready_timeout : float
        [s] to wait for the child to bind its socket.
    **server_kwargs
        Passed to :class:`RigServer` (``port``, ``rate_hz``, ``watchdog_s``, ...).

    Returns
    -------
    RigProcess
        With ``.url``/``.port``; ``.stop()`` returns the server's statistics.

    Raises
    ------
    RuntimeError
        If the child fails to build the plant or the server, or does not start in time.
    """
    payload = pickle.dumps((plant_factory, server_kwargs))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    proc = subprocess.Popen(
        # -c rather than -m: running a module of an already imported package as __main__
        # would define every class twice
        [sys.executable, "-c", "import sys; from softarm.rig.server import _child_main; sys.exit(_child_main())"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
    )
    try:
        proc.stdin.write(len(payload).to_bytes(8, "little") + payload)
        proc.stdin.flush()
        ready, _, _ = select.select([proc.stdout], (), (), ready_timeout)
        line = proc.stdout.readline().decode(errors="replace").strip() if ready else ""
    except OSError as exc:
        line = f"ERROR {exc}"
    if not line.startswith("READY "):
        proc.kill()
        proc.wait(5)
        why = line or f"no answer within {ready_timeout:g} s"
        raise RuntimeError(f"rig server process failed to start: {why}")
    return RigProcess(proc, int(line.split()[1]), server_kwargs.get("host", "127.0.0.1"))


# --- CLI entry point -----------------------------------------------------------------------


class _Terminate(BaseException):
    """SIGTERM, raised in the main thread wherever it is. A BaseException: the tick's
    ``except Exception`` (a plant error vents and latches FAULT) must not swallow it, or a
    SIGTERM arriving mid-tick would leave the rig running, latched in FAULT."""


@contextlib.contextmanager
def served(url: str | None = None, plant_factory=None, rate_hz: float = 1000.0, **kw):
    """Yield `url`, or the URL of a rig server spawned for the block (stopped after it).

    For benchmarks and examples: ``with served() as url: UdpRig(url) ...``; the default plant
    is `LoopbackPlant`.
    """
    if url is not None:
        yield url
        return
    proc = spawn_server(plant_factory or LoopbackPlant, rate_hz=rate_hz, **kw)
    try:
        yield proc.url
    finally:
        proc.stop()


def serve(
    plant,
    port: int = 0,
    host: str = "127.0.0.1",
    *,
    rate_hz: float = 1000.0,
    watchdog_s: float = 0.05,
    safe_pressure: float = SAFE_PRESSURE_PA,
    p_range: tuple[float, float] = (P_MIN_PA, P_MAX_PA),
    realtime: bool = False,
    print_fn: Callable[[str], None] = print,
    **server_kwargs,
) -> dict:
    """Serve ``plant`` in the foreground until Ctrl-C or SIGTERM (for ``softarm rig serve``).

    Prints the bound address first (``softarm rig: serving udp://127.0.0.1:PORT ...``) so that
    a script starting it with ``port=0`` can read the port, then a statistics summary on exit.
    Arguments as for :class:`RigServer`; ``realtime`` (SCHED_FIFO for the server thread when
    permitted) is an explicit opt-in (default False).

    Returns
    -------
    dict
        Final :meth:`RigServer.stats`.
    """
    server_kwargs.setdefault("on_event", lambda line: print_fn(f"softarm rig: {line}"))
    server = RigServer(plant, host=host, port=port, rate_hz=rate_hz, watchdog_s=watchdog_s,
                       safe_pressure=safe_pressure, p_range=p_range, realtime=realtime,
                       **server_kwargs)
    in_main = threading.current_thread() is threading.main_thread()
    old_term = None
    if in_main:
        def _on_term(signum, frame):
            raise _Terminate()
        old_term = signal.signal(signal.SIGTERM, _on_term)
    print_fn(
        f"softarm rig: serving {server.url} (rate {server.rate_hz:g} Hz, watchdog "
        f"{server.watchdog_s * 1e3:g} ms, safe {server.safe_pressure:g} Pa, "
        f"{'HMAC-authenticated' if server.stats()['authenticated'] else 'no shared secret'}); "
        f"Ctrl-C to stop"
    )
    if hasattr(sys.stdout, "flush"):
        sys.stdout.flush()
    how = "stopped"
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        how = "interrupted (Ctrl-C)"
    except _Terminate:
        how = "terminated (SIGTERM)"
    finally:
        if in_main and old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        stats = server.stop()
    m = stats["cmd_malformed"]
    print_fn(
        f"softarm rig: {how} after {stats['ticks']} ticks; overruns {stats['overruns']}, "
        f"missed {stats['missed_ticks']}, watchdog trips {stats['watchdog_trips']}, "
        f"commands {stats['commands_applied']} (lost {stats['cmd_lost']}, dup {stats['cmd_duplicated']}, "
        f"reordered {stats['cmd_reordered']}, flooded {stats['cmd_flooded']}, malformed {m}, "
        f"wrong session {stats['cmd_wrong_session']}, foreign {stats['cmd_unexpected']}); "
        f"session takeovers {stats['takeovers']}; rx budget exhausted on "
        f"{stats['rx_budget_exhausted']} waits, kernel drops {stats['kernel_drops']}"
    )
    print_fn(f"softarm rig: real-time: {stats['realtime']}")
    return stats


if __name__ == "__main__":  # child of spawn_server()
    if sys.argv[1:] == ["--child"]:
        sys.exit(_child_main())
    sys.exit("usage: python -m softarm.rig.server --child  (internal; use `softarm rig serve`)")
