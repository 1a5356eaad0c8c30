"""Every Python example of docs/api-examples.md runs (read from that file, so they cannot drift).

The README's Python examples section is the same text; each example is one ``## `softarm
CMD` `` section with one ``python`` block, and the files it saves are checked here.
"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "api-examples.md"


def sections() -> dict[str, str]:
    """``{heading: code}`` of every ``## `...` `` section's python block."""
    text = DOC.read_text(encoding="utf-8")
    out = {}
    for part in re.split(r"^## ", text, flags=re.M)[1:]:
        heading, _, body = part.partition("\n")
        blocks = re.findall(r"^```python\n(.*?)^```", body, flags=re.S | re.M)
        assert len(blocks) == 1, f"{heading}: expected one python block, found {len(blocks)}"
        out[heading.strip()] = blocks[0]
    return out


#: what each example must leave in its folder
EXPECTED = {
    "`softarm paper`": ["paper-out/report.html", "paper-out/boxplot.png", "paper-out/table.csv",
                        "paper-out/runs/AP-L5-3.parquet"],
    "`softarm track`": ["track-out/report.html", "track-out/fig-L5-3.png",
                        "track-out/runs/AP-L5-3.parquet"],
    "`softarm excite`": ["chirp.csv", "chirp.json", "chirp.png"],
    "`softarm identify`": ["chirp-identification/identified.toml",
                           "chirp-identification/identification.png"],
    "`softarm validate-kinematics`": ["chirp-kinematics/kinematic_validation.json",
                                      "chirp-kinematics/kinematic_validation.png"],
    "`softarm robustness`": ["robustness-out/robustness.csv", "robustness-out/robustness.png"],
    "`softarm sweep`": ["sweep-out/runs.parquet", "sweep-out/sweep.json",
                        "sweep-out/error-vs-omega.png"],
    "`softarm calibrate`": ["calib-out/calibrated.toml", "calib-out/report.html"],
    "`softarm animate`": ["pdfl.gif"],
    "`softarm rig serve --sim` and `softarm run`": ["rig-out/timing.json",
                                                    "rig-out/report.html"],
    "`softarm study multisection`": ["multisection-out/report.html",
                                     "multisection-out/table.csv",
                                     "multisection-out/runs/AP-8-L5-3.parquet"],
}


def test_every_command_has_an_example():
    from softarm.cli import main

    headings = " ".join(sections())
    for name, cmd in main.commands.items():
        if name == "bench":          # speed figures: no result object to speak of
            continue
        names = [f"{name} {sub}" for sub in cmd.commands] if hasattr(cmd, "commands") else [name]
        for n in names:
            assert f"`softarm {n}" in headings, f"no API example for softarm {n}"
    assert set(sections()) == set(EXPECTED)


@pytest.mark.parametrize("heading", list(EXPECTED))
def test_example_runs(heading, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    import pandas as pd
    from matplotlib.figure import Figure

    code = sections()[heading]
    namespace = {"__name__": "__main__"}
    exec(compile(code, f"{DOC.name}: {heading}", "exec"), namespace)
    for rel in EXPECTED[heading]:
        p = tmp_path / rel
        assert p.is_file() and p.stat().st_size > 0, f"{heading}: {rel} not written"
    assert capsys.readouterr().out.strip(), f"{heading}: the example printed nothing"
    # the result objects' contract: a table, a figure (and save, checked above)
    results = [v for v in namespace.values()
               if all(callable(getattr(v, m, None)) for m in ("to_pandas", "plot", "save"))]
    assert results or heading == "`softarm animate`", f"{heading}: no result object"
    for res in results:
        assert isinstance(res.to_pandas(), pd.DataFrame), type(res)
        assert isinstance(res.plot(), Figure), type(res)


def test_readme_examples_are_the_tested_ones():
    """The README's "Python API" section (if it has one) shows exactly these examples."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    m = re.search(r"^## Python API.*?$(.*?)(?=^## |\Z)", text, flags=re.S | re.M)
    if m is None:
        pytest.skip("README.md has no '## Python API' section")
    readme = re.findall(r"^```python\n(.*?)^```", m.group(1), flags=re.S | re.M)
    assert readme == list(sections().values()), \
        "README.md's Python API examples differ from docs/api-examples.md (copy them over)"
