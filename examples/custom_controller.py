"""Write your own controller in plain Python and run it against the simulated rig.

    python examples/custom_controller.py [--duration S]

A controller is any object with ``initial_state()`` and ``step(state, t, dt, q, qd, q_ref,
qd_ref, qdd_ref) -> tau`` (forces [N]); subclassing `PythonController` adds the conversion to
pressures and the metadata. Here: PD with stiffness, damping and gravity feed-forward from the
nominal model, plus a slow integral term (the state) that removes the offset a model error
leaves. The same object would run on a real rig with `softarm.rig.experiment.run_experiment`.
"""

import argparse

import numpy as np

from softarm.control import AdaptivePassivity, PythonController
from softarm.model.payloads import Payload
from softarm.twin.plant import RigModel
from softarm.model.references import Circle
from softarm.twin.simulation import simulate


class PIDFeedForward(PythonController):
    """tau = K q_d + D qd_d + G(q) + M qdd_d - k_p e - k_d edot - k_i int(e)."""

    name = "PID-FF"
    state_names = ("int_e_1", "int_e_2", "int_e_3")

    def __init__(self, model, k_p=400.0, k_d=20.0, k_i=800.0):
        super().__init__(model)
        self.k_p, self.k_d, self.k_i = k_p, k_d, k_i

    def initial_state(self):
        return np.zeros(3)                  # the integral of the error [m s]

    def step(self, state, t, dt, q, qd, q_ref, qd_ref, qdd_ref):
        m = self.model
        e, ed = q - q_ref, qd - qd_ref
        state += e * dt
        return (np.asarray(m.stiffness) * q_ref + np.asarray(m.damping) * qd_ref
                + m.gravity_vector(q) + m.mass_matrix(q) @ qdd_ref
                - self.k_p * e - self.k_d * ed - self.k_i * state)

    def gains(self):
        return {"k_p": self.k_p, "k_d": self.k_d, "k_i": self.k_i}


def main(duration: float = 20.0) -> dict:
    nominal = RigModel.preset("nominal").arm
    out = {}
    for ctrl in (PIDFeedForward(nominal), AdaptivePassivity(nominal)):
        res = simulate(ctrl, "paper-rig", Circle(omega=3.0), payload=Payload.loose(0.2),
                       duration=duration, seed=0)
        m = res.metrics()
        out[ctrl.name] = m["mean_task_mm"]
        print(f"{res.label:>14}: mean task error {m['mean_task_mm']:.2f} mm, "
              f"{'stable' if res.stable else res.message}, {res.meta['wall_time_s']:.2f} s wall")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    main(ap.parse_args().duration)
