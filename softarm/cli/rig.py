"""``softarm rig serve`` and ``softarm run``: the simulated rig as a UDP server, and a tracking
experiment on any rig that speaks ``docs/rig-protocol.md``.

``softarm`` lists both (``softarm rig serve``, ``softarm run``); for scripts the same commands
also run as ``python -m softarm.cli.rig rig serve ...`` and ``python -m
softarm.cli.rig run ...``.
"""

from __future__ import annotations

import sys

import click

from ._options import OMEGA, PAYLOAD, PLANT_DT, RATE, SEED, FiniteFloat, out_dir_option_check

__all__ = ["rig", "serve", "run", "cli"]


def _payload(payload_kg: float, loose: bool):
    from ..api import _payload as payload_of
    return payload_of(payload_kg, loose)


#: the rig server's watchdog range [s] (softarm.rig.server: 1 ms .. 10 s, and >= 2 tick periods)
_WATCHDOG_RANGE_S = (1e-3, 10.0)


def _check_watchdog(watchdog_s, rate_hz: float) -> float:
    """``--watchdog`` as a float within the rig's range, or a click error naming ``--watchdog``."""
    lo, hi = max(_WATCHDOG_RANGE_S[0], 2.0 / rate_hz), _WATCHDOG_RANGE_S[1]
    w = float(watchdog_s)
    if not (lo <= w <= hi):  # also refuses NaN (every comparison is False)
        raise click.BadParameter(
            f"{watchdog_s!r} s is outside {lo:g} .. {hi:g} s (at least two tick periods at "
            f"{rate_hz:g} Hz and 1 ms, at most 10 s; 0 does not mean 'default')",
            param_hint="--watchdog")
    return w


def _secret(path):
    """The shared secret from ``--secret-file`` or $SOFTARM_RIG_SECRET (None if neither)."""
    from ..rig.server import read_secret

    try:
        return read_secret(path)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--secret-file") from None


_SECRET_HELP = ("File holding the shared secret (>= 16 bytes) that authenticates every datagram "
                "(HMAC-SHA256); default $SOFTARM_RIG_SECRET. Required for a non-loopback --host. "
                "Both ends need the same one.")

_REALTIME_HELP = ("Opt in to SCHED_FIFO and mlockall (need CAP_SYS_NICE / CAP_IPC_LOCK or "
                  "`ulimit -r/-l`); one line says what the OS granted. Off by default.")


@click.group("rig")
def rig() -> None:
    """The rig side: serve a (simulated) rig over UDP (docs/rig-howto.md)."""


@rig.command("serve")
@click.option("--sim", is_flag=True,
              help="Serve the simulated rig (the only plant built in; a real rig runs firmware "
                   "that speaks docs/rig-protocol.md).")
@click.option("--preset", default=None, help="Rig preset: paper-rig (default) or nominal.")
@click.option("--rig", "rig_file", default=None, type=click.Path(dir_okay=False),
              help="Rig TOML file (values over paper-rig); instead of --preset.")
@click.option("--payload", "payload_kg", default=0.0, show_default=True,
              type=PAYLOAD, help="Payload hanging from the end plate [kg] (0 .. 2).")
@click.option("--loose/--rigid", default=True, show_default=True,
              help="Loosely attached (swinging) or rigid payload.")
@click.option("--port", default=47000, show_default=True, type=click.IntRange(0, 65535),
              help="UDP port (0: any free port; the URL is printed).")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to bind (non-loopback needs --allow-remote).")
@click.option("--allow-remote", is_flag=True,
              help="Kept for old scripts: a non-loopback --host needs --secret-file in any case.")
@click.option("--secret-file", "secret_file", default=None, type=click.Path(dir_okay=False),
              help=_SECRET_HELP)
@click.option("--rate", "rate_hz", default=1000.0, show_default=True,
              type=RATE, help="Default tick rate [Hz] (1 .. 10000; a host may ask for another).")
@click.option("--watchdog", "watchdog_s", default=0.05, show_default=True, type=float,
              help="Default watchdog [s]: longest gap between commands before venting "
                   "(1 ms .. 10 s, and at least two tick periods).")
@click.option("--seed", default=0, show_default=True, type=SEED,
              help="Seeds the sensor noise and the loose payload's initial swing.")
@click.option("--dt", "dt", default=1e-3, show_default=True, type=PLANT_DT,
              help="RK4 step of the simulated plant [s] (1 µs .. 2 ms, at most one tick period).")
@click.option("--realtime/--no-realtime", default=False, show_default=True,
              help=_REALTIME_HELP)
@click.option("--cpu", default=None, type=click.IntRange(min=0),
              help="Pin the server to this CPU (keep it apart from the host loop's).")
def serve(*, sim, preset, rig_file, payload_kg, loose, port, host, allow_remote, secret_file,
          rate_hz, watchdog_s, seed, dt, realtime, cpu):
    """Serve a rig over UDP until Ctrl-C or SIGTERM; prints its URL first.

    The payload lives here, on the rig: give `softarm run` the same --payload and
    --loose/--rigid (the protocol cannot report it; it only labels the run there).
    """
    from softarm.twin.plant import load_rig
    from ..rig.server import serve as serve_plant
    from ..rig.sim_plant import SimPlant

    if not sim:
        raise click.UsageError(
            "only the simulated rig is built in: pass --sim. A real rig runs its own server "
            "(firmware speaking docs/rig-protocol.md, see docs/rig-howto.md).")
    if preset is not None and rig_file is not None:
        raise click.UsageError("give either --preset or --rig, not both")
    watchdog_s = _check_watchdog(watchdog_s, rate_hz)
    if dt > 1.0 / rate_hz * (1 + 1e-9):
        raise click.BadParameter(f"{dt:g} s is longer than the tick period 1/{rate_hz:g} Hz: the "
                                 "plant must step at least once per tick", param_hint="--dt")
    secret = _secret(secret_file)
    from ..rig.server import _is_loopback

    if secret is None and not _is_loopback(host):
        raise click.BadParameter(
            f"{host!r} is not a loopback address: a shared secret is required (--secret-file "
            "PATH or $SOFTARM_RIG_SECRET), or anyone on that network could drive the regulators",
            param_hint="--host")
    spec = rig_file if rig_file is not None else (preset or "paper-rig")
    try:
        model = load_rig(spec)
    except (OSError, ValueError) as exc:
        raise click.BadParameter(str(exc), param_hint="--rig" if rig_file else "--preset") from None
    try:
        plant = SimPlant(model, _payload(payload_kg, loose), seed=seed, dt=dt)
    except (ValueError, RuntimeError) as exc:  # no equilibrium, or diverged in the warm-up
        raise click.ClickException(
            f"cannot serve rig {spec!r} with --payload {payload_kg:g} --dt {dt:g}: {exc}") from None
    described = []

    def say(line: str) -> None:
        click.echo(line)
        if not described:  # right after the URL line, which scripts read first
            described.append(True)
            click.echo(f"softarm rig: {plant.describe()}")
            if cpu is not None:
                click.echo(f"softarm rig: pinned to CPU {cpu}")
            if payload_kg > 0:
                click.echo(f"softarm rig: label runs with: softarm run --payload {payload_kg:g} "
                           f"--{'loose' if loose else 'rigid'}")

    if cpu is not None:
        _pin(cpu)
    try:
        stats = serve_plant(plant, port=port, host=host, rate_hz=rate_hz, watchdog_s=watchdog_s,
                            realtime=realtime, allow_remote=allow_remote, secret=secret,
                            print_fn=say)
    except (OSError, ValueError) as exc:
        raise click.ClickException(f"cannot serve on {host}:{port}: {exc}") from None
    if stats.get("faults"):  # the protocol carries only the FAULT bit: say why here
        click.echo(f"softarm rig: {stats['faults']} faulted ticks; last fault: {stats['last_fault']}")


@click.command("run")
@click.option("--rig", "url", required=True, metavar="udp://HOST:PORT",
              help="URL of the rig server (as printed by `softarm rig serve`).")
@click.option("--controller", type=click.Choice(["ap", "pdfl"], case_sensitive=False),
              default="ap", show_default=True)
@click.option("--omega", default=1.0, show_default=True, type=OMEGA,
              help="Circle speed [rad/s] (> 0, at most 50).")
@click.option("--payload", "payload_kg", default=0.0, show_default=True,
              type=PAYLOAD,
              help="Payload on the rig [kg]: labels the run only; must match the rig's.")
@click.option("--loose/--rigid", default=True, show_default=True,
              help="How the rig's payload is attached (label only).")
@click.option("--duration", default=20.0, show_default=True,
              type=FiniteFloat(0.1, 3600.0, unit="s", why="a rig run is at most an hour"),
              help="Run length [s] (0.1 .. 3600).")
@click.option("--out", "out_dir", default="rig-out", show_default=True,
              type=click.Path(file_okay=False), help="Output directory.")
@click.option("--realtime/--no-realtime", default=False, show_default=True,
              help=_REALTIME_HELP)
@click.option("--model", "model", default="nominal", show_default=True,
              help="Controllers' model: preset or TOML file (e.g. an identified.toml).")
@click.option("--rig-model", "rig_model", default="paper-rig", show_default=True,
              help="The rig's sensing (encoder geometry, velocity filter): preset or TOML file.")
@click.option("--rate", "rate_hz", default=1000.0, show_default=True,
              type=RATE, help="Loop and rig rate [Hz] (1 .. 10000).")
@click.option("--ramp", default=2.0, show_default=True,
              type=FiniteFloat(0.0, 600.0, unit="s"),
              help="Smooth start onto the path [s].")
@click.option("--watchdog", "watchdog_s", default=0.05, show_default=True, type=float,
              help="Rig watchdog to request [s] (1 ms .. 10 s, and at least two tick periods).")
@click.option("--label", default=None, help="Run name [default: the paper's code, e.g. AP-L2-1].")
@click.option("--secret-file", "secret_file", default=None, type=click.Path(dir_okay=False),
              help=_SECRET_HELP)
@click.option("--cpu", default=None, type=click.IntRange(min=0),
              help="Pin the control loop to this CPU (keep it apart from the rig server's).")
def run(*, url, controller, omega, payload_kg, loose, duration, out_dir, realtime, model,
        rig_model, rate_hz, ramp, watchdog_s, label, secret_file, cpu):
    """Track the paper's circle on a rig over UDP; writes what `softarm track` writes plus timing.json.

    Stops safely (vent, disarm, log flushed) on Ctrl-C, SIGTERM, an encoder jump, an
    elongation out of range, lost rig samples, a rig fault or a diverging controller; the exit
    status is 1 then.
    """
    from ..api import load_model, rig_run
    from softarm.twin.plant import load_rig
    from softarm.model.references import Circle
    from ..rig.base import RigError

    watchdog_s = _check_watchdog(watchdog_s, rate_hz)
    secret = _secret(secret_file)
    out_dir_option_check(out_dir, replace=False)
    try:
        arm = load_model(model)
    except (OSError, ValueError) as exc:
        raise click.BadParameter(str(exc), param_hint="--model") from None
    try:
        sensing = load_rig(rig_model)
    except (OSError, ValueError) as exc:
        raise click.BadParameter(str(exc), param_hint="--rig-model") from None
    try:
        Circle(omega=omega)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--omega") from None
    try:
        result = rig_run(url, controller, omega=omega, payload_kg=payload_kg, loose=loose,
                         duration=duration, out=out_dir, model=arm, rig_model=sensing,
                         rate_hz=rate_hz, ramp=ramp, watchdog_s=watchdog_s, label=label,
                         realtime=realtime, print_fn=click.echo, cpu=cpu, secret=secret)
    except (RigError, OSError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    if not result.stable:
        click.echo(f"softarm run: {result.message}", err=True)
        sys.exit(1)


def _pin(cpu: int) -> None:
    import os

    try:
        os.sched_setaffinity(0, {cpu})
    except (AttributeError, OSError) as exc:
        raise click.BadParameter(f"cannot pin to CPU {cpu}: {exc}", param_hint="--cpu") from None


@click.group("softarm")
def cli() -> None:
    """Stand-alone entry point (``python -m softarm.cli.rig``): ``rig serve`` and ``run``."""


cli.add_command(rig)
cli.add_command(run)

if __name__ == "__main__":  # pragma: no cover
    sys.exit(cli())
