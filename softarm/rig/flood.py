"""How fast the rig vents when its host goes silent during a datagram flood (``softarm bench``).

A rig server (:class:`~softarm.rig.server.LoopbackPlant`, 1 kHz, own process) is armed by a
:class:`~softarm.rig.udp.UdpRig` with a 5 ms watchdog. The host sends its last COMMAND and at
once releases a flooder (another process, another loopback port) that sends N valid-looking
COMMAND datagrams to the rig's port as fast as it can. The host then reads STATEs until one
reports WATCHDOG_TRIPPED: the **vent latency** is the time from the last COMMAND sent to the
reception of that STATE (host clock). Without a flood it is the watchdog plus up to one tick;
the target under a flood is within the watchdog plus two ticks.

Excess traffic is counted from the server's own statistics: datagrams read and dropped as
foreign (``unexpected``), datagrams the kernel dropped because the (small) socket queue was
full (``kernel_drops``, Linux), and the waits whose read budget ran out.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import numpy as np

from . import protocol as P
from .base import Status

__all__ = ["FLOOD_UNITS", "vent_latency_trial", "bench_flood_vent"]

#: units of the :func:`bench_flood_vent` figures, for ``softarm bench``'s table
FLOOD_UNITS = {
    "rig_flood_datagrams": "datagrams per flood (valid COMMANDs from another loopback port)",
    "rig_flood_trials": "floods (one fresh server each)",
    "rig_flood_vent_median_ms": "ms, last COMMAND sent -> STATE with WATCHDOG_TRIPPED received, median under the flood",
    "rig_flood_vent_max_ms": "ms, same, worst trial",
    "rig_flood_vent_target_ms": "ms, target: watchdog + 2 ticks",
    "rig_vent_no_flood_ms": "ms, the same vent latency without a flood",
    "rig_flood_read_foreign": "flood datagrams read and dropped undecoded (foreign address; median per trial)",
    "rig_flood_kernel_drops": "flood datagrams the kernel dropped at the full socket queue (median per trial)",
    "rig_flood_budget_exhausted": "server waits whose per-tick read budget ran out (median per trial)",
    "rig_flood_missed_ticks": "rig ticks missed during the trial (median)",
    "rig_flood_fifo_vent_median_ms": "ms, vent latency under the flood with the server under SCHED_FIFO, median",
    "rig_flood_fifo_vent_max_ms": "ms, same, worst trial",
    "rig_flood_fifo_missed_ticks": "rig ticks missed during the SCHED_FIFO trial (median)",
    "rig_flood_fifo_granted": "whether the OS granted SCHED_FIFO to the server thread (else NaN figures)",
}

_FLOODER = r"""
import socket, sys, time
host, port, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
from softarm.rig import protocol as P
pkt = P.encode_command(1, 1, (4e5, 4e5, 4e5), flags=int(P.CommandFlag.ARM), session=1)
s = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
s.setblocking(True)
print("READY", flush=True)
sys.stdin.readline()
t0 = time.perf_counter()
sent = errors = 0
for _ in range(n):
    try:
        s.sendto(pkt, (host, port))
        sent += 1
    except OSError:
        errors += 1
print("DONE", sent, errors, time.perf_counter() - t0, flush=True)
"""


def _flooder(host: str, port: int, n: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    proc = subprocess.Popen([sys.executable, "-c", _FLOODER, host, str(port), str(n)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline()
    if not line.startswith("READY"):
        proc.kill()
        raise RuntimeError(f"flooder did not start: {line!r}")
    return proc


def vent_latency_trial(n_flood: int = 50_000, *, watchdog_s: float = 0.005, rate_hz: float = 1000.0,
                       timeout_s: float = 2.0, realtime: bool = False) -> dict:
    """One trial on a fresh server: arm, go silent, flood (if ``n_flood``), time the vent.

    Returns
    -------
    dict
        ``vent_ms`` (NaN if no trip was seen within ``timeout_s``), the server's ``stats()``
        after the flood (``cmd_unexpected``, ``kernel_drops``, ``rx_budget_exhausted``,
        ``missed_ticks``, ...) under ``server``, and the flooder's ``sent``.
    """
    from .server import LoopbackPlant, spawn_server
    from .udp import UdpRig

    proc = spawn_server(LoopbackPlant, rate_hz=rate_hz, realtime=realtime)
    flood = _flooder(proc.host, proc.port, n_flood) if n_flood else None
    vent_ms = math.nan
    sent = 0
    try:
        with UdpRig(proc.url, rate_hz=rate_hz, watchdog_s=watchdog_s) as rig:
            rig.arm()
            end = time.perf_counter() + 0.05
            while time.perf_counter() < end:
                rig.read(2.0 / rate_hz)
                rig.write([2e4, 2e4, 2e4])
            rig.arm()  # clears a trip the warm-up may have caused on a loaded machine
            t_last = time.perf_counter_ns()
            last_seq = rig._cmd_seq
            rig.write([2e4, 2e4, 2e4])  # the host's last word, then silence
            if flood is not None:
                flood.stdin.write("go\n")
                flood.stdin.flush()
            deadline = t_last + int(timeout_s * 1e9)
            while time.perf_counter_ns() < deadline:
                s = rig.read(0.01)
                # a trip reported after the last command was applied (or lost on the way)
                if (s.fresh and s.status & Status.WATCHDOG_TRIPPED
                        and P.seq_diff(s.cmd_seq, last_seq) >= -1):
                    vent_ms = (s.rx_t * 1e9 - t_last) * 1e-6
                    break
            rig.arm()  # leave the server in a clean state before closing
    finally:
        if flood is not None:
            try:
                out, _ = flood.communicate(timeout=30)
                for line in out.splitlines():
                    if line.startswith("DONE"):
                        sent = int(line.split()[1])
            except subprocess.TimeoutExpired:
                flood.kill()
        time.sleep(0.05)  # let the server read what is still queued
        stats = proc.stop()
    return {"vent_ms": vent_ms, "server": stats, "sent": sent}


def bench_flood_vent(quick: bool = False, *, n_flood: int = 50_000, trials: int | None = None,
                     watchdog_s: float = 0.005, rate_hz: float = 1000.0) -> dict:
    """Vent latency under a flood (median over ``trials``, default 3; 2 when quick), with the
    server at normal priority and under SCHED_FIFO (when the OS grants it).

    Returns
    -------
    dict
        Figures named as in :data:`FLOOD_UNITS`.
    """
    k = trials if trials is not None else (2 if quick else 3)
    base = vent_latency_trial(0, watchdog_s=watchdog_s, rate_hz=rate_hz)
    runs = [vent_latency_trial(n_flood, watchdog_s=watchdog_s, rate_hz=rate_hz) for _ in range(k)]
    v = np.array([r["vent_ms"] for r in runs])
    # the same with the server thread under SCHED_FIFO (`softarm rig serve --realtime`), which
    # keeps other processes (the flooder among them) from preempting its ticks
    fifo = [vent_latency_trial(n_flood, watchdog_s=watchdog_s, rate_hz=rate_hz, realtime=True)
            for _ in range(k)]
    granted = all(r["server"].get("realtime", "").startswith("SCHED_FIFO granted") for r in fifo)
    vf = np.array([r["vent_ms"] for r in fifo]) if granted else np.full(k, math.nan)

    def med(key, rs=runs):
        vals = [r["server"].get(key) for r in rs]
        vals = [x for x in vals if isinstance(x, (int, float))]
        return float(np.median(vals)) if vals else math.nan

    return {
        "rig_flood_fifo_vent_median_ms": float(np.nanmedian(vf)) if np.isfinite(vf).any() else math.nan,
        "rig_flood_fifo_vent_max_ms": float(np.max(vf)),
        "rig_flood_fifo_missed_ticks": med("missed_ticks", fifo) if granted else math.nan,
        "rig_flood_fifo_granted": granted,
        "rig_flood_datagrams": n_flood,
        "rig_flood_trials": k,
        "rig_flood_vent_median_ms": float(np.nanmedian(v)) if np.isfinite(v).any() else math.nan,
        "rig_flood_vent_max_ms": float(np.max(v)),  # NaN if a trial saw no vent at all
        "rig_flood_vent_target_ms": 1e3 * (watchdog_s + 2.0 / rate_hz),
        "rig_vent_no_flood_ms": base["vent_ms"],
        "rig_flood_read_foreign": med("cmd_unexpected"),
        "rig_flood_kernel_drops": med("kernel_drops"),
        "rig_flood_budget_exhausted": med("rx_budget_exhausted"),
        "rig_flood_missed_ticks": med("missed_ticks"),
    }


if __name__ == "__main__":  # python -m softarm.rig.flood [N] [TRIALS]
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 50_000
    k = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    for key, val in bench_flood_vent(n_flood=n, trials=k).items():
        print(f"{key:32s} {val}")
