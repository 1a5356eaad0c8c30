"""PDFL (Eq. 12) and adaptive passivity (Eqs. 13-17) for N-section arms, compiled.

The same laws as `laws.pdfl_step` and `laws.ap_step` (written out and argued in `pdfl` and
`adaptive_passivity`), on the stacked 3N coordinates of a `MultiSectionArm`, with the model
terms of `softarm.model.multisection_dynamics`. The equations are written once, in `laws`
(`laws.pdfl_law`, `laws.ap_errors`, `laws.ap_law`, generic over N): the kernels here evaluate
the coupled N-section terms and run them, as the one-section kernels do with N = 1::

    PDFL:  tau = M (qdd_d - k_d edot - k_p e) + C(q, qd) qd + D qd + K q + G
    AP:    v = qd_d - Lambda e,  a = qdd_d - Lambda edot,  r = qd - v
           tau = M a + [C(q, qd) v] + G - k_g r + Khat q + Dhat v
           thetahat_dot = -Gamma^-1 (Y^T r + sigma thetahat),  thetahat = (Khat (3N), Dhat (3N))

with e = q - q_d, M, C, G the full coupled N-section terms and K, D the per-actuator
stiffness and damping of every section. The kernels are `softarm._jit.hot` (allocation-free:
the scratch comes from `ctrl_workspace_n`). The laws being the same code and the N-section
model terms bit for bit `Arm`'s for N = 1, the torques and the updated estimates for N = 1
are bit for bit those of `PDFL` and `AdaptivePassivity` (tested with ``np.array_equal``).

The Python classes mirror `PDFL` and `AdaptivePassivity` (same options, same ``params``
packing, same ``initial_state`` / ``step`` / ``pressures`` / ``gains`` / ``describe``) with
(3N,) arrays; they accept a `MultiSectionArm` or an `Arm` (N = 1).
"""

from __future__ import annotations

import numpy as np

from softarm.twin.actuation import force_to_pressure
from softarm.model.indices import P_AEFF
from softarm.model.multisection import MultiSectionArm
from softarm.model.parameters import Arm
from .adaptive_passivity import AdaptivePassivity
from .base import DEFAULT_P_RANGE, CompiledController
from ._kernels import controller_step_n, ctrl_workspace_n, pdfl_step_n, ap_step_n  # noqa: F401  (re-exported)
from .laws import AP_KIND, PDFL_KIND
from .pdfl import PDFL

__all__ = ["MultiSectionPDFL", "MultiSectionAP", "make_multisection_controller",
           "pdfl_step_n", "ap_step_n", "controller_step_n", "ctrl_workspace_n",
           "PDFL_KIND", "AP_KIND"]


def _as_multi(model) -> MultiSectionArm:
    if model is None:
        return MultiSectionArm((Arm.paper(), Arm.paper()))
    if isinstance(model, MultiSectionArm):
        return model
    if isinstance(model, Arm):
        return MultiSectionArm((model,))
    raise TypeError(f"model must be a MultiSectionArm or an Arm (got {type(model).__name__})")


class _MultiSectionController(CompiledController):
    """A compiled controller on the 3N coordinates of a `MultiSectionArm`.

    ``model`` is the `MultiSectionArm`; ``one`` the one-section controller of the same class
    and options on section 1 (it validates the options and packs ``params``: one packing for
    both kernels).
    """

    _ws = None

    def __init__(self, model, one: CompiledController):
        # Controller.__init__ wants an Arm: the checks of p_range are the one-section
        # controller's (done in `one`); the model is the N-section one
        self.model = _as_multi(model)
        self.p_range = one.p_range
        self.one = one

    @property
    def n_sections(self) -> int:
        return self.model.n_sections

    @property
    def params(self) -> np.ndarray:
        return self.one.params

    def _vec(self, x, name):
        m = 3 * self.n_sections
        arr = np.ascontiguousarray(x, dtype=np.float64)
        if arr.shape != (m,):
            raise ValueError(f"{name} must have shape ({m},) for {self.n_sections} sections "
                             f"(got {arr.shape})")
        return arr

    def step(self, state, t, dt, q, qd, q_ref, qd_ref, qdd_ref) -> np.ndarray:
        """Actuator forces tau (3N,) [N] for one control period; updates `state` in place.

        As `Controller.step` with (3N,) arrays (stacked sections, base first).
        """
        if self._ws is None:
            self._ws = ctrl_workspace_n(self.n_sections)
        n_state = self._n_state
        if not (isinstance(state, np.ndarray) and state.dtype == np.float64
                and state.shape == (n_state,) and state.flags.c_contiguous):
            raise ValueError(f"state must be a C-contiguous float64 array of shape ({n_state},)"
                             " (from initial_state(); it is updated in place)")
        tau = np.empty(3 * self.n_sections)
        controller_step_n(self.kind, self.params, self.model.vector, state, float(t),
                          float(dt), self._vec(q, "q"), self._vec(qd, "qd"),
                          (self._vec(q_ref, "q_ref"), self._vec(qd_ref, "qd_ref"),
                           self._vec(qdd_ref, "qdd_ref")), tau, self._ws)
        return tau

    def pressures(self, tau) -> tuple[np.ndarray, int]:
        """Pressures (3N,) [Pa] realising tau = A_eff p (each section's A_eff) in the range,
        and the saturation count."""
        tau = self._vec(tau, "tau")
        p = np.empty(3 * self.n_sections)
        n = 0
        for j, sec in enumerate(self.model.sections):
            out = np.empty(3)
            n += force_to_pressure(np.ascontiguousarray(tau[3 * j:3 * j + 3]),
                                   sec.vector[P_AEFF], self.p_range[0], self.p_range[1], out)
            p[3 * j:3 * j + 3] = out
        return p, int(n)

    def gains(self) -> dict:
        return self.one.gains()

    def describe(self) -> dict:
        return {"name": self.name, "class": type(self).__name__, "gains": self.gains(),
                "p_range": list(self.p_range),
                "model": {"sections": [s.to_dict() for s in self.model.sections]}}


class MultiSectionPDFL(_MultiSectionController):
    """PD + feedback linearisation (paper Eq. 12) for an N-section arm.

    Parameters
    ----------
    model : MultiSectionArm or Arm
        Nominal model (M, C, D, K, G of all sections); default two paper sections.
    k_p, k_d, coriolis, p_range
        As `PDFL` (Table I gains by default).
    """

    name = "PDFL"
    kind = PDFL_KIND
    _n_state = 0

    def __init__(self, model=None, k_p: float = 30.0 ** 2, k_d: float = 60.0,
                 coriolis: bool = True, p_range=DEFAULT_P_RANGE):
        ms = _as_multi(model)
        super().__init__(ms, PDFL(ms.sections[0], k_p=k_p, k_d=k_d, coriolis=coriolis,
                                  p_range=p_range))
        self.k_p, self.k_d, self.coriolis = self.one.k_p, self.one.k_d, self.one.coriolis

    def initial_state(self) -> np.ndarray:
        return np.zeros(0)


class MultiSectionAP(_MultiSectionController):
    """Adaptive passivity control (paper Eqs. 13-17) for an N-section arm.

    Parameters
    ----------
    model : MultiSectionArm or Arm
        Nominal model: M and G as is; its K and D (3N each) seed the estimates.
    Lambda, k_g, Gamma_K, Gamma_D, coriolis, sigma, bounds, p_range
        As `AdaptivePassivity` (Table I gains by default; C dropped by default).
    theta0 : (6N,) float, optional
        Initial estimates (Khat_1..3N, Dhat_1..3N); default the model's K and D.
    """

    name = "AP"
    kind = AP_KIND

    def __init__(self, model=None, Lambda: float = 8.0, k_g: float = 8.0,
                 Gamma_K: float = 1e-5, Gamma_D: float = 1e-2, coriolis: bool = False,
                 sigma: float = 0.0, bounds=None, theta0=None, p_range=DEFAULT_P_RANGE):
        ms = _as_multi(model)
        super().__init__(ms, AdaptivePassivity(
            ms.sections[0], Lambda=Lambda, k_g=k_g, Gamma_K=Gamma_K, Gamma_D=Gamma_D,
            coriolis=coriolis, sigma=sigma, bounds=bounds, p_range=p_range))
        one = self.one
        self.Lambda, self.k_g, self.Gamma_K, self.Gamma_D = (one.Lambda, one.k_g, one.Gamma_K,
                                                             one.Gamma_D)
        self.coriolis, self.sigma, self.bounds = one.coriolis, one.sigma, one.bounds
        m = 3 * ms.n_sections
        if theta0 is None:
            theta0 = [*(k for s in ms.sections for k in s.stiffness),
                      *(d for s in ms.sections for d in s.damping)]
        theta0 = np.asarray(theta0, dtype=float)
        if theta0.shape != (2 * m,) or not np.all(np.isfinite(theta0)):
            raise ValueError(f"theta0 must be {2 * m} finite numbers (Khat_1..{m} [N/m], "
                             f"Dhat_1..{m} [N s/m]) for {ms.n_sections} sections "
                             f"(got shape {theta0.shape})")
        self.theta0 = theta0
        self._n_state = 2 * m
        self.state_names = tuple(f"Khat_{i + 1}" for i in range(m)) + tuple(
            f"Dhat_{i + 1}" for i in range(m))

    def initial_state(self) -> np.ndarray:
        return self.theta0.copy()

    def gains(self) -> dict:
        return {**self.one.gains(), "theta0": self.theta0.tolist()}


def make_multisection_controller(name: str, model=None, **options):
    """Build an N-section controller by its CLI name: ``ap`` or ``pdfl``."""
    key = name.lower()
    if key in ("ap", "adaptive", "adaptive-passivity"):
        return MultiSectionAP(model, **options)
    if key == "pdfl":
        return MultiSectionPDFL(model, **options)
    raise ValueError(f"unknown controller {name!r}; choose 'ap' or 'pdfl'")
