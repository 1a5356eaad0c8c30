"""``python -m softarm.cli``: the ``softarm`` command."""

import sys

from softarm.cli import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
