import numpy as np
import pytest
from click.testing import CliRunner

from softarm.cli import main
from softarm.plant import RigModel
from softarm.robustness import run_robustness, sample_rigs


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
    res = run_robustness(samples=2, spread=0.0, duration=5.0, omega=1.0, payload_kg=0.0)
    df = res.table
    ap = df[df.controller == "AP"]["mean_task_mm"].to_numpy()
    # same rig, different seeds only change sensor noise: nearly identical errors
    assert abs(ap[0] - ap[1]) < 0.05 * ap[0]
    assert set(res.summary().index) == {"AP", "PDFL"}


def test_cli_writes_files(tmp_path):
    r = CliRunner().invoke(main, ["robustness", "--samples", "2", "--duration", "4",
                                  "--jobs", "1", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    for f in ("robustness.csv", "robustness-summary.csv", "robustness.png"):
        assert (tmp_path / f).stat().st_size > 100
