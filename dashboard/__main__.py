"""``python -m dashboard [--connect ENDPOINT] [--run ID]``: the dashboard without the launcher.

``swarmemu dashboard`` calls the same :func:`dashboard.app.main`.
"""

from __future__ import annotations

import argparse
import sys

from dashboard.app import main
from emulator.bus import DEFAULT_ENDPOINT
from emulator.config import load
from emulator.errors import EmulatorError


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m dashboard",
                                description="Live terminal dashboard of a running swarm.")
    p.add_argument("--connect", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                   help=f"Zenoh router to attach to (default {DEFAULT_ENDPOINT})")
    p.add_argument("--run", default=None, metavar="ID",
                   help="run id (default: the first run heard on swarm/*/clock)")
    p.add_argument("--scenario", default=None, metavar="TOML",
                   help="scenario of the run: sensing mode, D_p links and obstacles")
    p.add_argument("--no-links", action="store_true", help="start with neighbour links hidden")
    p.add_argument("--max-wall", type=float, default=None, metavar="S",
                   help="quit after this many wall seconds")
    return p.parse_args(argv)


if __name__ == "__main__":
    args = _parse(None)
    try:
        scenario = load(args.scenario) if args.scenario else None
        sys.exit(main(args.connect, args.run, scenario=scenario, show_links=not args.no_links,
                      max_wall_s=args.max_wall))
    except EmulatorError as e:
        print(f"dashboard: {e}", file=sys.stderr)
        sys.exit(2)
