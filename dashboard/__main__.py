"""``python -m dashboard ...`` is ``swarmemu dashboard ...`` (one parser, in emulator/cli.py)."""

from __future__ import annotations

import sys

from emulator.cli import main

if __name__ == "__main__":
    sys.exit(main(["dashboard", *sys.argv[1:]]))
