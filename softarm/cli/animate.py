"""``softarm animate``: a video of a run, the arm drawn from its logged elongations."""

from __future__ import annotations

import time
from pathlib import Path

import click

__all__ = ["animate"]


@click.command("animate")
@click.argument("log", metavar="LOG")
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="Output file, .mp4 (H.264 through imageio-ffmpeg) or .gif (Pillow) "
                   "[default: LOG.mp4 next to the log].")
@click.option("--speed", default=1.0, show_default=True,
              type=click.FloatRange(min=0.0, min_open=True),
              help="Run seconds per video second (1 = real time, 0.5 = slow motion).")
@click.option("--fps", default=None, type=click.FloatRange(0.0, 120.0, min_open=True),
              help="Frames per second [default: 30 for MP4, 20 for GIF].")
@click.option("--width", default=None, type=click.IntRange(min=320),
              help="Frame width in pixels, even; the height is 9/16 of it "
                   "[default: 1280 for MP4, 800 for GIF].")
@click.option("--start", default=None, type=float, help="First run time shown [s].")
@click.option("--end", default=None, type=float, help="Last run time shown [s].")
@click.option("--rig", "rig_spec", default=None,
              help="Rig preset or TOML file whose arm is drawn [default: the log's "
                   "metadata, else paper-rig].")
def animate(log, out, speed, fps, width, start, end, rig_spec):
    """Animate a run log: backbone, disks, actuators, payload, desired path and tip trail.

    LOG is any log in the experiment-log format, CSV or Parquet (``softarm track --out DIR``
    writes DIR/runs/LABEL.parquet, or LABEL.csv with --log-format csv; rig runs write one
    too). The arm is drawn by forward kinematics of
    the logged elongations q; the time and the current errors are shown.
    """
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    from softarm.io.animate import SUFFIXES, AnimationError, animate as run_animation

    p = Path(log)
    if out is None:
        from softarm.io.logs import log_stem

        out = p.parent / f"{log_stem(p)}.mp4"
    if Path(out).suffix.lower() not in SUFFIXES:
        raise click.BadParameter(f"{out}: the output must end in .mp4 or .gif",
                                 param_hint="--out")
    if width is not None and width % 2:
        raise click.BadParameter(f"must be even (got {width})", param_hint="--width")
    console = Console(stderr=True)
    t0 = time.perf_counter()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console,
                  transient=False) as bar:
        task = bar.add_task("reading the log", total=None)

        def progress(done, total):
            bar.update(task, description="rendering frames", completed=done, total=total)

        try:
            info = run_animation(p, out, speed=speed, fps=fps, width=width, start=start,
                                 end=end, rig=rig_spec, progress=progress)
        except AnimationError as exc:
            raise click.ClickException(str(exc)) from None
        except OSError as exc:   # an output folder that cannot be written, a full disk
            raise click.ClickException(f"cannot write {out}: {exc}") from None
    wall = time.perf_counter() - t0
    click.echo(f"wrote {info.path} ({info.frames} frames, {info.size[0]}x{info.size[1]}, "
               f"{info.fps:g} fps, {info.run_seconds:.1f} s of run at {info.speed:g}x) in "
               f"{wall:.1f} s")
