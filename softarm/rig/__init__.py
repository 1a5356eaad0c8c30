"""Rig I/O: the rig interface, the UDP protocol, the rig-side server and the real-time loop.

See ``docs/rig-protocol.md`` for the wire format.
"""

from .base import (
    P_MAX_PA,
    P_MIN_PA,
    SAFE_PRESSURE_PA,
    AbstractRig,
    RigError,
    RigStopped,
    RigTimeout,
    Sample,
    Status,
    clamp_setpoints,
)
from .loop import (
    STOP_REASONS,
    ElongationFromCounts,
    HoldPolicy,
    LoopResult,
    StopConditions,
    bench_loop,
    run_loop,
)
from .protocol import ProtocolError
from .server import LoopbackPlant, RigProcess, RigServer, serve, spawn_server
from .udp import UdpRig, bench_round_trip

__all__ = [
    "P_MAX_PA",
    "P_MIN_PA",
    "SAFE_PRESSURE_PA",
    "AbstractRig",
    "RigError",
    "RigStopped",
    "RigTimeout",
    "Sample",
    "Status",
    "clamp_setpoints",
    "STOP_REASONS",
    "ElongationFromCounts",
    "HoldPolicy",
    "LoopResult",
    "StopConditions",
    "bench_loop",
    "run_loop",
    "ProtocolError",
    "LoopbackPlant",
    "RigProcess",
    "RigServer",
    "serve",
    "spawn_server",
    "UdpRig",
    "bench_round_trip",
]
