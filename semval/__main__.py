"""``python -m semval STAGE ...``: the same command line as ``semval`` (semval.cli)."""

import sys

from semval.cli import main

if __name__ == "__main__":
    sys.exit(main())
