"""One result type for every time response of the package: `TimeResponse`.

A time response is what a run leaves: a time base ``t`` (N,) [s], *named signals* sampled on
it (each an (N,) or (N, k) array with a unit, a description and names for its k components),
metadata, and how the run ended (``stable``, ``reason``, ``t_stop``, ``message``). The idea is
python-control's ``TimeResponseData``: one class, signals by name, ``to_pandas()``, ``plot()``.

Every signal the package logs is described once, in :data:`SIGNALS` (name -> `Signal`: unit,
description, default component names, whether only a simulator knows it). A result holds only
the signals its source has: a run recorded on a rig has no truth (``q``, ``tip_true``, ...),
and asking for one raises `MissingSignalError` naming the signal and listing those there are,
instead of handing back NaN::

    >>> res["q_meas"]            # by name; res.q_meas works too
    >>> "tip_true" in res        # False for a rig run
    >>> res.unit("p_cmd")        # 'Pa'
    >>> res.to_pandas().attrs["units"]["p_cmd_1"]   # 'Pa'

The domain results are subclasses that add conveniences only: `softarm.twin.simulation.
TrackingResult` and `~softarm.twin.simulation.OpenLoopResult`, `softarm.rig.experiment.
RigTrackingResult` and `softarm.experiments.multisection_study.MSResult`.

This module imports numpy only (pandas and matplotlib when their methods run), so every layer
of the package may use it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import numpy as np

__all__ = ["Signal", "SIGNALS", "TimeResponse", "MissingSignalError", "ACTUATORS", "AXES",
           "json_default"]

#: component names of a per-actuator signal of one section (the log format's ``_1.._3``)
ACTUATORS = ("1", "2", "3")
#: component names of a position in the base frame (as the tracking logs name them: 1..3 =
#: x, y, z)
AXES = ("1", "2", "3")


@dataclass(frozen=True)
class Signal:
    """What one named signal is: its unit, meaning and components.

    Attributes
    ----------
    name : str
    unit : str
        SI unit of every component ("" for a dimensionless count or flag; "mixed" when the
        components differ, as a controller's state does).
    description : str
        One line, what the values are.
    components : tuple of str
        Default names of the columns of an (N, k) signal; () for an (N,) signal. A result may
        give others (an N-section arm's ``s<j>_<i>``, a controller's state names).
    truth : bool
        Known only to a simulator (the plant's state): a rig run does not have it.
    prefixed : bool
        Table columns are ``<name>_<component>`` (True) or the component names alone.
    """

    name: str
    unit: str
    description: str
    components: tuple = ACTUATORS
    truth: bool = False
    prefixed: bool = True

    def __str__(self) -> str:
        unit = f" [{self.unit}]" if self.unit else ""
        return f"{self.name}{unit}: {self.description}"


def _registry(*signals: Signal) -> Mapping[str, Signal]:
    return MappingProxyType({s.name: s for s in signals})


#: every signal the package's results carry, by name (the one place their units are written)
SIGNALS: Mapping[str, Signal] = _registry(
    Signal("t", "s", "time of the control tick (t_k = k dt)", ()),
    # the truth: the plant's state, known to a simulator only
    Signal("q", "m", "true actuator elongations (plant state)", truth=True),
    Signal("qd", "m/s", "true elongation rates (plant state)", truth=True),
    Signal("h", "N", "Bouc-Wen hysteresis forces (plant state)", truth=True),
    Signal("p", "Pa", "true actuator pressures (plant state)", truth=True),
    Signal("payload_pos", "m", "payload position, base frame (plant state)", AXES, truth=True),
    Signal("tip_true", "m", "tip position: FK of the true q on the rig's arm", AXES, truth=True),
    # what the host saw and did
    Signal("q_meas", "m", "elongations the controller saw (compensated encoder readings)"),
    Signal("qd_meas", "m/s", "elongation rates the controller saw (filtered difference)"),
    Signal("counts", "count", "string-encoder counts"),
    Signal("p_meas", "Pa", "regulator pressure readings"),
    Signal("tau", "N", "actuator forces the controller commanded"),
    Signal("p_cmd", "Pa", "commanded pressures (after the realisable-range clamp)"),
    Signal("p_set", "Pa", "regulator setpoints applied (after DAC quantisation / rig clamp)"),
    Signal("saturated", "", "actuators whose command was clamped in the tick", ()),
    Signal("ctrl_state", "mixed", "controller state after the tick's update (the forces of "
           "tick k used row k - 1)", (), prefixed=False),
    # the reference
    Signal("q_ref", "m", "reference elongations (IK of the task-space path)"),
    Signal("qd_ref", "m/s", "reference elongation rates"),
    Signal("p_ref", "m", "task-space reference: desired tip position, base frame", AXES),
    Signal("tip_meas", "m", "tip position: FK of q_meas on the controller's model (as the "
           "paper reports)", AXES),
)


class MissingSignalError(KeyError, AttributeError):
    """A signal the result does not have (a `KeyError` and an `AttributeError`, so that both
    ``res["q"]`` and ``getattr(res, "q", None)`` behave as a mapping and an object should)."""

    def __init__(self, message: str, name: str = ""):
        super().__init__(message)
        self.signal = name

    def __str__(self) -> str:     # KeyError would print the message's repr
        return str(self.args[0])


def json_default(o):
    """`json.dumps` default for results' metadata: numpy arrays and scalars as their values,
    tuples as lists, anything else as its text (softarm's one copy)."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    return str(o)


class TimeResponse:
    """Named signals on one time base, with units, metadata and how the run ended.

    Parameters
    ----------
    t : (N,) float
        Sample times [s].
    signals : mapping of str to array
        Each an (N,) or (N, k) array. Names from :data:`SIGNALS`, or described in
        `registry`. Only what the source has: an absent signal is absent, never NaN-filled.
    meta : dict, optional
        Anything JSON-able that describes the run (``label``, ``dt`` [s], ``rig``, ...).
    status : int
        0 when the run went to its planned end; otherwise a code of the run's source.
    reason : str
        Why it stopped early ("" when status is 0).
    t_stop : float, optional
        When it stopped early [s] (None when status is 0).
    components : mapping of str to tuple of str, optional
        Component names that differ from the registry's default.
    registry : mapping of str to Signal, optional
        Signals beyond :data:`SIGNALS` (or other descriptions of the same names).

    Raises
    ------
    ValueError
        A signal not described anywhere, one whose length is not N, or component names that
        do not match its columns.
    """

    #: printed for a finished run, and the word before the reason of a stopped one
    _done_text = "completed"
    _stop_word = "stopped"

    def __init__(self, t, signals: Mapping[str, np.ndarray], *, meta: dict | None = None,
                 status: int = 0, reason: str = "", t_stop: float | None = None,
                 components: Mapping[str, tuple] | None = None,
                 registry: Mapping[str, Signal] | None = None):
        t = np.asarray(t)
        if t.ndim != 1:
            raise ValueError(f"t must be one-dimensional (N,) [s] (got shape {t.shape})")
        reg = dict(SIGNALS)
        reg.update(registry or {})
        comps = dict(components or {})
        self.t = t
        self._signals: dict[str, np.ndarray] = {}
        self._components: dict[str, tuple] = {}
        self._registry: dict[str, Signal] = {}
        for name, arr in signals.items():
            self._put(name, arr, comps.get(name), reg)
        self.meta = dict(meta or {})
        self.status = int(status)
        self.reason = str(reason) if self.status else ""
        self.t_stop = None if self.status == 0 or t_stop is None else float(t_stop)

    def _put(self, name: str, arr, components=None, registry=None) -> None:
        """Check one signal against the time base and its description, and store it."""
        reg = registry if registry is not None else {**SIGNALS, **self._registry}
        if name == "t":
            raise ValueError("'t' is the time base, not a signal: pass it as t")
        if name not in reg:
            raise ValueError(f"signal {name!r} is not described: add it to "
                             f"softarm.results.SIGNALS or pass registry={{{name!r}: "
                             f"Signal(...)}}")
        a = np.asarray(arr)
        n = self.t.size
        if a.ndim not in (1, 2) or a.shape[0] != n:
            raise ValueError(f"signal {name!r} must have shape ({n},) or ({n}, k) like t "
                             f"(got {a.shape})")
        c = tuple(components if components is not None else
                  self._components.get(name, reg[name].components))
        if a.ndim == 2 and len(c) != a.shape[1]:
            raise ValueError(f"signal {name!r} has {a.shape[1]} columns but {len(c)} "
                             f"component names {c!r}: pass components=")
        self._signals[name] = a
        self._components[name] = c if a.ndim == 2 else ()
        self._registry[name] = reg[name]

    def __setattr__(self, name: str, value) -> None:
        # ``res.q_meas = ...`` replaces the signal (a known one not there yet is added)
        sigs = self.__dict__.get("_signals")
        if sigs is not None and (name in sigs or name in SIGNALS) and name != "t":
            self._put(name, value)
            return
        object.__setattr__(self, name, value)

    def __setitem__(self, name: str, value) -> None:
        self._put(name, value)

    # ---- signals by name -------------------------------------------------------------------
    @property
    def signals(self) -> Mapping[str, np.ndarray]:
        """The signals by name (read-only mapping; ``t`` is the time base, not in it)."""
        return MappingProxyType(self._signals)

    @property
    def signal_names(self) -> tuple:
        return tuple(self._signals)

    def __contains__(self, name) -> bool:
        return name == "t" or name in self._signals

    def __getitem__(self, name: str) -> np.ndarray:
        if name == "t":
            return self.t
        try:
            return self._signals[name]
        except KeyError:
            raise self._missing(name) from None

    def __getattr__(self, name: str):
        # only reached when normal lookup fails: the signals as attributes (res.q_meas)
        if name.startswith("_"):
            raise AttributeError(name)
        sigs = self.__dict__.get("_signals")
        if sigs is not None and name in sigs:
            return sigs[name]
        if sigs is not None and name in SIGNALS:
            raise self._missing(name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def get(self, name: str, default=None):
        """The signal, or `default` when the result does not have it."""
        return self[name] if name in self else default

    def _missing(self, name: str) -> MissingSignalError:
        label = self.meta.get("label", "")
        what = f"run {label!r}" if label else type(self).__name__
        sig = SIGNALS.get(name)
        why = ""
        if sig is not None:
            why = f" ({sig.description}" + (f" [{sig.unit}]" if sig.unit else "") + ")"
            if sig.truth:
                why += ": only a simulator knows it, a run recorded on a rig has no truth"
        return MissingSignalError(f"{what} has no signal {name!r}{why}; its signals: t, "
                                  f"{', '.join(self._signals)}", name)

    def info(self, name: str) -> Signal:
        """The `Signal` description of `name` (with this result's component names)."""
        if name == "t":
            return SIGNALS["t"]
        if name not in self._signals:
            raise self._missing(name)
        s = self._registry[name]
        c = self._components[name]
        if c != s.components:
            s = Signal(s.name, s.unit, s.description, c, s.truth, s.prefixed)
        return s

    def unit(self, name: str) -> str:
        return self.info(name).unit

    @property
    def units(self) -> dict:
        """``{name: unit}`` of ``t`` and every signal."""
        return {"t": "s", **{k: self._registry[k].unit for k in self._signals}}

    def components(self, name: str) -> tuple:
        """Component names of a signal (() for an (N,) signal)."""
        return self.info(name).components

    def columns(self, name: str) -> list[str]:
        """Table column names of a signal (``q_meas_1``, ...; a controller's state names)."""
        s = self.info(name)
        if self._signals[name].ndim == 1:
            return [name]
        return [f"{name}_{c}" if s.prefixed else str(c) for c in s.components]

    def __len__(self) -> int:
        return int(self.t.size)

    def __repr__(self) -> str:
        return (f"<{type(self).__name__} {self.meta.get('label', '')!r}: {self.t.size} samples, "
                f"signals {', '.join(self._signals)}; {self.message}>")

    def describe(self) -> str:
        """One line per signal: name, shape, unit and description."""
        lines = [f"t {self.t.shape} [s]: {SIGNALS['t'].description}"]
        for k, a in self._signals.items():
            s = self.info(k)
            lines.append(f"{k} {a.shape}" + (f" [{s.unit}]" if s.unit else "") +
                         f": {s.description}")
        return "\n".join(lines)

    def replace(self, **changes) -> "TimeResponse":
        """A copy with some signals (by name), ``t``, ``meta``, ``status``, ``reason`` or
        ``t_stop`` replaced (as `dataclasses.replace`: arrays not replaced are shared).

        A new nonzero ``status`` without a ``reason`` takes the class's text of that status
        (`TrackingResult`: `softarm.twin.simulation.STATUS`) and, without ``t_stop``, the time
        a run of the class that logged every sample of ``t`` would have stopped at with that
        status (`_stop_time`: a simulator's plant check ran on the state after the last tick's
        period, ``t[-1] + dt``, as `softarm.twin.simulation.simulate` reports it).
        """
        import copy

        new = copy.copy(self)
        for name in ("_signals", "_components", "_registry"):
            object.__setattr__(new, name, dict(getattr(self, name)))
        object.__setattr__(new, "meta", dict(self.meta))
        if "t" in changes:
            object.__setattr__(new, "t", np.asarray(changes.pop("t")))
        status = changes.pop("status", None)
        reason = changes.pop("reason", None)
        t_stop = changes.pop("t_stop", None)
        if "meta" in changes:
            object.__setattr__(new, "meta", dict(changes.pop("meta") or {}))
        for name, value in changes.items():
            if name not in new._signals and name not in SIGNALS:
                raise TypeError(f"replace() got {name!r}: not a signal of {type(self).__name__} "
                                f"nor t, meta, status, reason, t_stop")
            new._put(name, value)
        for name, a in new._signals.items():
            if a.shape[0] != new.t.size:
                raise ValueError(f"signal {name!r} has {a.shape[0]} samples, t {new.t.size}")
        if status is not None:
            object.__setattr__(new, "status", int(status))
            if new.status and reason is None:
                reason = new._status_text(new.status)
            if new.status and t_stop is None:
                t_stop = new._stop_time(new.status)
        if reason is not None:
            object.__setattr__(new, "reason", str(reason) if new.status else "")
        if t_stop is not None or new.status == 0:
            object.__setattr__(new, "t_stop", None if new.status == 0 or t_stop is None
                               else float(t_stop))
        return new

    def _status_text(self, status: int) -> str:
        """The reason a run of this class stopped with `status` (none known here)."""
        return f"status {status}"

    def _stop_time(self, status: int) -> float:
        """When a run of this class whose last logged sample is ``t[-1]`` stopped with
        `status` [s]. Here the last sample (a source whose check ran on the sample itself, as a
        rig's loop does); a simulator's result adds its tick (`stop_time`)."""
        return stop_time(self.t, status, 0.0, at_last_tick=True)

    # ---- how the run ended -----------------------------------------------------------------
    @property
    def stable(self) -> bool:
        """True if the run went to its planned end (``status == 0``)."""
        return self.status == 0

    @property
    def label(self) -> str:
        return self.meta.get("label", "run")

    @property
    def message(self) -> str:
        """``completed``, or why and when the run stopped (``<word>: <reason> at t = ... s``)."""
        if self.stable:
            return self._done_text
        t = self.t_stop if self.t_stop is not None else (float(self.t[-1]) if self.t.size
                                                         else 0.0)
        return f"{self._stop_word}: {self.reason} at t = {t:.3f} s (log kept up to there)"

    # ---- tables, files, figures ------------------------------------------------------------
    def to_pandas(self):
        """One row per sample: ``t`` and one column per signal component.

        ``df.attrs["units"]`` maps every column to its unit, ``df.attrs["signals"]`` every
        column to its signal's name.
        """
        import pandas as pd

        cols = {"t": self.t}
        units = {"t": "s"}
        of = {"t": "t"}
        for name, arr in self._signals.items():
            unit = self._registry[name].unit
            names = self.columns(name)
            for j, col in enumerate(names):
                cols[col] = arr if arr.ndim == 1 else arr[:, j]
                units[col] = unit
                of[col] = name
        df = pd.DataFrame(cols)
        df.attrs["units"] = units
        df.attrs["signals"] = of
        return df

    def to_npz(self, path) -> Path:
        """Write every signal, its components and units, the metadata and the status to one
        ``.npz`` file (numpy's archive; read back with `TimeResponse.load`)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        head = {"format": "softarm.TimeResponse", "version": 1,
                "class": [c.__name__ for c in type(self).__mro__
                          if isinstance(c, type) and issubclass(c, TimeResponse)],
                "status": self.status, "reason": self.reason, "t_stop": self.t_stop,
                "components": {k: list(v) for k, v in self._components.items()},
                "registry": {k: {"unit": s.unit, "description": s.description,
                                 "truth": s.truth, "prefixed": s.prefixed}
                             for k, s in self._registry.items() if SIGNALS.get(k) != s},
                "signals": list(self._signals), "meta": self.meta}
        arrays = {f"s_{k}": v for k, v in self._signals.items()}
        np.savez(path, t=self.t, __head__=np.array(json.dumps(head, default=json_default)),
                 **arrays)
        return path

    @classmethod
    def load(cls, path) -> "TimeResponse":
        """Read a `to_npz` / `save` archive.

        Returns the writer's class, or the nearest of its bases, that is built from signals
        alone (`TrackingResult`, `OpenLoopResult`; a `RigTrackingResult` comes back as a
        `TrackingResult`, without its loop), else a plain `TimeResponse`.
        """
        path = Path(path)
        with np.load(path, allow_pickle=False) as z:
            if "__head__" not in z.files:
                raise ValueError(f"{path}: not a softarm time-response archive (no __head__)")
            head = json.loads(str(z["__head__"]))
            if head.get("format") != "softarm.TimeResponse":
                raise ValueError(f"{path}: not a softarm time-response archive")
            signals = {k: z[f"s_{k}"] for k in head["signals"]}
            t = z["t"]
        reg = {k: Signal(k, d["unit"], d["description"], tuple(head["components"][k]),
                         d["truth"], d["prefixed"]) for k, d in head.get("registry", {}).items()}
        # the nearest class of the writer's that can be rebuilt from signals alone
        classes = head.get("class") or ["TimeResponse"]
        target = next((_LOADABLE[c] for c in classes if c in _LOADABLE), TimeResponse)
        if not issubclass(target, cls):
            raise ValueError(f"{path} holds a {classes[0]}, not a {cls.__name__}: read it "
                             "with TimeResponse.load")
        return target._from_parts(t, signals, meta=head["meta"], status=head["status"],
                                  reason=head["reason"], t_stop=head["t_stop"],
                                  components={k: tuple(v) for k, v in head["components"].items()},
                                  registry=reg)

    @classmethod
    def _from_parts(cls, t, signals, **kw) -> "TimeResponse":
        obj = cls.__new__(cls)
        TimeResponse.__init__(obj, t, signals, **kw)
        return obj

    def save(self, directory) -> dict:
        """Write ``<label>.npz`` (`to_npz`) into `directory` (created if needed); returns
        ``{"npz": path}``. Domain results write their own files (experiment logs, metrics)."""
        d = Path(directory)
        return {"npz": self.to_npz(d / f"{self.label}.npz")}

    def plot(self, signals=None):
        """The signals against time, one axes per signal (with its unit), as a Figure.

        Parameters
        ----------
        signals : sequence of str, optional
            Which (default: every signal, at most 8).

        Returns
        -------
        matplotlib.figure.Figure
            Not attached to pyplot (save it with ``fig.savefig``).
        """
        from matplotlib.figure import Figure

        names = list(signals) if signals is not None else list(self._signals)[:8]
        for n in names:
            if n not in self._signals:
                raise self._missing(n)
        if not names:
            raise ValueError(f"{type(self).__name__} {self.label!r} has no signal to plot")
        fig = Figure(figsize=(9, 1.0 + 1.6 * len(names)), layout="constrained")
        axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
        for ax, n in zip(axes, names):
            a = self._signals[n]
            comps = self.components(n)
            if a.ndim == 1:
                ax.plot(self.t, a, lw=0.8, label=n)
            else:
                for j in range(a.shape[1]):
                    ax.plot(self.t, a[:, j], lw=0.8, label=f"{n}_{comps[j]}" if comps else n)
            u = self._registry[n].unit
            ax.set_ylabel(f"{n} [{u}]" if u else n)
            ax.grid(alpha=0.3)
            if a.ndim == 2 and a.shape[1] <= 9:
                ax.legend(fontsize=7, ncol=min(a.shape[1], 6), loc="upper right")
        axes[-1].set_xlabel("t [s]")
        axes[0].set_title(f"{self.label}: {self.message}", fontsize=10)
        return fig


#: classes `TimeResponse.load` may rebuild from an archive (those made of signals alone)
_LOADABLE: dict[str, type] = {"TimeResponse": TimeResponse}


def loadable(cls: type) -> type:
    """Class decorator: `TimeResponse.load` may rebuild `cls` from an archive."""
    _LOADABLE[cls.__name__] = cls
    return cls


def stop_time(t: np.ndarray, status: int, dt: float, *, at_last_tick: bool = False) -> float | None:
    """When a run that logged ticks ``t`` stopped [s]: its check ran on the state after the
    last tick's period (t[-1] + dt), or on the last tick itself (`at_last_tick`)."""
    if status == 0:
        return None
    if not t.size:
        return 0.0
    return float(t[-1]) + (0.0 if at_last_tick else float(dt))
