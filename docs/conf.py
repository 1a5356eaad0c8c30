"""Sphinx configuration of the softarm documentation (API reference, tutorial, guides).

Build: ``sphinx-build -W -b html docs docs/_build/html`` (warnings are errors; CI runs it
through ``tests/test_docs.py``). Nothing is fetched at build time: no intersphinx, no remote
images, no executed notebooks.
"""

import os
import sys
from pathlib import Path

# the source tree's softarm, ahead of any installed copy
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import softarm  # noqa: E402

project = "softarm"
author = "the softarm authors"
copyright = "the softarm authors, MIT licence"
release = softarm.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "numpydoc",
    "myst_parser",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# numpydoc: parameters tables from the numpydoc docstrings; members are listed by autodoc
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_validation_checks = set()

autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "none"           # the numpydoc sections say the types, with units
# `name` in the docstrings: a Python object when it resolves, plain code otherwise
default_role = "py:obj"
nitpicky = False

myst_enable_extensions = ["colon_fence"]
myst_heading_anchors = 3

# no network, at build time or when reading: no intersphinx, no MathJax (the equations are
# written in plain text, as in the docstrings)
html_theme = "alabaster"
html_title = f"softarm {release}"
html_static_path = []
html_theme_options = {"description": "Dynamic control of pneumatic soft robotic arms",
                      "page_width": "1240px", "sidebar_width": "260px",
                      "fixed_sidebar": True}
suppress_warnings = []

os.environ.setdefault("MPLBACKEND", "Agg")


def setup(app):
    # docs/rig-protocol.md's test vectors are ```hex blocks (tests/test_rig_protocol.py reads
    # them by that tag); Pygments has no hex lexer: show them as plain text
    from pygments.lexers.special import TextLexer

    app.add_lexer("hex", TextLexer)
