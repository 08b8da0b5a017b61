"""Zenoh session settings of every process (emulator/bus.py), through a real router."""

from __future__ import annotations

import json
import subprocess
import sys

from conftest import ROOT

_CHILD = r"""
import json, sys, threading, time
import zenoh
from emulator import bus
endpoint, shm = sys.argv[1], sys.argv[2] == "on"
def conf():
    c = bus.client_config(endpoint)
    if shm:  # the control: Zenoh's own default
        c.insert_json5("transport/shared_memory/enabled", "true")
    return c
got = []
done = threading.Event()
with zenoh.open(conf()) as sub_s, zenoh.open(conf()) as pub_s:
    def on(sample):
        got.append(len(sample.payload.to_bytes()))
        if len(got) == 10:
            done.set()
    sub_s.declare_subscriber("t/shm/big", on)
    time.sleep(1.0)
    pub = pub_s.declare_publisher("t/shm/big", congestion_control=zenoh.CongestionControl.BLOCK,
                                  reliability=zenoh.Reliability.RELIABLE)
    for _ in range(10):
        pub.put(bytes(20_000))  # a large truth or UVDAR frame's size
    done.wait(10)
    maps = open("/proc/self/maps").read().splitlines()
print(json.dumps({"got": got, "shm_maps": sum(1 for m in maps if m.endswith(".zenoh"))}))
"""


def _child(endpoint: str, shm: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, endpoint, shm], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_sessions_use_no_shared_memory_pools(router_endpoint: str) -> None:
    # 20 kB messages arrive whole, and no Zenoh shared-memory pool (/dev/shm/*.zenoh) is
    # mapped; with Zenoh's default the same exchange maps one (the control: the probe sees)
    ours = _child(router_endpoint, "off")
    assert ours["got"] == [20_000] * 10
    assert ours["shm_maps"] == 0
    control = _child(router_endpoint, "on")
    assert control["got"] == [20_000] * 10
    assert control["shm_maps"] >= 1


#: the MAC of the test's sample (computed once; a change of algorithm or framing fails here)
KNOWN_MAC = "ce1c3a1e127e3c551db7bb83a0edc2ae"


def test_run_signer_macs_are_keyed_blake2b_of_key_and_payload_and_operator_keys_unsigned() -> None:
    import hashlib

    from emulator.bus import MAC_BYTES, RunSigner

    s = RunSigner("run-secret")
    key, payload = "swarmemu/r1/agent/3/ref", b"\x81\xa1v\x01"
    want = hashlib.blake2b(key.encode() + b"\0" + payload, key=b"run-secret",
                           digest_size=16).digest()
    assert s.mac(key, payload) == want and MAC_BYTES == 16
    # RFC 7693's keyed BLAKE2b, checked against a fixed value (not only against hashlib)
    assert s.mac(key, payload).hex() == KNOWN_MAC
    long = RunSigner("x" * 100)  # over BLAKE2b's 64-byte key: hashed to 64 bytes first
    assert long.mac(key, payload) == hashlib.blake2b(
        key.encode() + b"\0" + payload, key=hashlib.blake2b(b"x" * 100).digest(),
        digest_size=16).digest()
    assert RunSigner("y" * 64).mac(key, payload) != long.mac(key, payload)
    assert s.check(key, payload, want)
    assert not s.check(key, payload + b"x", want)  # another payload
    assert not s.check("swarmemu/r1/agent/4/ref", payload, want)  # another key
    assert not s.check(key, payload, None)
    for op in ("swarmemu/r1/netem/set", "swarmemu/r1/fault/crash"):  # operators never sign
        assert s.mac(op, payload) is None and s.check(op, payload, None)
    for i in range(5000):  # keys made up by an outside client: the per-key memo stays bounded
        assert s.mac(f"swarmemu/r1/x{i}", payload) is not None
    assert len(s._exempt) <= 4096
    assert RunSigner(None).mac(key, payload) is None and RunSigner(None).check(key, b"", None)
