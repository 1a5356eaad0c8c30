import numpy as np
import pytest
from click.testing import CliRunner

from softarm.cli import main
from softarm.twin.plant import RigModel
from softarm.experiments.robustness import run_robustness, sample_rigs


def test_sampled_rigs_stay_within_spread_and_are_seeded():
    base = RigModel.preset("paper-rig")
    a = sample_rigs(base, 30, 0.1, seed=4)
    b = sample_rigs(base, 30, 0.1, seed=4)
    assert [r.arm for r in a] == [r.arm for r in b]
    k = np.array([r.arm.stiffness for r in a]) / np.array(base.arm.stiffness)
    assert k.min() >= 0.9 and k.max() <= 1.1 and k.std() > 0.02
    with pytest.raises(ValueError, match="spread"):
        sample_rigs(base, 3, 1.5, 0)


def test_zero_spread_reproduces_the_base_rig_result():
    res = run_robustness(samples=2, spread=0.0, duration=5.0, omega=1.0, payload_kg=0.0,
                         rig="paper-rig-idealised")
    df = res.table
    ap = df[df.controller == "AP"]["mean_task_mm"].to_numpy()
    # same rig, different seeds only change sensor noise: nearly identical errors
    assert abs(ap[0] - ap[1]) < 0.05 * ap[0]
    assert set(res.summary().index) == {"AP", "PDFL"}


def test_cli_writes_files(tmp_path):
    r = CliRunner().invoke(main, ["robustness", "--samples", "2", "--duration", "4",
                                  "--jobs", "1", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    # a console table, not a raw DataFrame; the "wrote" line lists every file
    assert "median" in r.output and "unstable_fraction" not in r.output, r.output
    assert "robustness.json" in r.output.splitlines()[-1]
    for f in ("robustness.csv", "robustness-summary.csv", "robustness.png", "robustness.json"):
        assert (tmp_path / f).stat().st_size > 100


def test_summary_error_statistics_leave_out_unstable_runs():
    import pandas as pd
    from softarm.experiments.robustness import RobustnessResult
    table = pd.DataFrame({"controller": ["AP", "AP", "AP", "PDFL", "PDFL"],
                          "sample": [0, 1, 2, 0, 1],
                          "mean_task_mm": [5.0, 7.0, 90.0, 20.0, 400.0],
                          "saturated_ticks": [0, 2, 50, 1, 80],
                          "stable": [True, True, False, True, False]})
    s = RobustnessResult(scenario={}, spread=0.2, seed=0, table=table).summary()
    assert s.loc["AP", "median_task_mm_stable"] == 6.0
    assert s.loc["AP", "max_task_mm_stable"] == 7.0
    assert s.loc["PDFL", "median_task_mm_stable"] == 20.0
    assert s.loc["AP", "unstable_fraction"] == pytest.approx(1 / 3)
    assert s.loc["PDFL", "stable_runs"] == 1 and s.loc["PDFL", "samples"] == 2


def test_plot_keeps_the_unstable_fraction_out_of_the_boxes():
    import pandas as pd
    from softarm.experiments.robustness import RobustnessResult
    # a box that reaches the top of the axes: text inside the axes would overlap it
    table = pd.DataFrame({"controller": ["AP", "AP", "PDFL", "PDFL"], "sample": [0, 1, 0, 1],
                          "mean_task_mm": [5.0, 7.0, 20.0, 400.0], "saturated_ticks": [0] * 4,
                          "stable": [True, True, True, True]})
    res = RobustnessResult(scenario={"omega": 3.0, "payload_kg": 0.5}, spread=0.1, seed=0,
                           table=table)
    ax = res.plot().axes[0]
    assert not ax.texts
    labels = [t.get_text() for t in ax.get_xticklabels()]
    assert labels == ["AP\nunstable on 0% of rigs", "PDFL\nunstable on 0% of rigs"]
