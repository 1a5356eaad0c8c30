"""An experiment prepared for identification: a log's time, input pressures and elongations."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softarm.twin.actuation import Regulator
from softarm.io.logs import ExperimentLog, LogFormatError, find_log
from softarm.twin.plant import RigModel
from softarm.twin.rig_description import rig_from_metadata

__all__ = ["Experiment", "load_experiment", "INPUTS"]

#: input signals an identification can be driven by
INPUTS = ("p_cmd", "p_meas")
_INITIAL_STATES = ("equilibrium", "logged")


@dataclass(frozen=True, eq=False)
class Experiment:
    """One logged experiment, prepared for identification.

    Attributes
    ----------
    name : str
        Label (the log's file stem).
    t : (N,) float
        Sample times [s], uniform.
    p_cmd : (N, 3) float
        Commanded pressures [Pa] (NaN-free; zeros if the log has none and ``input="p_meas"``).
    p_meas : (N, 3) float or None
        Measured pressures [Pa], if logged.
    q : (N, 3) float
        Logged elongations [m] (the fitted output).
    input : {"p_cmd", "p_meas"}
        Which signal drives the model.
    regulator : Regulator
        The pressure chain of the rig that recorded it (from the log's metadata, else the
        base rig's).
    meta : dict
        The log's sidecar metadata.
    """

    name: str
    t: np.ndarray
    p_cmd: np.ndarray
    p_meas: np.ndarray | None
    q: np.ndarray
    input: str
    regulator: Regulator
    meta: dict = field(default_factory=dict)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    @property
    def p0(self) -> np.ndarray:
        """Pressure [Pa] (3,) the arm rests under at t0, as `simulate_open_loop` assumes."""
        if self.input == "p_meas":
            return self.p_meas[0].copy()
        reg = self.regulator
        return np.clip(self.p_cmd[0], reg.p_min, reg.p_max)

    @property
    def input_pressure(self) -> np.ndarray:
        return self.p_meas if self.input == "p_meas" else self.p_cmd


def load_experiment(log: "ExperimentLog | str | Path", input: str = "p_cmd",
                    regulator: Regulator | None = None) -> Experiment:
    """Read a log (or take an `ExperimentLog`) and prepare it for identification.

    Parameters
    ----------
    log : ExperimentLog, str or Path
        The experiment; a path is read with ``require=("t", input, "q")``.
    input : {"p_cmd", "p_meas"}
        Signal that drives the model.
    regulator : Regulator, optional
        Pressure chain to use when the log's metadata describes none (default: the
        ``paper-rig`` preset's).

    Raises
    ------
    LogFormatError
        If the file lacks a needed column or is malformed (the message names file and column).
    ValueError
        If the time column is not uniformly sampled or has fewer than 10 samples.
    """
    if input not in INPUTS:
        raise ValueError(f"input must be one of {INPUTS} (got {input!r})")
    if isinstance(log, ExperimentLog):
        where = str(log.meta.get("path", "log"))
        for group in ("t", input, "q"):
            if not log.has(group):
                raise LogFormatError(f"{where}: identification with input={input!r} needs the "
                                     f"columns of group {group!r}, which the log lacks")
        name = str(log.meta.get("name", "experiment"))
    else:
        path = Path(log)
        if find_log(path) is None:   # NAME, NAME.csv or NAME.parquet
            raise FileNotFoundError(f"log file {path} does not exist")
        log = ExperimentLog.read(path, require=("t", input, "q"))
        where, name = str(path), path.stem
    t = log.t
    if t.size < 10:
        raise ValueError(f"{where}: an identification needs at least 10 samples "
                         f"(got {t.size})")
    dt = np.diff(t)
    if not np.allclose(dt, dt[0], rtol=1e-6, atol=1e-9):
        i = int(np.argmax(np.abs(dt - dt[0])))
        raise ValueError(f"{where}: column 't' must be uniformly sampled for a simulation-error "
                         f"fit (step {dt[i]!r} s at sample {i + 1} vs {dt[0]!r} s)")
    rig = rig_from_metadata(log.meta)
    reg = rig.regulator if rig is not None else (regulator or RigModel.preset("paper-rig")
                                                 .regulator)
    p_meas = log.p_meas if log.has("p_meas") else None
    p_cmd = log.p_cmd if log.has("p_cmd") else np.zeros((t.size, 3))
    return Experiment(name=name, t=t - t[0], p_cmd=p_cmd, p_meas=p_meas, q=log.q, input=input,
                      regulator=reg, meta=dict(log.meta))
