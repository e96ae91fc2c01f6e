"""The ``rnfc-cosim`` console script: a Ctrl-C while the program is still starting is one line and exit 1."""
from __future__ import annotations

import sys


def main() -> int:
    """Import the command line and run it; a KeyboardInterrupt before a command runs is status 1.

    The command line catches a Ctrl-C once a command runs; this covers the imports and the
    argument parsing before it (numpy, scipy and fmpy take a noticeable time to import).
    """
    try:
        from .cli import main as cli_main

        return cli_main()
    except KeyboardInterrupt:
        print("rnfc-cosim: interrupted while starting; nothing was run", file=sys.stderr)
        return 1
