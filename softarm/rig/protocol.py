"""Wire protocol between the host controller and the rig (UDP, version 2).

Every datagram is one fixed-size, little-endian packet, optionally followed by an
HMAC-SHA256 tag when both ends share a secret::

    +--------------------+-------------------+-----------+---------------------------+
    | header (24 bytes)  | payload (by type) | CRC-32 (4)| HMAC-SHA256 (32, optional)|
    +--------------------+-------------------+-----------+---------------------------+

The byte-by-byte layout, the validation order a receiver must follow and one example packet of
each type (hex dumps, checked by the test-suite) are in ``docs/rig-protocol.md``. This module is
the reference implementation: precompiled :class:`struct.Struct` objects, encoders returning
``bytes`` and a single :func:`decode` that either returns a :class:`Packet` or raises
:class:`ProtocolError` with one of the kinds in :data:`ERROR_KINDS`.

Receive-path bookkeeping shared by both ends (:class:`SeqTracker`, :class:`LinkCounters`) also
lives here so that the host and the rig classify duplicated, reordered and lost packets in
exactly the same way.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
import zlib
from enum import IntEnum, IntFlag
from typing import NamedTuple

__all__ = [
    "MAGIC",
    "VERSION",
    "AUTH_TAG_SIZE",
    "SEQ_WINDOW",
    "HEADER",
    "HEADER_SIZE",
    "CRC_SIZE",
    "SEQ_MOD",
    "NO_LATENCY",
    "MsgType",
    "Status",
    "CommandFlag",
    "AckFlag",
    "AckReason",
    "StopReason",
    "ERROR_KINDS",
    "ProtocolError",
    "Packet",
    "Hello",
    "Ack",
    "Command",
    "State",
    "Stop",
    "Ping",
    "Pong",
    "PACKET_SIZE",
    "encode_hello",
    "encode_ack",
    "encode_command",
    "encode_state",
    "encode_stop",
    "encode_ping",
    "encode_pong",
    "decode",
    "seq_diff",
    "seq_next",
    "SeqTracker",
    "LinkCounters",
]

#: First four bytes of every packet (ASCII ``SARM``).
MAGIC = b"SARM"
#: Protocol version carried in byte 4; a receiver rejects any other value (``wrong_version``).
#: Version 2: session id in COMMAND/STOP, rig-chosen session in ACK, optional HMAC tag.
VERSION = 2
#: Bytes of the HMAC-SHA256 tag appended (after the CRC) when a shared secret is in use.
AUTH_TAG_SIZE = 32
#: A packet more than this far from the newest accepted one (either way) is out of window:
#: dropped, unless the next packet continues it (then the stream resynchronises there).
SEQ_WINDOW = 1024

#: Header: magic, version, type, flags, payload length, auth_len (0 or 32), seq, t_ns.
HEADER = struct.Struct("<4sBBHHHIQ")
HEADER_SIZE = HEADER.size  # 24
CRC = struct.Struct("<I")
CRC_SIZE = CRC.size  # 4
SEQ_MOD = 1 << 32
_SEQ_MASK = SEQ_MOD - 1
_U64_MAX = (1 << 64) - 1
#: ``cmd_latency_ns`` value meaning "no command applied yet / unknown".
NO_LATENCY = 0xFFFFFFFF


class MsgType(IntEnum):
    """Message type (header byte 5)."""

    HELLO = 1  #: host -> rig: open a session, request rate and watchdog
    ACK = 2  #: rig -> host: answer to HELLO with the parameters in force
    COMMAND = 3  #: host -> rig: three pressure setpoints, arm flag
    STATE = 4  #: rig -> host: one per rig tick, encoder counts and pressures
    STOP = 5  #: either way: end the session (rig vents to the safe pressure)
    PING = 6  #: host -> rig: answered at once by PONG (link round trip)
    PONG = 7  #: rig -> host


class Status(IntFlag):
    """Rig status bits, carried in the header ``flags`` of a STATE packet."""

    ARMED = 0x0001  #: setpoints from COMMAND are being applied
    WATCHDOG_TRIPPED = 0x0002  #: latched: no valid COMMAND within the watchdog time
    CLAMPED = 0x0004  #: this tick's setpoints were clamped to the rig's safe range
    FAULT = 0x0008  #: latched: plant/driver error (bad reading, exception)
    OVERRUN = 0x0010  #: the rig missed a tick deadline since the previous STATE


class CommandFlag(IntFlag):
    """Header ``flags`` of a COMMAND packet."""

    ARM = 0x0001  #: apply the setpoints (clear: vent to the safe pressure, disarm)
    CLEAR = 0x0002  #: clear latched WATCHDOG_TRIPPED / FAULT before applying ARM


class AckFlag(IntFlag):
    """Header ``flags`` of an ACK packet."""

    REJECTED = 0x0001  #: the HELLO was refused; see :class:`AckReason`


class AckReason(IntEnum):
    OK = 0
    BUSY = 1  #: another host holds the session
    BAD_RATE = 2  #: requested rate outside the rig's range
    BAD_WATCHDOG = 3  #: requested watchdog outside the rig's range


class StopReason(IntEnum):
    NORMAL = 0  #: host finished
    SHUTDOWN = 1  #: rig is shutting down
    ERROR = 2  #: sender hit an error


#: Bits allowed in the header ``flags`` per type; any other bit makes the packet ``malformed``.
_ALLOWED_FLAGS = {
    MsgType.HELLO: 0,
    MsgType.ACK: int(AckFlag.REJECTED),
    MsgType.COMMAND: int(CommandFlag.ARM | CommandFlag.CLEAR),
    MsgType.STATE: int(
        Status.ARMED | Status.WATCHDOG_TRIPPED | Status.CLAMPED | Status.FAULT | Status.OVERRUN
    ),
    MsgType.STOP: 0,
    MsgType.PING: 0,
    MsgType.PONG: 0,
}

#: ``ProtocolError.kind`` values, in the order :func:`decode` checks them.
ERROR_KINDS = ("truncated", "bad_magic", "wrong_version", "bad_checksum", "bad_auth", "unknown_type",
               "malformed")


class ProtocolError(ValueError):
    """A datagram that is not a valid version-1 packet.

    Parameters
    ----------
    kind : str
        One of :data:`ERROR_KINDS`.
    message : str
        Human-readable detail.
    """

    def __init__(self, kind: str, message: str):
        if kind not in ERROR_KINDS:
            raise ValueError(f"unknown ProtocolError kind {kind!r}")
        super().__init__(f"{kind}: {message}")
        self.kind = kind


# --- payload bodies --------------------------------------------------------------------------


class Hello(NamedTuple):
    """HELLO payload: requested rig tick rate [Hz] and watchdog [µs] (0 = rig default)."""

    rate_hz: int
    watchdog_us: int
    nonce: int  #: random number chosen by the host, echoed in the ACK


class Ack(NamedTuple):
    """ACK payload: parameters in force for the session (or why it was refused)."""

    rate_hz: int
    watchdog_us: int
    nonce: int  #: the HELLO's nonce
    reason: int  #: :class:`AckReason`
    p_min: float  #: [Pa] lowest setpoint the rig applies (0 when rejected)
    p_max: float  #: [Pa] highest setpoint the rig applies (0 when rejected)
    p_safe: float  #: [Pa] vent pressure used when disarmed / tripped (0 when rejected)
    session: int  #: random session id chosen by the rig (0 when rejected); COMMAND/STOP carry it


class Command(NamedTuple):
    """COMMAND payload."""

    setpoints: tuple  #: (3,) float [Pa] (float32 on the wire)
    ack_seq: int  #: seq of the last STATE the host had seen
    echo_rig_t_ns: int  #: rig time [ns] of that STATE (0 = none yet)
    session: int  #: the session id of the ACK


class State(NamedTuple):
    """STATE payload."""

    counts: tuple  #: (3,) int, encoder counts (int32 on the wire)
    pressure: tuple  #: (3,) float [Pa], regulator pressure sensors
    p_applied: tuple  #: (3,) float [Pa], setpoints the rig applied this tick
    cmd_seq: int  #: seq of the last COMMAND applied
    cmd_host_t_ns: int  #: host send time [ns] of that COMMAND (host clock, echoed)
    cmd_latency_ns: int  #: rig time from the STATE a command answered to its application
    rig_overruns: int  #: cumulative rig tick deadline overruns


class Stop(NamedTuple):
    reason: int  #: :class:`StopReason`
    session: int  #: the session id of the ACK (0: none)


class Ping(NamedTuple):
    pass


class Pong(NamedTuple):
    echo_seq: int  #: seq of the PING answered
    echo_t_ns: int  #: t_ns of the PING answered (sender's clock)


class Packet(NamedTuple):
    """A decoded packet: header fields plus the type's payload body."""

    type: MsgType
    flags: int
    seq: int  #: uint32, per message type and sender
    t_ns: int  #: uint64 [ns], sender clock (host send time, or rig time)
    body: tuple


# --- layouts ---------------------------------------------------------------------------------

_PAYLOAD_FMT = {
    MsgType.HELLO: "IIII",  # rate_hz, watchdog_us, nonce, reserved
    MsgType.ACK: "IIIIfffI",  # rate_hz, watchdog_us, nonce, reason, p_min, p_max, p_safe, session
    MsgType.COMMAND: "3fIQII",  # setpoints, ack_seq, echo_rig_t_ns, session, reserved
    MsgType.STATE: "3i3f3fIQII",  # counts, pressure, p_applied, cmd_seq, cmd_host_t_ns, lat, ovr
    MsgType.STOP: "II",  # reason, session
    MsgType.PING: "",
    MsgType.PONG: "IIQ",  # echo_seq, reserved, echo_t_ns
}
#: whole-packet structs without the CRC trailer
_PACKET = {t: struct.Struct("<4sBBHHHIQ" + f) for t, f in _PAYLOAD_FMT.items()}
_PAYLOAD_SIZE = {t: struct.calcsize("<" + f) for t, f in _PAYLOAD_FMT.items()}
#: total datagram size [bytes] per type (header + payload + CRC), without the optional tag
PACKET_SIZE = {t: s.size + CRC_SIZE for t, s in _PACKET.items()}
_TYPE_BY_VALUE = {int(t): t for t in MsgType}


_crc32 = zlib.crc32
_tnew = tuple.__new__
#: per type value: (MsgType, payload size, allowed flag bits, payload-only struct, whole-packet
#: struct without CRC); int keys, so the receive path never hashes an Enum member
_INFO = {
    int(t): (t, _PAYLOAD_SIZE[t], _ALLOWED_FLAGS[t], struct.Struct("<" + _PAYLOAD_FMT[t]), _PACKET[t])
    for t in MsgType
}
_HDR_UNPACK = HEADER.unpack_from
_CRC_UNPACK = CRC.unpack_from
_CRC_PACK = CRC.pack_into
_MIN_SIZE = HEADER_SIZE + CRC_SIZE
_T_HELLO, _T_ACK, _T_COMMAND, _T_STATE, _T_STOP, _T_PING, _T_PONG = (
    MsgType.HELLO, MsgType.ACK, MsgType.COMMAND, MsgType.STATE, MsgType.STOP, MsgType.PING, MsgType.PONG)


def _check_key(key) -> bytes | None:
    if key is None:
        return None
    key = bytes(key)
    if len(key) < 16:
        raise ValueError(f"the shared secret must be at least 16 bytes, got {len(key)}")
    return key


def _tag(key: bytes, data) -> bytes:
    return hmac.digest(key, data, "sha256")


def _finish(t: MsgType, flags: int, seq: int, t_ns: int, *payload, key: bytes | None = None) -> bytes:
    _, psize, _, _, st = _INFO[int(t)]
    key = _check_key(key)
    size = st.size
    alen = AUTH_TAG_SIZE if key is not None else 0
    buf = bytearray(size + CRC_SIZE + alen)
    try:
        st.pack_into(buf, 0, MAGIC, VERSION, int(t), flags, psize, alen, seq, t_ns, *payload)
    except struct.error as exc:
        raise ValueError(f"cannot encode {t.name}: {exc} (seq/t_ns/fields out of range?)") from None
    mv = memoryview(buf)
    _CRC_PACK(buf, size, _crc32(mv[:size]))
    if key is not None:
        buf[size + CRC_SIZE:] = _tag(key, mv[:size + CRC_SIZE])
    return bytes(buf)


# --- preallocated fast packers (internal) ------------------------------------------------------
#
# For a sender's own, already validated values on its hot path: pack straight into a reusable
# bytearray of PACKET_SIZE[type] bytes, no per-call checks beyond what struct itself enforces
# (out-of-range integers still raise struct.error). Same bytes as the public encoders.

_CMD_ST = _PACKET[MsgType.COMMAND]
_CMD_SIZE = _CMD_ST.size
_CMD_PLEN = _PAYLOAD_SIZE[MsgType.COMMAND]
_PING_ST = _PACKET[MsgType.PING]
_PING_SIZE = _PING_ST.size
_PONG_ST = _PACKET[MsgType.PONG]
_PONG_SIZE = _PONG_ST.size
_PONG_PLEN = _PAYLOAD_SIZE[MsgType.PONG]


def _seal(buf: bytearray, mv: memoryview, size: int, key: bytes | None) -> None:
    """CRC after ``size`` bytes, then the HMAC tag if ``key`` (``buf`` sized for it)."""
    _CRC_PACK(buf, size, _crc32(mv[:size]))
    if key is not None:
        buf[size + CRC_SIZE:] = hmac.digest(key, mv[:size + CRC_SIZE], "sha256")


def _pack_command_into(buf: bytearray, mv: memoryview, seq: int, t_ns: int, s0: float, s1: float,
                       s2: float, ack_seq: int, echo_rig_t_ns: int, flags: int, session: int,
                       key: bytes | None = None) -> None:
    """COMMAND into ``buf`` (60 bytes, + 32 with ``key``; ``mv`` = memoryview(buf))."""
    _CMD_ST.pack_into(buf, 0, MAGIC, VERSION, 3, flags, _CMD_PLEN, AUTH_TAG_SIZE if key else 0,
                      seq, t_ns, s0, s1, s2, ack_seq, echo_rig_t_ns, session, 0)
    _seal(buf, mv, _CMD_SIZE, key)


_STATE_ST = _PACKET[MsgType.STATE]
_STATE_SIZE = _STATE_ST.size
_STATE_PLEN = _PAYLOAD_SIZE[MsgType.STATE]


def _pack_state_into(buf: bytearray, mv: memoryview, seq: int, t_ns: int, status: int,
                     counts, pressure, applied, cmd_seq: int, cmd_host_t_ns: int,
                     cmd_latency_ns: int, rig_overruns: int, *, key: bytes | None = None) -> None:
    """STATE into ``buf`` (84 bytes, + 32 with ``key``); values must be valid.

    `counts` (3 ints), `pressure` and `applied` (3 floats each [Pa]) are sequences.
    """
    c0, c1, c2 = counts
    p0, p1, p2 = pressure
    a0, a1, a2 = applied
    _STATE_ST.pack_into(buf, 0, MAGIC, VERSION, 4, status, _STATE_PLEN, AUTH_TAG_SIZE if key else 0,
                        seq, t_ns, c0, c1, c2, p0, p1, p2, a0, a1, a2, cmd_seq, cmd_host_t_ns,
                        cmd_latency_ns if cmd_latency_ns < NO_LATENCY else NO_LATENCY,
                        rig_overruns & _SEQ_MASK)
    _seal(buf, mv, _STATE_SIZE, key)


def _pack_ping_into(buf: bytearray, mv: memoryview, seq: int, t_ns: int,
                    key: bytes | None = None) -> None:
    """PING into ``buf`` (28 bytes, + 32 with ``key``)."""
    _PING_ST.pack_into(buf, 0, MAGIC, VERSION, 6, 0, 0, AUTH_TAG_SIZE if key else 0, seq, t_ns)
    _seal(buf, mv, _PING_SIZE, key)


def _pack_pong_into(buf: bytearray, mv: memoryview, seq: int, t_ns: int, echo_seq: int,
                    echo_t_ns: int, key: bytes | None = None) -> None:
    """PONG into ``buf`` (44 bytes, + 32 with ``key``)."""
    _PONG_ST.pack_into(buf, 0, MAGIC, VERSION, 7, 0, _PONG_PLEN, AUTH_TAG_SIZE if key else 0,
                       seq, t_ns, echo_seq, 0, echo_t_ns)
    _seal(buf, mv, _PONG_SIZE, key)


def _check_common(seq: int, t_ns: int) -> None:
    if not 0 <= seq <= _SEQ_MASK:
        raise ValueError(f"seq must be a uint32, got {seq}")
    if not 0 <= t_ns <= _U64_MAX:
        raise ValueError(f"t_ns must be a uint64 (non-negative ns), got {t_ns}")


def _finite3(name: str, values) -> tuple:
    vals = tuple(float(v) for v in values)
    if len(vals) != 3:
        raise ValueError(f"{name} must have 3 elements, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{name} must be finite, got {vals}")
    return vals


def encode_hello(seq: int, t_ns: int, rate_hz: int = 0, watchdog_us: int = 0, nonce: int = 0, *,
                 key: bytes | None = None) -> bytes:
    """HELLO packet (44 bytes). ``rate_hz``/``watchdog_us`` 0 ask for the rig's defaults.

    ``key``: the shared secret; every encoder takes it and appends the 32-byte HMAC tag.
    """
    _check_common(seq, t_ns)
    return _finish(MsgType.HELLO, 0, seq, t_ns, int(rate_hz), int(watchdog_us), int(nonce), 0, key=key)


def encode_ack(
    seq: int,
    t_ns: int,
    rate_hz: int,
    watchdog_us: int,
    nonce: int,
    p_min: float,
    p_max: float,
    p_safe: float,
    reason: int = AckReason.OK,
    session: int = 0,
    *,
    key: bytes | None = None,
) -> bytes:
    """ACK packet (60 bytes); a non-OK ``reason`` sets the REJECTED flag.

    A rejected ACK reveals nothing: rate, watchdog, pressures and session are sent as 0
    whatever is passed.
    """
    _check_common(seq, t_ns)
    flags = int(AckFlag.REJECTED) if reason != AckReason.OK else 0
    if reason != AckReason.OK:
        rate_hz = watchdog_us = session = 0
        p_min = p_max = p_safe = 0.0
    p = _finite3("ACK pressures", (p_min, p_max, p_safe))
    return _finish(MsgType.ACK, flags, seq, t_ns, int(rate_hz), int(watchdog_us), int(nonce),
                   int(reason), *p, int(session), key=key)


def encode_command(
    seq: int,
    t_ns: int,
    setpoints,
    *,
    ack_seq: int = 0,
    echo_rig_t_ns: int = 0,
    flags: int = 0,
    session: int = 0,
    key: bytes | None = None,
) -> bytes:
    """COMMAND packet (60 bytes).

    Parameters
    ----------
    seq : int
        uint32 command sequence number.
    t_ns : int
        Host send time [ns] (host monotonic clock); the rig echoes it back in STATE.
    setpoints : array_like, shape (3,)
        Pressure setpoints [Pa], finite; sent as float32.
    ack_seq, echo_rig_t_ns : int
        seq and rig time [ns] of the newest STATE the host has seen (0 if none).
    flags : int
        :class:`CommandFlag` bits.
    session : int
        The session id of the ACK (the rig ignores a COMMAND of another session).
    key : bytes or None
        Shared secret: append the HMAC-SHA256 tag.
    """
    _check_common(seq, t_ns)
    if flags & ~_ALLOWED_FLAGS[MsgType.COMMAND]:
        raise ValueError(f"unknown COMMAND flag bits 0x{flags:04x}")
    sp = _finite3("setpoints", setpoints)
    return _finish(MsgType.COMMAND, int(flags), seq, t_ns, *sp, int(ack_seq), int(echo_rig_t_ns),
                   int(session), 0, key=key)


def encode_state(
    seq: int,
    t_ns: int,
    counts,
    pressure,
    p_applied,
    *,
    status: int = 0,
    cmd_seq: int = 0,
    cmd_host_t_ns: int = 0,
    cmd_latency_ns: int = NO_LATENCY,
    rig_overruns: int = 0,
    key: bytes | None = None,
) -> bytes:
    """STATE packet (84 bytes). ``t_ns`` is the rig time of the sample [ns]."""
    _check_common(seq, t_ns)
    if status & ~_ALLOWED_FLAGS[MsgType.STATE]:
        raise ValueError(f"unknown STATE status bits 0x{status:04x}")
    c = tuple(int(v) for v in counts)
    if len(c) != 3:
        raise ValueError(f"counts must have 3 elements, got {len(c)}")
    p = _finite3("pressure", pressure)
    pa = _finite3("p_applied", p_applied)
    lat = min(int(cmd_latency_ns), NO_LATENCY)
    return _finish(
        MsgType.STATE, int(status), seq, t_ns, *c, *p, *pa,
        int(cmd_seq), int(cmd_host_t_ns), lat, int(rig_overruns) & _SEQ_MASK, key=key,
    )


def encode_stop(seq: int, t_ns: int, reason: int = StopReason.NORMAL, session: int = 0, *,
                key: bytes | None = None) -> bytes:
    """STOP packet (36 bytes) of ``session`` (the ACK's id)."""
    _check_common(seq, t_ns)
    return _finish(MsgType.STOP, 0, seq, t_ns, int(reason), int(session), key=key)


def encode_ping(seq: int, t_ns: int, *, key: bytes | None = None) -> bytes:
    """PING packet (28 bytes, empty payload)."""
    _check_common(seq, t_ns)
    return _finish(MsgType.PING, 0, seq, t_ns, key=key)


def encode_pong(seq: int, t_ns: int, echo_seq: int, echo_t_ns: int, *, key: bytes | None = None) -> bytes:
    """PONG packet (44 bytes) answering the PING ``echo_seq``."""
    _check_common(seq, t_ns)
    return _finish(MsgType.PONG, 0, seq, t_ns, int(echo_seq), 0, int(echo_t_ns), key=key)


def decode(data, key: bytes | None = None) -> Packet:
    """Validate and decode one datagram.

    The checks run in the documented order, so every receiver classifies a bad datagram the
    same way: length >= 28 (else ``truncated``, or ``bad_magic`` if the bytes present already
    disagree with the magic), magic, version, ``auth_len`` (0 or 32, else ``malformed``) and
    the declared payload length against the datagram length (``truncated`` if short,
    ``malformed`` if there are trailing bytes), CRC-32, the HMAC tag (``bad_auth``: missing,
    wrong, or present while this end has no secret), type, then per-type contents (payload
    size, flags, reserved fields, non-finite floats: all ``malformed``).

    Parameters
    ----------
    data : bytes-like
        One received datagram.
    key : bytes or None
        The shared secret; with it, only packets with a valid tag are accepted.

    Returns
    -------
    Packet

    Raises
    ------
    ProtocolError
        With ``kind`` in :data:`ERROR_KINDS`.
    """
    n = len(data)
    if n < _MIN_SIZE:
        k = min(n, len(MAGIC))
        if bytes(data[:k]) != MAGIC[:k]:
            raise ProtocolError("bad_magic", f"{n}-byte datagram does not start with {MAGIC!r}")
        raise ProtocolError("truncated", f"{n} bytes, a packet has at least {HEADER_SIZE + CRC_SIZE}")
    magic, version, mtype, flags, plen, alen, seq, t_ns = _HDR_UNPACK(data, 0)
    if magic != MAGIC:
        raise ProtocolError("bad_magic", f"magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise ProtocolError("wrong_version", f"version {version}, this end speaks {VERSION}")
    if alen != 0 and alen != AUTH_TAG_SIZE:
        raise ProtocolError("malformed", f"auth_len {alen}, must be 0 or {AUTH_TAG_SIZE}")
    expected = _MIN_SIZE + plen + alen
    if n != expected:
        if n < expected:
            raise ProtocolError("truncated", f"{n} bytes, header declares {expected}")
        raise ProtocolError("malformed", f"{n} bytes, header declares {expected} (trailing bytes)")
    end = n - CRC_SIZE - alen
    (crc,) = _CRC_UNPACK(data, end)
    calc = _crc32(data[:end])
    if crc != calc:
        raise ProtocolError("bad_checksum", f"CRC-32 0x{crc:08x}, computed 0x{calc:08x}")
    if key is not None:
        if not alen:
            raise ProtocolError("bad_auth", "no HMAC tag, but this end requires the shared secret")
        if not hmac.compare_digest(bytes(data[end + CRC_SIZE:]), _tag(key, data[:end + CRC_SIZE])):
            raise ProtocolError("bad_auth", "HMAC-SHA256 tag does not match (wrong secret or altered)")
    elif alen:
        raise ProtocolError("bad_auth", "packet carries an HMAC tag, but this end has no shared secret")
    info = _INFO.get(mtype)
    if info is None:
        raise ProtocolError("unknown_type", f"message type {mtype}")
    t, psize, allowed, pst, _ = info
    if plen != psize:
        raise ProtocolError("malformed", f"{t.name} payload is {psize} bytes, header says {plen}")
    if flags & ~allowed:
        raise ProtocolError("malformed", f"{t.name} has undefined flag bits 0x{flags:04x}")
    f = pst.unpack_from(data, HEADER_SIZE)
    if mtype == 4:  # STATE
        p0, p1, p2, a0, a1, a2 = f[3:9]
        if not (_isfinite(p0) and _isfinite(p1) and _isfinite(p2)
                and _isfinite(a0) and _isfinite(a1) and _isfinite(a2)):
            raise ProtocolError("malformed", "STATE carries a non-finite pressure")
        body = _tnew(State, (f[0:3], (p0, p1, p2), (a0, a1, a2), f[9], f[10], f[11], f[12]))
    elif mtype == 7:  # PONG
        if f[1] != 0:
            raise ProtocolError("malformed", "PONG reserved field must be 0")
        body = _tnew(Pong, (f[0], f[2]))
    elif mtype == 3:  # COMMAND
        sp = f[0:3]
        if not (_isfinite(sp[0]) and _isfinite(sp[1]) and _isfinite(sp[2])):
            raise ProtocolError("malformed", "COMMAND carries a non-finite setpoint")
        if f[6] != 0:
            raise ProtocolError("malformed", "COMMAND reserved field must be 0")
        body = _tnew(Command, (sp, f[3], f[4], f[5]))
    elif mtype == 6:  # PING
        body = _PING_BODY
    elif mtype == 1:  # HELLO
        if f[3] != 0:
            raise ProtocolError("malformed", "HELLO reserved field must be 0")
        body = Hello(f[0], f[1], f[2])
    elif mtype == 2:  # ACK
        body = Ack(*f)
        if not all(map(math.isfinite, f[4:7])):
            raise ProtocolError("malformed", "ACK carries a non-finite pressure")
        if (body.reason != AckReason.OK) != bool(flags & AckFlag.REJECTED):
            raise ProtocolError("malformed", "ACK REJECTED flag disagrees with its reason code")
    else:  # STOP
        body = Stop(f[0], f[1])
    return _tnew(Packet, (t, flags, seq, t_ns, body))


_isfinite = math.isfinite
_PING_BODY = Ping()


# --- sequence numbers ------------------------------------------------------------------------


def seq_diff(a: int, b: int) -> int:
    """Signed distance ``a - b`` between two uint32 sequence numbers (serial arithmetic).

    Returns a value in [-2**31, 2**31): positive when ``a`` is newer than ``b``, so that the
    wrap from 0xFFFFFFFF to 0 counts as +1.
    """
    return ((a - b + (1 << 31)) & _SEQ_MASK) - (1 << 31)


def seq_next(seq: int) -> int:
    """The uint32 sequence number after ``seq`` (wraps to 0)."""
    return (seq + 1) & _SEQ_MASK


NEW, DUPLICATE, STALE = 0, 1, 2


class SeqTracker:
    """Classify the sequence numbers of one packet stream.

    The first packet after :meth:`reset` is accepted whatever its number (sessions may start
    anywhere). After that, relative to the newest accepted packet, a packet is NEW if newer by
    at most ``window`` (a gap of g counts g - 1 lost packets), DUPLICATE if equal and STALE
    (reordered, arriving after a newer one) if older by at most ``window``. A packet further
    away, either way, is OUT_OF_WINDOW and dropped -- unless it directly follows the previous
    out-of-window packet, in which case the stream resynchronises there (counted in
    ``resyncs``; it is NEW). So one wild sequence number (a forged or corrupted packet, a huge
    forward jump) cannot lock the real stream out, and a sender that really restarted its
    numbering is followed after two packets. Only NEW packets should be acted upon.
    """

    __slots__ = ("last", "accepted", "lost", "duplicated", "reordered", "out_of_window", "resyncs",
                 "window", "_candidate")

    NEW = NEW
    DUPLICATE = DUPLICATE
    STALE = STALE
    OUT_OF_WINDOW = 3

    def __init__(self, window: int = SEQ_WINDOW) -> None:
        self.last: int | None = None
        self.window = int(window)
        self._candidate: int | None = None
        self.accepted = self.lost = self.duplicated = self.reordered = 0
        self.out_of_window = self.resyncs = 0

    def reset(self) -> None:
        """Forget the stream position (new session); counters are kept."""
        self.last = None
        self._candidate = None

    def classify(self, seq: int) -> int:
        """Return NEW, DUPLICATE, STALE or OUT_OF_WINDOW for ``seq``; update the counters."""
        last = self.last
        if last is None:
            self.last = seq
            self.accepted += 1
            return NEW
        d = seq_diff(seq, last)
        if 0 < d <= self.window:
            self.lost += d - 1
            self.last = seq
            self.accepted += 1
            self._candidate = None
            return NEW
        if d == 0:
            self.duplicated += 1
            return DUPLICATE
        if -self.window <= d < 0:
            self.reordered += 1
            return STALE
        cand = self._candidate
        if cand is not None and seq_diff(seq, cand) == 1:
            self.resyncs += 1
            self.last = seq
            self.accepted += 1
            self._candidate = None
            return NEW
        self._candidate = seq
        self.out_of_window += 1
        return 3


class LinkCounters:
    """Packet counters of one end of the link (plain ints, cheap to update per packet).

    ``wrong_session`` counts valid COMMAND/STOP packets from the session's address carrying
    another session id.

    Attributes
    ----------
    sent, received : int
        Datagrams sent / received (all types, valid or not).
    flooded : int
        Valid, new packets superseded before use (more than one per tick: the newest wins).
    late : int
        STATE packets whose transit exceeded the fastest seen by more than a threshold.
    unexpected : int
        Valid packets of a type this end does not accept, or from a host without a session.
    malformed : dict[str, int]
        Rejected datagrams by :class:`ProtocolError` kind.
    send_errors, rx_errors : int
        Socket errors (e.g. ICMP port unreachable on loopback when the peer is gone).
    """

    __slots__ = ("sent", "received", "flooded", "late", "unexpected", "malformed", "send_errors",
                 "rx_errors", "wrong_session")

    def __init__(self) -> None:
        self.sent = self.received = self.flooded = self.late = self.unexpected = 0
        self.wrong_session = 0
        self.send_errors = self.rx_errors = 0
        self.malformed = {k: 0 for k in ERROR_KINDS}

    def as_dict(self, tracker: SeqTracker | None = None, prefix: str = "") -> dict:
        """Flat dict of all counters (``malformed_<kind>`` and the tracker's counters)."""
        d = {
            "sent": self.sent,
            "received": self.received,
            "flooded": self.flooded,
            "late": self.late,
            "unexpected": self.unexpected,
            "wrong_session": self.wrong_session,
            "send_errors": self.send_errors,
            "rx_errors": self.rx_errors,
            "malformed": sum(self.malformed.values()),
        }
        d.update({f"malformed_{k}": v for k, v in self.malformed.items()})
        if tracker is not None:
            d.update(
                accepted=tracker.accepted,
                lost=tracker.lost,
                duplicated=tracker.duplicated,
                reordered=tracker.reordered,
                out_of_window=tracker.out_of_window,
                resyncs=tracker.resyncs,
            )
        return {prefix + k: v for k, v in d.items()}
