"""Fork safety for the worker pools that draw figures (study, report, multi-section study).

A forked child inherits its parent's open font files: matplotlib's cached ``FT2Font``
objects read their font through file objects whose descriptors the child *shares* with the
parent and with its sibling workers, seek position included. Two workers drawing text at once
then read each other's glyph bytes (FreeType: "FT_Load_Glyph ... invalid outline"). This
happens whenever the parent drew any text before forking -- a notebook that plotted, a test
session. `fresh_fonts_after_fork` makes every forked child forget those objects (matplotlib's
font, mathtext and text-metric caches, and the figure and renderer caches modules register
with `on_fork`), so each worker opens its own font files.

The ``softarm`` program also holds the cyclic garbage collector off while it starts up and
freezes what start-up made before forking (`hold_collector`, `release_collector`): fewer
full collections in the parent, and none that write to every inherited page in a worker.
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
    """Turn the cyclic garbage collector off for a command's start-up (`softarm.cli.run`, the
    ``softarm`` program, calls this first; library code never does).

    A warm start-up makes a few hundred thousand long-lived objects (numba, matplotlib, the
    kernels' types) and next to no cyclic garbage (6 000 unreachable objects out of 200 000 at
    `softarm paper`'s fork), yet each of the collector's full passes walks all of them, ever
    more as they grow: four passes of ~0.04 s in `softarm paper`'s start-up. And a full pass
    in a forked worker writes to every inherited object's header, copying the parent's memory
    page by page. `release_collector` ends the hold. Measured on `softarm paper` (2-core VM,
    five interleaved runs of ``python -m softarm.cli paper`` with and without the hold):
    5.19 -> 4.63 s of CPU, median, parent and workers.

    A command that compiles kernels (an empty numba cache) makes cyclic garbage: it should
    end the hold before compiling (the group callback of `softarm.cli._main` does, for
    `paper` on a cold cache).
    """
    global _HELD
    if gc.isenabled():
        gc.disable()
        _HELD = True


def release_collector(*, freeze: bool = True) -> None:
    """End `hold_collector`'s hold and turn the collector on again; with `freeze` (once
    start-up is over, before forking workers) first freeze what start-up made (`gc.freeze`:
    the collector skips those objects from now on, in this process and in workers forked
    later). ``freeze=False`` for a program that stops before its command ran (``--help``).

    A no-op unless `hold_collector` holds the collector: library users' processes are never
    frozen (their garbage cycles would then live for good).
    """
    global _HELD
    if _HELD:
        _HELD = False
        if freeze:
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
