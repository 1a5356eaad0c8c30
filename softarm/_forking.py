"""Fork safety for the worker pools that draw figures (study, report, multi-section study).

A forked child inherits its parent's open font files: matplotlib's cached ``FT2Font``
objects read their font through file objects whose descriptors the child *shares* with the
parent and with its sibling workers, seek position included. Two workers drawing text at once
then read each other's glyph bytes (FreeType: "FT_Load_Glyph ... invalid outline"). This
happens whenever the parent drew any text before forking -- a notebook that plotted, a test
session. `fresh_fonts_after_fork` makes every forked child forget those objects (matplotlib's
font, mathtext and text-metric caches, and the figure and renderer caches modules register
with `on_fork`), so each worker opens its own font files.
"""

from __future__ import annotations

import gc
import os
import sys

_RESETS: list = []
_REGISTERED = False
#: whether `hold_collector` turned the cyclic garbage collector off (and nothing released it)
_HELD = False


def hold_collector() -> None:
    """Turn the cyclic garbage collector off for a command's start-up (the ``softarm`` program
    calls this first; library code never does).

    Start-up makes a few hundred thousand long-lived objects (numba, matplotlib, the kernels'
    types) and next to no cyclic garbage, yet each of the collector's full passes walks all of
    them, ever more as they grow: four passes of ~0.04 s in `softarm paper`'s start-up. And a
    full pass in a forked worker writes to every inherited object's header, copying the
    parent's memory page by page. `release_collector` ends the hold. Measured on `softarm
    paper` (2-core VM, 5 interleaved runs each): 4.68 -> 4.10 s of CPU (median).
    """
    global _HELD
    if gc.isenabled():
        gc.disable()
        _HELD = True


def release_collector() -> None:
    """End `hold_collector`'s hold: freeze what start-up made (`gc.freeze`: the collector skips
    those objects from now on, in this process and in workers forked later) and turn the
    collector on again. Call it once start-up is over, before forking workers.

    A no-op unless `hold_collector` holds the collector: library users' processes are never
    frozen (their garbage cycles would then live for good).
    """
    global _HELD
    if _HELD:
        _HELD = False
        gc.freeze()
        gc.enable()


def on_fork(reset) -> None:
    """Call `reset()` in every forked child (a module's own cached figures, renderers)."""
    if reset not in _RESETS:
        _RESETS.append(reset)


def _in_child() -> None:
    fm = sys.modules.get("matplotlib.font_manager")
    if fm is not None and hasattr(fm, "_get_font"):
        fm._get_font.cache_clear()
    mt = sys.modules.get("matplotlib.mathtext")
    if mt is not None and hasattr(getattr(mt, "MathTextParser", None), "_parse_cached"):
        mt.MathTextParser._parse_cached.cache_clear()
    txt = sys.modules.get("matplotlib.text")
    for name in ("_get_text_metrics_with_cache_impl",):
        f = getattr(txt, name, None) if txt is not None else None
        if f is not None and hasattr(f, "cache_clear"):
            f.cache_clear()
    for reset in _RESETS:
        reset()


def fresh_fonts_after_fork() -> None:
    """Register (once) the child-side reset; call before forking a pool that draws."""
    global _REGISTERED
    if not _REGISTERED and hasattr(os, "register_at_fork"):
        os.register_at_fork(after_in_child=_in_child)
        _REGISTERED = True
