"""softarm: dynamic control of pneumatic soft robotic arms.

Piecewise-constant-curvature kinematics, Euler–Lagrange dynamics with Bouc–Wen hysteresis,
PD + feedback linearisation and adaptive passivity control, a simulated rig, and the tools
to run the same controllers on real hardware.
"""

from ._version import __version__

__all__ = ["Arm", "MultiSectionArm", "MultiSectionPDFL", "MultiSectionAP", "MultiSectionRig",
           "simulate_multisection", "FigureEight3D", "study_multisection", "__version__",
           "paper", "track", "excite", "identify", "validate_kinematics", "run_robustness",
           "run_sweep", "calibrate", "animate_run", "serve_sim", "rig_run", "load_model",
           "TimeResponse", "MissingSignalError"]

#: the Python API (`softarm.api`), one function per command, imported on first use so that
#: ``import softarm`` stays cheap
_API = ("paper", "track", "excite", "identify", "validate_kinematics", "run_robustness",
        "run_sweep", "calibrate", "animate_run", "serve_sim", "rig_run", "load_model")
#: the model classes, likewise imported on first use (PEP 562): ``import softarm`` and
#: ``softarm --help`` load neither numba nor the model until something needs them
_LAZY = {"Arm": ".model.parameters", "MultiSectionArm": ".model.multisection",
         "MultiSectionPDFL": ".control", "MultiSectionAP": ".control",
         "MultiSectionRig": ".twin.multisection_sim", "simulate_multisection": ".twin.multisection_sim",
         "FigureEight3D": ".model.multisection_references",
         "study_multisection": ".experiments.multisection_study",
         "TimeResponse": ".results", "MissingSignalError": ".results"}


def __getattr__(name: str):
    if name in _API:
        from . import api
        return getattr(api, name)
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'softarm' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_API) | set(_LAZY))


def warmup() -> None:
    """Compile (or load from the numba cache) the kernels of the core model."""
    import numpy as np

    from softarm.model.parameters import Arm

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
