"""Thin Zenoh shell: session configs for the router and its clients.

Only I/O lives here; nothing in the pure cores imports it. Tests and processes open
sessions on explicit loopback endpoints with multicast scouting off, so nothing joins
another run's router by discovery (docs/architecture.md "Keys").
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

from emulator.errors import ProtocolError
from emulator.keys import Keys
from emulator.protocol import DropCounter, Message, try_decode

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


def decode_sample(sample: zenoh.Sample, cls: type[Message], drops: DropCounter,
                  owner_in_key: bool = False) -> Any:
    """The message in a sample, or None after counting the drop (``try_decode``).
    ``owner_in_key``: its ``id`` must also be the agent id in ``.../agent/<id>/...``."""
    key = str(sample.key_expr)
    msg = try_decode(cls, sample.payload.to_bytes(), key, drops)
    if msg is not None and owner_in_key and Keys.agent_id(key) != msg.id:
        drops.drop(key, ProtocolError(f"{cls.TYPE} of agent {msg.id} published on {key}"))
        return None
    return msg
