"""Dynamic parameter identification from experiment logs (paper §V-B).

The paper identifies m, K, D and the Bouc–Wen parameters by "constrained nonlinear least squares
of the sum-squared error" between measured and simulated elongations under a chirp. This module
does the same with *simulation error* (output error): the model is driven by the logged input
alone, from a known initial state, and its elongations are compared with the logged ones,

    minimise  sum_e sum_k sum_i ( q_model,i(t_k; theta, e) - q_log,i(t_k; e) )^2

over the chosen parameters theta, jointly over all experiments e, with
``scipy.optimize.least_squares`` (trust-region reflective, bounds).

Model of one experiment
    The rig's own plant (`softarm.twin.plant.rk4_step`, one RK4 step per log sample, payload none)
    with the non-identified parameters from a base `Arm`. Input ``"p_cmd"``: the commanded
    pressures go through the rig's regulator chain exactly as on the rig (DAC and setpoint
    quantisation, clamping, dead time, first-order lag). Input ``"p_meas"``: the measured
    pressures are applied directly (averaged over each sample interval), which bypasses the
    regulator model but feeds sensor noise into the input.
Initial state
    At rest: q at static equilibrium under the first input pressure (``"equilibrium"``), or the
    logged q at t0 (``"logged"``); qd = 0, h = 0, pressure = the first input.
Parametrisation
    Strictly positive parameters as ``theta = ln(value / initial)``, the Bouc–Wen beta and
    gamma (any sign) as ``theta = value / 50 [1/m]`` and the dead time as ``value / 10 ms``,
    so that every theta is O(1) and a unit step in each changes the response comparably.
Jacobian
    Forward differences in theta; all columns (and all experiments) are simulated in one
    compiled, thread-parallel call.
Standard errors
    From the Jacobian at the optimum, ``cov = s^2 (J^T J)^-1`` with ``s^2 = SSR / (n - p)``
    (``std_error_iid``), and a heteroskedasticity-and-autocorrelation-consistent sandwich
    ``(J^T J)^-1 S (J^T J)^-1`` (``std_error``, the default; S by VAR(1) prewhitening, the
    Bartlett kernel at Andrews' AR(1) plug-in bandwidth, and recolouring). Simulation-error
    residuals are autocorrelated whenever the model is not exact or the sensor noise is
    coloured; the iid formula then understates the uncertainty, often by several times. Both are mapped to physical units by the chain rule of
    the parametrisation. See ``docs/identification.md`` for the caveats.

Layout
    `specs` (the parameters, bounds and theta), `experiment` (a log prepared for fitting),
    `model` (the compiled, batched simulation on the shared tick `softarm.twin.tick` and the
    least-squares problem), `covariance` (iid and HAC standard errors), `result`
    (`IdentificationResult`) and `fit` (`identify`); everything public is re-exported here.
"""

from .experiment import INPUTS, Experiment, load_experiment
from .fit import bench_identification, identify
from .model import _run, simulate_response  # noqa: F401 (_run: tests/test_jit.py)
from .result import POOR_FIT_NRMSE, IdentificationResult, _fit_quality  # noqa: F401
from .specs import ParameterSpec, parameter_specs
from softarm.twin.rig_description import rig_from_metadata

__all__ = ["identify", "IdentificationResult", "Experiment", "ParameterSpec", "parameter_specs",
           "rig_from_metadata", "load_experiment", "simulate_response", "bench_identification",
           "INPUTS", "POOR_FIT_NRMSE"]
