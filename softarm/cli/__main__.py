"""``python -m softarm.cli``: the ``softarm`` command."""

import sys

from softarm.cli import run

if __name__ == "__main__":  # pragma: no cover
    sys.exit(run())
