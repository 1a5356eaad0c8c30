"""Validated click option types shared by the commands (one place for every range).

Each type turns a bad value into a click usage error that names the option ("Invalid value
for '--duration': ..."), before any work starts: NaN and infinity are refused everywhere, and
each range says why it is what it is. The bounds that are not physical limits of the paper's
rig are chosen (documented as such in the help texts).
"""

from __future__ import annotations

import math

import click

from ..limits import MAX_DURATION_S, MAX_EXCITE_SAMPLES, TRANSIENT_S

__all__ = ["FiniteFloat", "SEED", "DURATION", "EXCITE_DURATION", "RATE", "PAYLOAD", "OMEGA",
           "SPREAD", "PLANT_DT", "TRANSIENT_S", "MAX_DURATION_S", "MAX_EXCITE_SAMPLES",
           "DURATION_HELP", "out_dir_option_check", "engine_error", "progress", "check_duration",
           "load_rig_option"]



class FiniteFloat(click.ParamType):
    """A finite float within ``[lo, hi]`` (ends open when asked), with a reason in the error.

    Parameters
    ----------
    lo, hi : float, optional
        Bounds (None: unbounded on that side; the value must still be finite).
    lo_open, hi_open : bool
        Exclude the bound itself.
    unit : str
        Unit shown in the error, e.g. ``"s"``.
    why : str
        Short reason for the range, appended to the error.
    """

    name = "float"

    def __init__(self, lo: float | None = None, hi: float | None = None, *,
                 lo_open: bool = False, hi_open: bool = False, unit: str = "", why: str = ""):
        self.lo, self.hi, self.lo_open, self.hi_open = lo, hi, lo_open, hi_open
        self.unit, self.why = unit, why

    def _range_text(self) -> str:
        u = f" {self.unit}" if self.unit else ""
        if self.lo is not None and self.hi is not None:
            return (f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}"
                    f"{')' if self.hi_open else ']'}{u}")
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}{u}"
        if self.hi is not None:
            return f"{'<' if self.hi_open else '<='} {self.hi:g}{u}"
        return "finite"

    def convert(self, value, param, ctx):
        if isinstance(value, float) and math.isfinite(value) and self._inside(value):
            return value
        try:
            x = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(x):
            self.fail(f"{value!r} is not a finite number (need {self._range_text()})", param, ctx)
        if not self._inside(x):
            self.fail(f"{x:g} is outside {self._range_text()}"
                      + (f": {self.why}" if self.why else ""), param, ctx)
        return x

    def _inside(self, x: float) -> bool:
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        if self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi):
            return False
        return True

    def __repr__(self) -> str:
        return f"FiniteFloat({self._range_text()})"


#: seeds: numpy's SeedSequence takes non-negative integers; 32 bits keeps them portable
SEED = click.IntRange(0, 2**32 - 1)

#: simulated run length of `paper`, `track`, `robustness`, `calibrate`
DURATION = FiniteFloat(TRANSIENT_S, MAX_DURATION_S, lo_open=True, unit="s",
                       why=f"it must exceed the {TRANSIENT_S:g} s transient (2 s start-up ramp "
                           "+ 1 s settling) that the error statistics leave out, and a "
                           f"simulated run is at most {MAX_DURATION_S:g} s")

DURATION_HELP = (f"Simulated seconds per run: more than the {TRANSIENT_S:g} s transient (2 s "
                 "start-up ramp + 1 s settling) the error statistics leave out, at most "
                 f"{MAX_DURATION_S:g} s.")

#: length of an excitation programme
EXCITE_DURATION = FiniteFloat(0.0, MAX_DURATION_S, lo_open=True, unit="s",
                              why=f"an excitation log is at most {MAX_DURATION_S:g} s")

#: loop / log rates [Hz] (the rig server's range)
RATE = FiniteFloat(1.0, 10000.0, unit="Hz", why="the rig loop's range")

#: payload mass [kg] (a chosen bound: 4 times the paper's heaviest payload, 0.5 kg)
PAYLOAD = FiniteFloat(0.0, 2.0, unit="kg",
                      why="a chosen bound, 4 times the paper's heaviest payload (0.5 kg)")

#: circle speed [rad/s] (chosen upper bound: far beyond what the regulators' lag can follow)
OMEGA = FiniteFloat(0.0, 50.0, lo_open=True, unit="rad/s",
                    why="the circle needs a positive speed (the paper's are 1 and 3 rad/s)")

#: relative half-width of the robustness parameter factors
SPREAD = FiniteFloat(0.0, 0.9, unit="", why="factors 1 +- spread must stay positive")

#: RK4 step of the served simulated plant [s]. Measured: paper-rig with a loose 0.5 kg payload
#: and a switching command diverges within 2 s from dt = 2.5 ms on (runs at 2 ms).
PLANT_DT = FiniteFloat(1e-6, 2e-3, unit="s",
                       why="longer steps leave the stiff string and regulator dynamics "
                           "unresolved (RK4 diverges from 2.5 ms on paper-rig)")


def out_dir_option_check(path, hint: str = "--out", *, replace: bool = True) -> None:
    """Refuse an output folder that cannot be created or written, before any work starts.

    With `replace` (the folder will be replaced as a whole) it must also be new, empty or a
    softarm output folder (`softarm.io.outputs.check_out_dir`).

    Raises
    ------
    click.BadParameter
        Naming `hint`, if `path` is an existing file, lies under a file, or is not writable.
    """
    from softarm.io.outputs import check_out_dir

    try:
        check_out_dir(path, replace=replace)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint=hint) from None


def engine_error(exc: Exception, scheduler: "str | None") -> click.ClickException:
    """A sweep-engine failure as a one-line error: the [sweep] extra missing, or a cluster
    that cannot be reached or started, or a batch that failed (`softarm.experiments.sweep.EngineError`)."""
    if isinstance(exc, ImportError):
        return click.ClickException("the sweep engine needs the [sweep] extra "
                                    f"(pip install 'softarm[sweep]'): {exc}")
    return click.ClickException(f"sweep engine ({scheduler or 'the local cluster'}): {exc}")


def progress():
    """The commands' rich progress bar (description, bar, done/total, elapsed)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), transient=False)


def check_duration(duration: float) -> None:
    """For commands that take ``--duration`` as a plain float: the `DURATION` range.

    Raises
    ------
    click.BadParameter
        Naming ``--duration``, if it is not finite or outside (`TRANSIENT_S`, `MAX_DURATION_S`].
    """
    if not (math.isfinite(duration) and TRANSIENT_S < duration <= MAX_DURATION_S):
        raise click.BadParameter(
            f"must exceed the {TRANSIENT_S:g} s transient (2 s start-up ramp + 1 s settling) "
            f"that the error statistics leave out, and be at most {MAX_DURATION_S:g} s "
            f"(got {duration:g})", param_hint="--duration")


def load_rig_option(value, hint: str = "--rig"):
    """`softarm.twin.plant.load_rig` of an option's value; a bad file or name is a usage error
    naming `hint`."""
    from softarm.twin.plant import load_rig
    try:
        return load_rig(value)
    except (OSError, ValueError) as exc:
        raise click.BadParameter(str(exc), param_hint=hint) from None


#: ``--log-precision`` of the commands that write run logs (docs/log-format.md, "Precision")
LOG_PRECISION_OPTION = click.option(
    "--log-precision", "log_precision", type=click.Choice(["float32", "float64"]),
    default=None, show_default="float32 for Parquet, float64 for CSV",
    help="Storage type of the run logs' float columns but t (t stays float64, counts "
         "integers). float32 is ~1000x finer than the rig's encoder and pressure sensor "
         "resolve; the tables and metrics come from the float64 run either way. CSV is "
         "always float64.")


def log_precision_check(log_format: str, log_precision: "str | None") -> str:
    """The run logs' precision (`softarm.io.logs.study_log_precision`), or a usage error
    naming the options when float32 is asked of CSV."""
    from softarm.io.logs import study_log_precision

    try:
        return study_log_precision(log_format, log_precision)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
