"""Output folders of the commands: checked before any work, written whole or not at all.

A command that writes a folder (``paper``, ``track``, ``robustness``) first calls
`check_out_dir` (before simulating: an unwritable ``--out`` fails in a second, not after
minutes), then writes into a fresh staging folder next to it (``.<name>.incomplete-XXXX``,
which says what it is if a crash leaves it behind) and `staged_dir` moves it into place only
when everything is written. An earlier output folder is replaced as a whole, so figures and
logs of an earlier run are never mixed with new ones; to protect user data, only a folder that
softarm wrote (it holds the `MARKER` file, or an earlier version's ``study.json`` /
``robustness.json``) or an empty one is replaced.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

__all__ = ["MARKER", "check_out_dir", "staged_dir"]

#: file that marks a folder as a softarm output (safe to replace on a re-run)
MARKER = ".softarm-output"
_OLD_MARKERS = ("study.json", "robustness.json")


def _is_ours(path: Path) -> bool:
    return any((path / m).is_file() for m in (MARKER, *_OLD_MARKERS))


def check_out_dir(path, *, replace: bool = True) -> Path:
    """Check that `path` can become an output folder; return it as a Path.

    Parameters
    ----------
    path : str or Path
    replace : bool
        The folder will be replaced as a whole (`staged_dir`): then an existing, non-empty
        folder must be a softarm output folder.

    Raises
    ------
    ValueError
        If `path` is empty, is an existing file, is (with `replace`) an existing folder that
        softarm did not write and that is not empty, or cannot be created or written.
    """
    text = os.fspath(path)
    if not text or "\x00" in text:
        raise ValueError(f"{text!r} is not a valid folder name")
    out = Path(text)
    if replace:
        here, target = Path.cwd().resolve(), out.resolve()
        if target == here or target in here.parents:
            raise ValueError(f"{out} is (or holds) the current folder: a run replaces its output "
                             "folder as a whole; give a subfolder, e.g. --out paper-out")
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write {out}: the folder is not writable")
    if replace and out.is_dir() and any(out.iterdir()) and not _is_ours(out):
        raise ValueError(f"{out} exists and is not a softarm output folder (no {MARKER}); "
                         "it would be replaced as a whole: choose a new or empty folder")
    parent = out.absolute().parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"cannot create {out}: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write {out}: {probe} is not writable")
    return out


@contextlib.contextmanager
def staged_dir(path, command: str = "softarm"):
    """Yield a fresh staging folder; on success it replaces `path` as a whole.

    On an exception the staging folder is removed and `path` is left as it was.

    Parameters
    ----------
    path : str or Path
        The output folder (checked with `check_out_dir`).
    command : str
        Written into the `MARKER` file.
    """
    out = check_out_dir(path).absolute()
    parent = out.parent
    parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.incomplete-", dir=parent))
    umask = os.umask(0)
    os.umask(umask)
    stage.chmod(0o777 & ~umask)  # as a plain mkdir would (mkdtemp makes it private)
    try:
        (stage / MARKER).write_text(f"written by {command}\n")
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=parent))
        os.rename(out, old / out.name)
    os.rename(stage, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
