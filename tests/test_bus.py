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
