"""Adaptive passivity control, the paper's proposed controller (Eqs. 13–17).

    v = qd_d - Lambda e,   a = vdot = qdd_d - Lambda edot,   r = qd - v = edot + Lambda e
    tau = M(q) a + C(q, qd) v + G(q) - K_G r + Khat q + Dhat v                  (Eq. 13)
    Y = [diag(q), diag(v)],  thetahat = [Khat_1..3, Dhat_1..3]                 (Eqs. 14–15)
    thetahat_dot = -Gamma^-1 Y^T r,  Gamma = diag(G_K, G_K, G_K, G_D, G_D, G_D)  (Eqs. 16–17)

with e = q - q_d. As in the paper's experiments, C is dropped by default (``coriolis=False``)
and M, G are the nominal ones, not adapted; only stiffness and damping are. Options the paper
discusses: ``coriolis=True`` keeps C v; ``sigma > 0`` adds the sigma-modification of the
earlier simulation study, thetahat_dot = -Gamma^-1 (Y^T r + sigma thetahat); ``bounds`` projects
the estimates onto [K_lo, K_hi] x [D_lo, D_hi].

The sign of the update is right: with V = 1/2 r^T M r + 1/2 thetatilde^T Gamma thetatilde,
Vdot = -r^T (D + K_G) r for a perfect model (docs/model.md §8). The estimates are integrated with
the explicit Euler rule over each control period, as a 1 kHz real-time target does.
"""

from __future__ import annotations

import numpy as np

from softarm.model.parameters import Arm
from .base import DEFAULT_P_RANGE, CompiledController
# the compiled law lives in the package's leaf module; re-exported here
from .laws import AP_KIND, ap_step

__all__ = ["AdaptivePassivity", "ap_step", "AP_KIND"]

class AdaptivePassivity(CompiledController):
    """Adaptive passivity control (paper Eqs. 13–17), Table I gains by default.

    Parameters
    ----------
    model : Arm
        Nominal model: M and G are used as is; its K and D seed the estimates.
    Lambda : float
        Sliding-variable gain [1/s] (Table I: 8).
    k_g : float
        Robust gain K_G = k_g I [N s/m] (Table I: 8).
    Gamma_K, Gamma_D : float
        Adaptation gains of stiffness and damping (Table I: 1e-5, 1e-2); the update speed is
        their inverse.
    coriolis : bool
        Keep C(q, qd) v in the law (the paper dropped it: default False).
    sigma : float
        Sigma-modification leakage (0 = off, as in the paper's experiments).
    bounds : ((K_lo, K_hi), (D_lo, D_hi)) or None
        Projection of the estimates [N/m], [N s/m].
    theta0 : (6,) float, optional
        Initial estimates (Khat_1..3, Dhat_1..3); default the nominal model's K and D.
    p_range : (float, float)
        Realisable pressures [Pa].
    """

    name = "AP"
    kind = AP_KIND
    state_names = ("Khat_1", "Khat_2", "Khat_3", "Dhat_1", "Dhat_2", "Dhat_3")

    def __init__(self, model: Arm | None = None, Lambda: float = 8.0, k_g: float = 8.0,
                 Gamma_K: float = 1e-5, Gamma_D: float = 1e-2, coriolis: bool = False,
                 sigma: float = 0.0, bounds=None, theta0=None, p_range=DEFAULT_P_RANGE):
        super().__init__(model if model is not None else Arm.paper(), p_range)
        for name, val in (("Lambda", Lambda), ("k_g", k_g), ("Gamma_K", Gamma_K),
                          ("Gamma_D", Gamma_D)):
            if not val > 0:
                raise ValueError(f"AdaptivePassivity {name} must be > 0 (got {val!r})")
        if not sigma >= 0:
            raise ValueError(f"AdaptivePassivity sigma must be >= 0 (got {sigma!r})")
        self.Lambda, self.k_g = float(Lambda), float(k_g)
        self.Gamma_K, self.Gamma_D = float(Gamma_K), float(Gamma_D)
        self.coriolis, self.sigma = bool(coriolis), float(sigma)
        if bounds is None:
            b = (0.0, 0.0, 0.0, 0.0, 0.0)
        else:
            (klo, khi), (dlo, dhi) = bounds
            if not (klo <= khi and dlo <= dhi):
                raise ValueError(f"AdaptivePassivity bounds must be ordered (got {bounds!r})")
            b = (1.0, float(klo), float(khi), float(dlo), float(dhi))
        self.bounds = bounds
        self._params = np.array([self.Lambda, self.k_g, self.Gamma_K, self.Gamma_D,
                                 float(self.coriolis), self.sigma, *b])
        if theta0 is None:
            theta0 = [*self.model.stiffness, *self.model.damping]
        theta0 = np.asarray(theta0, dtype=float)
        if theta0.shape != (6,):
            raise ValueError(f"theta0 must have shape (6,) (got {theta0.shape})")
        self.theta0 = theta0

    @property
    def params(self) -> np.ndarray:
        return self._params

    def initial_state(self) -> np.ndarray:
        return self.theta0.copy()

    def gains(self) -> dict:
        return {"Lambda": self.Lambda, "k_g": self.k_g, "Gamma_K": self.Gamma_K,
                "Gamma_D": self.Gamma_D, "coriolis": self.coriolis, "sigma": self.sigma,
                "bounds": self.bounds, "theta0": self.theta0.tolist()}
