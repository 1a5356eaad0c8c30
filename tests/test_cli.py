import json

from click.testing import CliRunner

from softarm.cli import main


def test_bench_json_prints_one_object_with_core_figures():
    result = CliRunner().invoke(main, ["bench", "--json", "--quick", "--only", "dynamics"])
    assert result.exit_code == 0, result.output
    figures = json.loads(result.output)
    assert figures["forward_dynamics_us"] > 0
    assert figures["forward_dynamics_call_us"] > figures["forward_dynamics_us"]


def test_bench_rejects_unknown_group():
    result = CliRunner().invoke(main, ["bench", "--only", "nope"])
    assert result.exit_code != 0
    assert "unknown benchmark" in result.output
