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


def test_bench_paper_reports_median_cpu_with_its_range_and_the_output_size():
    import json

    result = CliRunner().invoke(main, ["bench", "--json", "--quick", "--only", "paper"])
    assert result.exit_code == 0, result.output
    fig = json.loads(result.output)
    lo, hi = fig["paper_warm_cpu_range_s"]
    assert 0 < lo <= fig["paper_warm_cpu_s"] <= hi
    assert fig["paper_warm_s"] > 0
    # a 4 s study still writes its 12 logs, figures and report
    assert 1.0 < fig["paper_output_mb"] < 20.0


def test_paper_summary_takes_medians_and_the_cpu_range():
    from softarm.bench import _paper_summary

    fig = _paper_summary([4.0, 9.0, 5.0], [6.5, 5.0, 7.5], [16e6, 16e6, 17e6])
    assert fig["paper_warm_s"] == 5.0 and fig["paper_warm_cpu_s"] == 6.5
    assert fig["paper_warm_cpu_range_s"] == [5.0, 7.5]
    assert fig["paper_output_mb"] == 16.0


def test_bench_table_prints_a_range_as_two_numbers(monkeypatch):
    import softarm.bench as b

    monkeypatch.setattr(b, "run", lambda *a, **k: {"paper_warm_cpu_range_s": [4.4837, 4.6533]})
    result = CliRunner().invoke(main, ["bench", "--only", "paper"])
    assert result.exit_code == 0, result.output
    assert "4.484–4.653" in result.output


def test_bench_host_reports_the_yardstick_and_the_load():
    import json

    result = CliRunner().invoke(main, ["bench", "--json", "--quick", "--only", "host"])
    assert result.exit_code == 0, result.output
    fig = json.loads(result.output)
    assert fig["host_reference_cpu_s"] > 0 and fig["host_cpus"] >= 1
    assert fig["host_load_1min"] >= 0
