"""The documentation site builds without a warning, and the tutorial's code runs.

The site (Sphinx + numpydoc + myst-parser, ``docs/conf.py``) is built with ``-W``: a warning
(a broken docstring, a dangling cross-reference, a bad code-block language) fails the test.
Nothing is downloaded (no intersphinx).
"""

import os
import re
import subprocess
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_docs_site_builds_with_warnings_as_errors(tmp_path):
    out = tmp_path / "html"
    env = dict(os.environ, MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
                        "-d", str(tmp_path / "doctrees"), str(DOCS), str(out)],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not r.stderr.strip(), r.stderr          # -q: only warnings would be printed
    for page in ("index", "tutorial", "api-examples", "reference/index", "reference/api",
                 "reference/model", "model", "identification", "rig-protocol"):
        assert (out / f"{page}.html").is_file(), page
    for page in out.rglob("*.html"):    # readable offline: no script or style from the network
        assert not re.search(r'(src|href)="https?://[^"]*\.(js|css)', page.read_text("utf-8")), page
    ref = (out / "reference" / "api.html").read_text(encoding="utf-8")
    # numpydoc rendered the API's parameter tables, and every command's function is there
    assert 'id="softarm.api.paper"' in ref and "Parameters" in ref
    for name in ("track", "excite", "identify", "validate_kinematics", "run_robustness",
                 "run_sweep", "calibrate", "animate_run", "serve_sim", "rig_run", "load_model"):
        assert f'id="softarm.api.{name}"' in ref, name


def test_tutorial_code_runs_in_order(tmp_path, monkeypatch, capsys):
    text = (DOCS / "tutorial.md").read_text(encoding="utf-8")
    blocks = re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)
    assert len(blocks) >= 6
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__main__"}
    for i, code in enumerate(blocks):
        exec(compile(code, f"tutorial.md block {i + 1}", "exec"), namespace)
    for name in ("excitation.csv", "identification/identified.toml", "boxplot.png",
                 "ap-l5-3.png", "ap-l5-3.gif", "rig-out/timing.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert "AP-L5-3" in capsys.readouterr().out
