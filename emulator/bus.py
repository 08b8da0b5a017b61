"""Thin Zenoh shell: session configs for the router and its clients.

Only I/O lives here; nothing in the pure cores imports it. Tests and processes open
sessions on explicit loopback endpoints with multicast scouting off (STYLE.md).
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _base_config(mode: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false" if mode == "client" else "true")
    return conf


def client_config(connect: str = DEFAULT_ENDPOINT) -> zenoh.Config:
    """A client that talks only to the router at ``connect``."""
    conf = _base_config("client")
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("listen/endpoints", "[]")
    return conf


def router_config(listen: str = DEFAULT_ENDPOINT, extra: dict[str, Any] | None = None) -> zenoh.Config:
    """An embedded router listening on ``listen`` (loopback by default)."""
    conf = _base_config("router")
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("adminspace/enabled", "false")
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_client(connect: str = DEFAULT_ENDPOINT) -> zenoh.Session:
    return zenoh.open(client_config(connect))


def declare_publisher(session: zenoh.Session, key: str, lockstep: bool) -> zenoh.Publisher:
    """Lockstep publishers block when a queue is full (Zenoh's default for puts is to
    drop): a lost frame input would stall the barrier or leave a hole in the log.
    Realtime keeps the default: late data is worth less than a stalled swarm."""
    if lockstep:
        return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    return session.declare_publisher(key)
