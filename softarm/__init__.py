"""softarm: dynamic control of pneumatic soft robotic arms.

Piecewise-constant-curvature kinematics, Euler–Lagrange dynamics with Bouc–Wen hysteresis,
PD + feedback linearisation and adaptive passivity control, a simulated rig, and the tools
to run the same controllers on real hardware.
"""

from ._version import __version__
from .multisection import MultiSectionArm
from .parameters import Arm

__all__ = ["Arm", "MultiSectionArm", "__version__"]


def warmup() -> None:
    """Compile (or load from the numba cache) the kernels of the core model."""
    import numpy as np

    arm = Arm.paper()
    q = np.array([0.01, 0.02, 0.03])
    arm.tip_position(q)
    arm.jacobian(q)
    arm.transform(q, 0.5)
    arm.configuration(q)
    arm.inverse_kinematics(arm.tip_position(q))
    arm.mass_matrix(q)
    arm.coriolis_matrix(q, q)
    arm.gravity_vector(q)
    arm.hysteresis_rate(q, q)
    arm.forward_dynamics(q, q, q, q, q)
