"""PD + feedback linearisation, the paper's benchmark controller (Eq. 12).

    tau = alpha tau' + beta,   tau' = qdd_d - K_d edot - K_p e,
    alpha = M(q),              beta = C(q, qd) qd + D qd + K q + G(q),

with e = q - q_d (docs/model.md §8: the sign matters), K_p = k_p I, K_d = k_d I and M, C, D, K, G
those of the *nominal* model. With a perfect model the closed loop is the linear error
dynamics  edd + k_d edot + k_p e = 0  (Table I: k_p = 30^2, k_d = 60, critically damped at
30 rad/s).
"""

from __future__ import annotations

import numpy as np

from softarm.model.parameters import Arm
from .base import DEFAULT_P_RANGE, CompiledController
# the compiled law lives in the package's leaf module; re-exported here
from .laws import PDFL_KIND, pdfl_step

__all__ = ["PDFL", "pdfl_step", "PDFL_KIND"]

class PDFL(CompiledController):
    """PD + feedback linearisation (paper Eq. 12) on the nominal model.

    Parameters
    ----------
    model : Arm
        Nominal model (M, C, D, K, G).
    k_p : float
        Proportional gain [1/s^2] (Table I: 30^2).
    k_d : float
        Derivative gain [1/s] (Table I: 60).
    coriolis : bool
        Include C(q, qd) qd in beta, as Eq. 12 writes (default True).
    p_range : (float, float)
        Realisable pressures [Pa].
    """

    name = "PDFL"
    kind = PDFL_KIND

    def __init__(self, model: Arm | None = None, k_p: float = 30.0 ** 2, k_d: float = 60.0,
                 coriolis: bool = True, p_range=DEFAULT_P_RANGE):
        super().__init__(model if model is not None else Arm.paper(), p_range)
        if not (k_p > 0 and k_d > 0):
            raise ValueError(f"PDFL gains must be > 0 (got k_p={k_p!r}, k_d={k_d!r})")
        self.k_p, self.k_d, self.coriolis = float(k_p), float(k_d), bool(coriolis)
        self._params = np.array([self.k_p, self.k_d, float(self.coriolis)])

    @property
    def params(self) -> np.ndarray:
        return self._params

    def initial_state(self) -> np.ndarray:
        return np.zeros(0)

    def gains(self) -> dict:
        return {"k_p": self.k_p, "k_d": self.k_d, "coriolis": self.coriolis}
