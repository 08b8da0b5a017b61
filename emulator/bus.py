"""Thin Zenoh shell: session configs for the router and its clients.

Only I/O lives here; nothing in the pure cores imports it. Tests and processes open
sessions on explicit loopback endpoints with multicast scouting off, so nothing joins
another run's router by discovery (docs/architecture.md "Keys").
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
from typing import Any

import zenoh

from emulator.errors import ConfigError, ProtocolError
from emulator.keys import Keys
from emulator.protocol import DropCounter, Message, try_decode

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: the per-run secret `swarmemu run` gives every process it starts (docs/reliability.md)
ENV_RUN_SECRET = "SWARMEMU_RUN_SECRET"
#: Zenoh lease (ms): a peer silent this long is disconnected. Long, so that a stalled
#: (SIGSTOPped, swapped-out) process keeps its session and its liveliness tokens: a dead
#: process still leaves at once (its socket closes), a frozen agent is dropped by the
#: barrier's own timeout, and an infrastructure stall just pauses a lockstep run.
LEASE_MS = 60_000
MAC_BYTES = 16
#: keys operators write from outside a run (validated on their own): never signed
UNSIGNED_SUFFIXES = ("/netem/set",)
UNSIGNED_PARTS = ("/fault/",)


_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})"
                       r"(#.*)?$|^unixsock-stream/.+$")


def check_endpoint(value: str, option: str = "--connect") -> str:
    """A Zenoh endpoint such as tcp/127.0.0.1:7447 (ConfigError naming ``option``)."""
    m = _ENDPOINT.match(value)
    if not m or (m.group(3) is not None and not 1 <= int(m.group(3)) <= 65535):
        raise ConfigError(f"{option} {value!r}: expected a Zenoh endpoint like "
                          "tcp/127.0.0.1:7447 (tcp|udp|tls|quic|ws/<host>:<port 1-65535>)")
    return value


def _base_config(mode: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false" if mode == "client" else "true")
    conf.insert_json5("transport/link/tx/lease", str(LEASE_MS))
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


class RunSigner:
    """Signs and checks the samples of one run: an HMAC-SHA256 (truncated to 16 bytes) of
    key and payload with the run's secret, carried as the sample's attachment.

    Every process of a run holds the secret (`swarmemu run` passes it in the environment,
    never on a command line or the wire); an outside client does not, so nothing it puts
    on a run's keys -- garbage or a well-formed lie -- is taken for a run's own message.
    Without a secret (processes started by hand or by compose without one) nothing is
    signed or checked. Operator keys (``netem/set``, ``fault/...``) are never signed."""

    def __init__(self, secret: str | None) -> None:
        self.secret = secret.encode() if secret else None

    @classmethod
    def from_env(cls) -> RunSigner:
        return cls(os.environ.get(ENV_RUN_SECRET) or None)

    @property
    def enabled(self) -> bool:
        return self.secret is not None

    @staticmethod
    def exempt(key: str) -> bool:
        return key.endswith(UNSIGNED_SUFFIXES) or any(p in key for p in UNSIGNED_PARTS)

    def mac(self, key: str, payload: bytes) -> bytes | None:
        if self.secret is None or self.exempt(key):
            return None
        return hmac.new(self.secret, key.encode() + b"\0" + payload,
                        hashlib.sha256).digest()[:MAC_BYTES]

    def check(self, key: str, payload: bytes, attachment: bytes | None) -> bool:
        """True when the sample is the run's own (or nothing is checked)."""
        want = self.mac(key, payload)
        return want is None or (attachment is not None and hmac.compare_digest(want, attachment))

    def check_sample(self, sample: zenoh.Sample) -> bool:
        if self.secret is None:
            return True
        att = sample.attachment
        return self.check(str(sample.key_expr), sample.payload.to_bytes(),
                          att.to_bytes() if att is not None else None)


_SIGNER: RunSigner | None = None


def signer() -> RunSigner:
    """This process's signer (from SWARMEMU_RUN_SECRET, read once)."""
    global _SIGNER
    if _SIGNER is None:
        _SIGNER = RunSigner.from_env()
    return _SIGNER


class SignedPublisher:
    """A Zenoh publisher whose ``put`` signs each payload (when the run has a secret)."""

    def __init__(self, pub: zenoh.Publisher, key: str, run_signer: RunSigner) -> None:
        self._pub = pub
        self.key = key
        self._signer = run_signer

    def put(self, payload: bytes) -> None:
        mac = self._signer.mac(self.key, payload)
        if mac is None:
            self._pub.put(payload)
        else:
            self._pub.put(payload, attachment=mac)

    def undeclare(self) -> None:
        self._pub.undeclare()


def declare_publisher(session: zenoh.Session, key: str, lockstep: bool) -> SignedPublisher:
    """Lockstep publishers block when a queue is full (Zenoh's default for puts is to
    drop): a lost frame input would stall the barrier or leave a hole in the log.
    Realtime keeps the default: late data is worth less than a stalled swarm."""
    if lockstep:
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    else:
        pub = session.declare_publisher(key)
    return SignedPublisher(pub, key, signer())


class Unsigned(ProtocolError):
    """A sample on a run's key without that run's signature (an outside client)."""


def decode_sample(sample: zenoh.Sample, cls: type[Message], drops: DropCounter,
                  owner_in_key: bool = False) -> Any:
    """The message in a sample, or None after counting the drop (``try_decode``): not
    signed by this run, not decodable, or (``owner_in_key``) its ``id`` is not the agent
    id in ``.../agent/<id>/...``."""
    key = str(sample.key_expr)
    if not signer().check_sample(sample):
        drops.drop(key, Unsigned(f"{cls.TYPE} on {key} is not signed by this run"))
        return None
    msg = try_decode(cls, sample.payload.to_bytes(), key, drops)
    if msg is not None and owner_in_key and Keys.agent_id(key) != msg.id:
        drops.drop(key, ProtocolError(f"{cls.TYPE} of agent {msg.id} published on {key}"))
        return None
    return msg
