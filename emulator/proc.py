"""Process plumbing shared by every swarm process: stop signals, logging, seeds."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading

import numpy as np

#: order in which the run seed's streams are spawned (never reorder: it changes results);
#: "sensor" is the world-side sensor of the sensing mode (UVDAR)
SEED_STREAMS = ("world", "sensor", "netem", "agents")


def seed_streams(seed: int) -> dict[str, np.random.SeedSequence]:
    """One SeedSequence per component, spawned from the run seed
    (docs/architecture.md "Determinism and seeding")."""
    children = np.random.SeedSequence(seed).spawn(len(SEED_STREAMS))
    return dict(zip(SEED_STREAMS, children, strict=True))


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM (the process then finishes cleanly)."""
    ev = threading.Event()

    def handler(signum: int, frame: object) -> None:
        ev.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return ev


def setup_logging(name: str) -> logging.Logger:
    level = os.environ.get("SWARMEMU_LOG", "WARNING").upper()
    logging.basicConfig(stream=sys.stderr, level=getattr(logging, level, logging.WARNING),
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    return logging.getLogger(f"swarmemu.{name}")
