"""`identify`: the fit of one or more logs, and its benchmark."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import scipy.optimize

from softarm.twin.actuation import R_TAU, Regulator
from softarm.io.logs import ExperimentLog
from softarm.model.parameters import P_AEFF, P_D, P_HA, P_HB, P_HG, P_K, P_M, Arm
from softarm.twin.plant import RigModel
from softarm.twin.rig_description import rig_from_metadata
from .covariance import _acf, _covariances, _integrated_time
from .experiment import _INITIAL_STATES, INPUTS, Experiment, load_experiment
from .model import _RES_SCALE, _STATUS, _Problem, simulate_response
from .result import POOR_FIT_NRMSE, IdentificationResult, _fit_quality
from .specs import parameter_specs

__all__ = ["identify", "bench_identification"]

def _as_rig(base) -> RigModel | None:
    if base is None:
        return None
    if isinstance(base, RigModel):
        return base
    if isinstance(base, Arm):
        return RigModel.preset("paper-rig").replace(arm=base, name="custom")
    from softarm.twin.plant import load_rig
    return load_rig(base)


def _initial_arm(initial, base_arm: Arm) -> Arm:
    if initial is None:
        return Arm.paper()
    if isinstance(initial, Arm):
        return initial
    if isinstance(initial, Mapping):
        changes: dict[str, Any] = {}
        per = {"stiffness": list(Arm.paper().stiffness), "damping": list(Arm.paper().damping)}
        for k, v in initial.items():
            stem, _, idx = k.rpartition("_")
            if stem in per and idx in ("1", "2", "3"):
                per[stem][int(idx) - 1] = float(v)
                changes[stem] = per[stem]
            elif k in Arm.field_names():
                changes[k] = v
                if k in per:
                    per[k] = list(np.broadcast_to(np.asarray(v, float), 3))
            elif k not in ("regulator_time_constant", "regulator_dead_time"):
                raise ValueError(f"initial: unknown parameter {k!r}")
        return Arm.paper().replace(**changes)
    raise TypeError(f"initial must be an Arm, a mapping or None (got {type(initial).__name__})")


def identify(logs, *, shared: bool = True, hysteresis: bool = True,
             piston_area: bool = False, regulator_lag: bool = False, dead_time: bool = False,
             input: str = "p_cmd", base=None, initial=None,
             initial_state: str = "equilibrium",
             bounds: Mapping[str, tuple[float, float]] | None = None,
             max_nfev: int | None = None, tol: float = 1e-10,
             progress: Callable[[dict], None] | None = None) -> IdentificationResult:
    """Identify arm (and optionally regulator) parameters from one or more experiment logs.

    Parameters
    ----------
    logs : ExperimentLog, str, Path, or a sequence of them
        The experiments, fitted jointly. Paths are read with ``require=("t", input, "q")``.
    shared : bool
        One stiffness and one damping for all actuators (``stiffness``, ``damping``; the
        paper's choice) or one per actuator (``stiffness_1..3``, ``damping_1..3``).
    hysteresis : bool
        Estimate the Bouc–Wen ``hysteresis_alpha, _beta, _gamma``; off means alpha = 0.
    piston_area : bool
        Also estimate ``piston_area`` [m^2]. Poorly separable from m, K, D and alpha (they
        all scale together but for gravity and the disk inertias): expect large correlations.
    regulator_lag : bool
        Also estimate the regulator's first-order time constant ``regulator_time_constant``
        [s] (input p_cmd only).
    dead_time : bool
        Also estimate the regulator dead time ``regulator_dead_time`` [s] (input p_cmd only;
        fractional sample delays are interpolated).
    input : {"p_cmd", "p_meas"}
        Drive the model with the commanded pressures through the regulator model, or with the
        measured pressures directly.
    base : Arm, RigModel, str or None
        Where the non-identified parameters (and the regulator model) come from: an Arm, a rig,
        a preset name or a rig TOML file. Default: the rig described by the first log's
        metadata (simulated logs carry it), else ``Arm.paper()`` with the ``paper-rig``
        pressure chain. A log's own regulator metadata takes precedence for that log.
    initial : Arm or mapping, optional
        Initial guess: an Arm, or ``{parameter: value}`` over ``Arm.paper()``. Default
        ``Arm.paper()`` (the paper's identified values); regulator quantities start at the
        base regulator's.
    initial_state : {"equilibrium", "logged"}
        Start each simulation at rest at static equilibrium under the first input pressure,
        or at the logged q at t0.
    bounds : mapping, optional
        ``{parameter: (lower, upper)}`` physical bounds replacing the defaults.
    max_nfev : int, optional
        Limit on residual evaluations (default: scipy's, 100 p).
    tol : float
        ``ftol`` and ``gtol`` of ``least_squares`` (``xtol`` is 1e-8 on the scaled
        parameters, far below any standard error).
    progress : callable, optional
        Called as ``progress(info)`` after each evaluation, ``info`` a dict with ``stage``
        ("fit" or "covariance"), ``nfev``, ``njev``, ``cost`` (scaled, mm^2).

    Returns
    -------
    IdentificationResult

    Raises
    ------
    ValueError
        On unknown options, a log without the needed columns (`LogFormatError`), or an
        initial guess the model cannot simulate.
    """
    t_start = time.perf_counter()
    if input not in INPUTS:
        raise ValueError(f"input must be one of {INPUTS} (got {input!r})")
    if initial_state not in _INITIAL_STATES:
        raise ValueError(f"initial_state must be one of {_INITIAL_STATES} (got {initial_state!r})")
    if input == "p_meas" and (regulator_lag or dead_time):
        raise ValueError("regulator_lag and dead_time need input='p_cmd': with input='p_meas' "
                         "the measured pressure drives the model and the regulator is bypassed")
    if isinstance(logs, (str, Path, ExperimentLog)):
        logs = [logs]
    logs = list(logs)
    if not logs:
        raise ValueError("identify needs at least one log")
    base_rig = _as_rig(base)
    experiments = []
    for lg in logs:
        exp = load_experiment(lg, input=input,
                              regulator=base_rig.regulator if base_rig is not None else None)
        if base_rig is None and not experiments:
            base_rig = rig_from_metadata(exp.meta)
        experiments.append(exp)
    if base_rig is None:
        base_rig = RigModel.preset("paper-rig").replace(arm=Arm.paper(), name="paper-defaults")
    names = [e.name for e in experiments]
    if len(set(names)) != len(names):   # keep labels unique for the fit table
        experiments = [Experiment(**{**e.__dict__, "name": f"{e.name}#{k + 1}"})
                       for k, e in enumerate(experiments)]
    base_arm = base_rig.arm
    init_arm = _initial_arm(initial, base_arm)
    init_reg = base_rig.regulator
    if isinstance(initial, Mapping):
        init_reg = init_reg.__class__(**{
            **init_reg.to_dict(),
            **({"time_constant": float(initial["regulator_time_constant"])}
               if "regulator_time_constant" in initial else {}),
            **({"dead_time": float(initial["regulator_dead_time"])}
               if "regulator_dead_time" in initial else {})})
    specs = parameter_specs(init_arm, init_reg, shared=shared, hysteresis=hysteresis,
                            piston_area=piston_area, regulator_lag=regulator_lag,
                            dead_time=dead_time, bounds=bounds)
    prob = _Problem(experiments, base_arm, specs, initial_state, hysteresis)
    prob.progress = progress
    theta0 = np.array([s.to_theta(s.initial) for s in specs])
    lower = np.array([s.to_theta(s.lower) for s in specs])
    upper = np.array([s.to_theta(s.upper) for s in specs])
    r0 = prob.residuals(theta0).copy()
    st0 = prob.last_status
    if np.any(st0 != 0):
        bad = [(experiments[e].name, _STATUS[int(st0[e])]) for e in range(len(experiments))
               if st0[e] != 0]
        raise ValueError(f"the initial guess cannot be simulated: {bad}; give a better "
                         "`initial` (e.g. the paper's values) or check the log's units")
    initial_cost = 0.5 * float(r0 @ r0) * _RES_SCALE ** 2
    sol = scipy.optimize.least_squares(
        prob.residuals, theta0, jac=prob.jacobian, bounds=(lower, upper), method="trf",
        x_scale=1.0, ftol=tol, gtol=tol, xtol=1e-8, max_nfev=max_nfev)
    theta = sol.x
    # covariance from a fresh Jacobian at the optimum (least_squares may return an older one)
    if progress is not None:
        progress({"stage": "covariance", "nfev": prob.nfev, "njev": prob.njev,
                  "cost": float(sol.cost)})
    r = prob.residuals(theta)
    jac = prob.jacobian(theta)
    cov_iid_t, cov_hac_t, diag = _covariances(jac, r, prob.offsets)
    dvals = np.array([s.dvalue_dtheta(th) for s, th in zip(specs, theta)])
    cov_iid = cov_iid_t * np.outer(dvals, dvals)
    cov_hac = cov_hac_t * np.outer(dvals, dvals)
    values = np.array([float(s.from_theta(th)) for s, th in zip(specs, theta)])
    se_hac = np.sqrt(np.maximum(np.diag(cov_hac), 0.0))
    se_iid = np.sqrt(np.maximum(np.diag(cov_iid), 0.0))
    at_bound = (np.isclose(theta, lower, rtol=0, atol=1e-6)
                | np.isclose(theta, upper, rtol=0, atol=1e-6))
    est = pd.DataFrame({
        "parameter": [s.name for s in specs], "estimate": values, "std_error": se_hac,
        "unit": [s.unit for s in specs], "std_error_iid": se_iid,
        "initial": [float(s.from_theta(t0)) for s, t0 in zip(specs, theta0)],
        "lower": [s.lower for s in specs], "upper": [s.upper for s in specs],
        "at_bound": at_bound})
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_hac / np.outer(se_hac, se_hac)
    corr = pd.DataFrame(corr, index=est["parameter"], columns=est["parameter"])
    # the identified arm and rig
    arms, regs, tds = prob.vectors(theta[None, :])
    vec = arms[0]
    changes: dict[str, Any] = {
        "mass": vec[P_M], "stiffness": tuple(vec[P_K:P_K + 3]),
        "damping": tuple(vec[P_D:P_D + 3]), "hysteresis_alpha": vec[P_HA],
        "hysteresis_beta": vec[P_HB], "hysteresis_gamma": vec[P_HG],
        "piston_area": vec[P_AEFF]}
    arm = base_arm.replace(**{k: v for k, v in changes.items()})
    reg_changes = {}
    if regulator_lag:
        reg_changes["time_constant"] = float(regs[0, 0, R_TAU])
    if dead_time:
        reg_changes["dead_time"] = float(tds[0, 0])
    reg = base_rig.regulator
    if reg_changes:
        reg = Regulator(**{**reg.to_dict(), **reg_changes})
    rig = base_rig.replace(arm=arm, regulator=reg, name=f"{base_rig.name}-identified")
    # fit quality and residual whiteness per experiment and channel
    q_all = prob.y + _RES_SCALE * r.reshape(-1, 3)
    q_model = [q_all[prob.offsets[k]:prob.offsets[k + 1]].copy()
               for k in range(len(experiments))]
    rows = []
    for e, qm in zip(experiments, q_model):
        for i in range(3):
            res = e.q[:, i] - qm[:, i]
            acf = _acf(res, min(2000, e.t.size - 1))
            rows.append({"experiment": e.name, "channel": f"q_{i + 1}",
                         **_fit_quality(e.q[:, i], qm[:, i]),
                         "lag1_autocorrelation": float(acf[1]) if acf.size > 1 else 0.0,
                         "integrated_autocorrelation_time": _integrated_time(acf)})
    fit = pd.DataFrame(rows)
    fit["poor"] = fit["nrmse"] > POOR_FIT_NRMSE
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = se_hac / se_iid
    diag.update({
        "message": sol.message, "success": bool(sol.success), "status": int(sol.status),
        "nfev": prob.nfev, "njev": prob.njev, "wall_time_s": time.perf_counter() - t_start,
        "n_residuals": int(r.size), "residual_std_m": math.sqrt(diag.pop("s2")) * _RES_SCALE,
        "se_ratio": dict(zip(est["parameter"], ratio.tolist())),
        "se_ratio_median": float(np.nanmedian(ratio)) if ratio.size else 1.0,
        "parameters_at_bound": [s.name for s, b in zip(specs, at_bound) if b]})
    options = {"shared": shared, "hysteresis": hysteresis, "piston_area": piston_area,
               "regulator_lag": regulator_lag, "dead_time": dead_time, "input": input,
               "initial_state": initial_state, "base": base_rig.name,
               "experiments": [e.name for e in experiments]}
    return IdentificationResult(
        arm=arm, rig=rig, estimates=est, correlation=corr, covariance=cov_hac,
        covariance_iid=cov_iid, fit=fit, experiments=experiments, q_model=q_model,
        cost=float(sol.cost) * _RES_SCALE ** 2, initial_cost=initial_cost, diagnostics=diag,
        options=options)


def bench_identification(quick: bool = False) -> dict:
    """Wall time of a 60 s / 1 kHz identification (m, K, D shared; Bouc–Wen alpha, beta, gamma).

    Data: a chirp (0.05-3 Hz, 60 +- 50 kPa) on actuator 1 of the ``paper-rig`` preset with
    shared stiffness/damping, through its regulator and quantising encoders; the fit starts
    from ``Arm.paper()``. Compilation is done (or loaded from the numba cache) beforehand and
    not counted. ``quick`` skips the repeated single-simulation timing.

    Returns
    -------
    dict
        ``identify_60s_wall_s`` [s], ``identify_60s_cpu_s`` [s, all threads], ``identify_60s_nfev``, ``identify_60s_njev``,
        ``simulate_60s_s`` [s] (one model simulation of the 60 s log).
    """
    from ..excitation import Programme
    from softarm.twin.simulation import simulate_open_loop

    rig = RigModel.preset("paper-rig")
    rig = rig.replace(arm=rig.arm.replace(stiffness=[545.0] * 3, damping=[125.0] * 3))
    t, p = Programme(kind="chirp", actuators=1, duration=60.0).sample()
    log = simulate_open_loop(rig, t, p, seed=1).to_log()
    # warm-up: compile or load every kernel on a short piece of the same data
    short = ExperimentLog(log.data.iloc[:200].reset_index(drop=True), log.meta)
    identify(short, max_nfev=2)
    exp = load_experiment(log)
    sims = []
    for _ in range(1 if quick else 5):
        t0 = time.perf_counter()
        simulate_response(rig.arm, exp)
        sims.append(time.perf_counter() - t0)
    t0, c0 = time.perf_counter(), time.process_time()
    res = identify(log)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"identify_60s_wall_s": wall, "identify_60s_cpu_s": cpu,
            "identify_60s_nfev": res.diagnostics["nfev"],
            "identify_60s_njev": res.diagnostics["njev"],
            "simulate_60s_s": float(np.median(sims))}
