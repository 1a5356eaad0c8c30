import numpy as np

from softarm.control import AdaptivePassivity
from softarm.experiments.metrics import tracking_metrics
from softarm.twin.simulation import simulate


def test_statistics_of_a_known_error():
    res = simulate(AdaptivePassivity(), "paper-rig", duration=4.0)
    # replace the measured signals by a known error pattern: 1 mm, then 3 mm, in x
    res.tip_meas = res.p_ref.copy()
    res.tip_meas[:, 0] += np.where(np.arange(res.t.size) % 2 == 0, 1e-3, 3e-3)
    res.q_meas = res.q_ref + np.array([3e-3, 4e-3, 0.0])
    m = tracking_metrics(res, transient=1.0)
    assert m["samples"] == 3000
    assert abs(m["mean_task_mm"] - 2.0) < 1e-9
    assert abs(m["std_task_mm"] - 1.0) < 1e-9
    assert abs(m["rms_task_mm"] - np.sqrt(5.0)) < 1e-9
    assert abs(m["max_task_mm"] - 3.0) < 1e-9
    assert abs(m["mean_actuator_mm"] - 5.0) < 1e-9
    assert m["stable"] is True


def test_saturation_is_counted_over_the_error_window():
    res = simulate(AdaptivePassivity(), "paper-rig", duration=4.0)
    res.saturated = np.zeros_like(res.saturated)
    res.saturated[100:110] = 1          # start-up, inside the transient
    res.saturated[2000:2005] = 2        # after it
    m = tracking_metrics(res, transient=1.0)
    assert m["saturated_ticks"] == 5 and m["saturation_events"] == 10
    assert m["saturated_ticks_total"] == 15
