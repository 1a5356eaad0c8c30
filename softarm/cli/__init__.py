"""The ``softarm`` command line (click): the group and its commands are in `_main`.

This package's ``__init__`` stays thin: ``python -m softarm.cli.rig`` (the entry point the
rig's real-time machine runs) then loads the rig commands alone, not the study, calibration
and plotting code that the full command line registers. ``softarm.cli.main`` (the console
script ``softarm.cli:run`` calls it) and every other name of `_main` are looked up on first use.
"""

from __future__ import annotations

import importlib


def run() -> None:
    """The ``softarm`` program (console script and ``python -m softarm.cli``): the command line
    with the garbage collector held off during start-up (`softarm._forking.hold_collector`;
    the group or the command releases it)."""
    from softarm._forking import hold_collector, release_collector

    hold_collector()
    try:
        from softarm.cli._main import main

        main()
    finally:
        # still held if click stopped before the group ran (--help, --version, a usage
        # error): on again, nothing frozen, for a caller that goes on
        release_collector(freeze=False)


def __getattr__(name: str):
    # PEP 562: `from softarm.cli import main` imports the full command line only then
    # (import_module, not `from softarm.cli import _main`, which would ask this hook again)
    if name.startswith("__"):
        raise AttributeError(name)
    main_module = importlib.import_module("softarm.cli._main")
    try:
        return getattr(main_module, name)
    except AttributeError:
        raise AttributeError(f"module 'softarm.cli' has no attribute {name!r}") from None
