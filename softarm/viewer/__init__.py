"""The report's interactive 3-D viewer: vendored JavaScript and CSS (package data).

``viewer.js`` is a small hand-written canvas-2D renderer (orthographic projection, orbit by
mouse drag), so the report stays self-contained and works without network access.
`softarm.io.reports` inlines both files into ``report.html``.
"""

from importlib import resources

__all__ = ["asset"]


def asset(name: str) -> str:
    """Text of a vendored file of this package (``viewer.js``, ``viewer.css``)."""
    return resources.files(__name__).joinpath(name).read_text(encoding="utf-8")
