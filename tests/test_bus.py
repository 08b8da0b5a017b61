"""Zenoh session settings of every process (emulator/bus.py), through a real router."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from typing import Any

from conftest import ROOT

from emulator import bus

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


def test_a_process_started_beside_its_router_retries_soon_and_quietly(
        monkeypatch, caplog) -> None:  # type: ignore[no-untyped-def]
    """SWARMEMU_ROUTER_STARTING (set by `swarmemu run` for the processes it starts while
    its router starts): retries after 20 ms, doubling up to 0.2 s, no warning for 10 s;
    without it, every 0.5 s with a warning at once. The attempts are counted on a port
    where nothing listens (the real zenoh.open, wrapped)."""
    import logging
    import time

    import pytest

    from emulator import bus
    from emulator.errors import ProcessError
    from emulator.launcher import free_port

    real_open = bus.zenoh.open
    times: list[float] = []

    def counting_open(conf):  # type: ignore[no-untyped-def]
        times.append(time.monotonic())
        return real_open(conf)

    monkeypatch.setattr(bus.zenoh, "open", counting_open)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    for starting in (True, False):
        times.clear()
        caplog.clear()
        if starting:
            monkeypatch.setenv(bus.ENV_ROUTER_STARTING, "1")
        else:
            monkeypatch.delenv(bus.ENV_ROUTER_STARTING, raising=False)
        with caplog.at_level(logging.WARNING, logger="swarmemu"), pytest.raises(ProcessError):
            bus.open_client(endpoint, timeout_s=1.2)
        gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
        warned = any("waiting for the Zenoh router" in r.getMessage() for r in caplog.records)
        if starting:
            assert 7 <= len(times) <= 10, gaps  # 0, .02, .06, .14, .30, .50, .70, .90, 1.1
            assert gaps[0] < 0.1 and max(gaps) < 0.3, gaps
            assert not warned
        else:
            assert 2 <= len(times) <= 4 and gaps[0] > 0.4 and gaps[1] > 0.4, gaps  # last: what is left
            assert warned


def test_every_session_has_room_for_a_frames_burst() -> None:
    """Zenoh's data queue per link: 16 batches instead of its default 2, in clients and
    routers alike. With 2, a realtime run of 50 UAVs (UVDAR) dropped 2-4% of the
    odometries on their way to the launcher, and agents skipped control steps
    (docs/decisions.md, "Room for a frame's burst")."""
    from emulator import bus
    assert bus.TX_QUEUE_BATCHES == 16
    for conf in (bus.client_config("tcp/127.0.0.1:7447"), bus.router_config("tcp/127.0.0.1:7447")):
        assert conf.get_json("transport/link/tx/queue/size/data") == "16"
        assert conf.get_json("transport/link/tx/queue/size/data_high") == "2"  # the rest: Zenoh's


def test_a_stop_while_waiting_for_the_router_says_so_not_the_timeout() -> None:
    """SIGTERM while a process retries the router: its error says it was stopped after
    the time it really waited, not that no router answered within the whole timeout."""
    import threading
    import time

    import pytest

    from emulator import bus
    from emulator.errors import ProcessError
    from emulator.launcher import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    threading.Timer(0.6, stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(ProcessError) as err:
        bus.open_client(endpoint, timeout_s=30.0, stop=stop)
    waited = time.monotonic() - t0
    assert waited < 5.0
    text = str(err.value)
    assert text.startswith(f"stopped while waiting for the Zenoh router at {endpoint} (")
    assert text.endswith("s of run.connect_timeout_s=30 s)")
    shown = float(text.split("(")[1].split(" s of")[0])
    assert 0.5 <= shown <= waited + 0.1
    assert "no Zenoh router accepted" not in text


def test_a_router_stops_on_a_sigterm_that_one_of_zenohs_threads_took() -> None:
    """A review: a process-directed SIGTERM that the kernel hands to one of Zenoh's threads
    never woke the router's main thread (an Event.wait() with no timeout), so it ran on;
    orphaned when its launcher was SIGKILLed (PR_SET_PDEATHSIG sends that SIGTERM)."""
    import ctypes
    import signal
    import socket
    import time
    from pathlib import Path

    from conftest import swarmemu_cmd

    from emulator.launcher import free_port

    port = free_port()
    proc = subprocess.Popen(swarmemu_cmd("router", "--listen", f"tcp/127.0.0.1:{port}"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30
        while True:  # up: its port answers
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        others = [int(t.name) for t in Path(f"/proc/{proc.pid}/task").iterdir()
                  if int(t.name) != proc.pid]
        assert others  # Zenoh's runtime threads
        assert ctypes.CDLL(None, use_errno=True).tgkill(proc.pid, others[-1],
                                                         signal.SIGTERM) == 0
        proc.wait(timeout=5)  # it waited for ever
        assert proc.returncode == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_an_operator_requests_id_is_a_short_printable_attachment_or_none() -> None:
    from types import SimpleNamespace

    def sample(att: bytes | None) -> Any:
        return SimpleNamespace(attachment=None if att is None else SimpleNamespace(
            to_bytes=lambda: att))

    assert bus.request_id(sample(b"0123abcd")) == "0123abcd"
    assert bus.request_id(sample(b"x" * bus.REQUEST_ID_MAX)) == "x" * 64
    for bad in (None, b"", b"x" * 65, b"\xff\xfe", b"a\nb", "é".encode()):
        assert bus.request_id(sample(bad)) is None, bad


def test_an_operator_request_is_answered_by_the_event_that_carries_its_id(
        router_endpoint: str) -> None:
    """`send_request` puts the text with a fresh id as its attachment and takes the first
    event whose data carries that id (and passes ``answers``); another request's answer,
    or one without an id, is not it. Real sessions on a real router."""
    from emulator.keys import Keys
    from emulator.protocol import Event

    keys = Keys("r-req")
    with bus.open_client(router_endpoint) as answerer, bus.open_client(router_endpoint) as cli:
        seen: list[tuple[bytes, str | None]] = []

        def answer(sample: Any) -> None:
            rid = bus.request_id(sample)
            seen.append((sample.payload.to_bytes(), rid))
            for data, text in (({"request_id": "other"}, "not yours"), ({}, "no id"),
                               ({"request_id": rid, "phase": "x"}, "filtered out"),
                               ({"request_id": rid, "phase": "start"}, "yours")):
                answerer.put(keys.events, Event(t=1.5, kind="fault", id=-1, text=text,
                                                data=data).encode())

        sub = answerer.declare_subscriber(keys.fault_request, answer)
        time.sleep(0.3)
        got = bus.send_request(cli, "r-req", keys.fault_request, '{"kind": "crash"}', 10.0,
                               lambda ev: ev.data.get("phase") == "start")
        assert got is not None and got.text == "yours" and got.t == 1.5
        assert seen[0][0] == b'{"kind": "crash"}' and len(seen[0][1] or "") == 16
        assert bus.send_request(cli, "r-req", keys.fault_request, "{}", 0.0) is None  # not waited
        sub.undeclare()
        time.sleep(0.2)
        assert bus.send_request(cli, "r-req", keys.fault_request, "{}", 0.5) is None  # no one
