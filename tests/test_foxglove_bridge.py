"""`swarmemu foxglove`: a real Foxglove WebSocket client on a running 4-UAV swarm."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
from conftest import ROOT

from emulator.protocol import Truth

pytestmark = pytest.mark.integration


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _scene_messages(url: str, want: int, timeout_s: float
                          ) -> tuple[list[dict], dict, list[dict]]:
    """Speak the Foxglove WebSocket protocol (subprotocol foxglove.sdk.v1, the one the
    sdk serves): wait for the advertisement, subscribe to /scene and /tf, return ``want``
    decoded SceneUpdate messages, the advertised /scene channel and the FrameTransforms
    heard meanwhile."""
    import websockets

    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"],
                                  max_size=None) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        channels: dict[str, dict] = {}
        out: list[dict] = []
        tfs: list[dict] = []
        subscribed = False
        deadline = time.monotonic() + timeout_s
        while len(out) < want:
            raw = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] == "advertise":
                    for ch in msg["channels"]:
                        channels[ch["topic"]] = ch
                    if not subscribed and "/scene" in channels and "/tf" in channels:
                        subscribed = True
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": 7, "channelId": channels["/scene"]["id"]},
                            {"id": 8, "channelId": channels["/tf"]["id"]}]}))
            else:
                op, sub_id, _log_ns = struct.unpack_from("<BIQ", raw)
                assert op == 1 and sub_id in (7, 8)
                (out if sub_id == 7 else tfs).append(json.loads(raw[13:]))
        return out, channels["/scene"], tfs


def test_bridge_serves_scene_poses_that_match_the_truth(tmp_path: Path) -> None:
    import zenoh

    from emulator.bus import open_client, router_config

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    port = _free_port()
    run_id = f"fox{uuid.uuid4().hex[:8]}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    truths: dict[float, Truth] = {}
    lock = threading.Lock()

    def on_truth(sample: zenoh.Sample) -> None:
        msg = Truth.decode(sample.payload.to_bytes())
        with lock:
            truths[round(msg.t, 6)] = msg

    with zenoh.open(router_config(endpoint)):
        run = subprocess.Popen(
            [sys.executable, "-m", "emulator", "run", str(ROOT / "scenarios/thesis_exchange.toml"),
             "--clock", "realtime", "--set", "run.hover_s=2", "--duration", "120",
             "--no-dashboard", "--connect", endpoint, "--run-id", run_id,
             "--out", str(tmp_path / "out")],
            cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True)
        bridge = subprocess.Popen(
            [sys.executable, "-m", "emulator", "foxglove", "--connect", endpoint,
             "--run", run_id, "--port", str(port),
             "--scenario", str(ROOT / "scenarios/thesis_exchange.toml")],
            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            with open_client(endpoint) as session:
                sub = session.declare_subscriber(f"swarm/{run_id}/truth", on_truth)
                deadline = time.monotonic() + 60
                while True:  # the server is up once the port accepts
                    assert bridge.poll() is None, bridge.stderr.read() if bridge.stderr else ""
                    try:
                        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                        break
                    except OSError:
                        assert time.monotonic() < deadline, "the bridge never listened"
                        time.sleep(0.2)
                scenes, channel, tfs = asyncio.run(_scene_messages(f"ws://127.0.0.1:{port}", 20,
                                                                   90))
                time.sleep(0.3)
                sub.undeclare()
            assert channel["schemaName"] == "foxglove.SceneUpdate"
            assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
            matched = 0
            for scene in scenes:
                uavs = {e["id"]: e for e in scene["entities"] if e["id"].startswith("uav/")}
                assert sorted(uavs) == ["uav/0", "uav/1", "uav/2", "uav/3"]
                t = round(next(iter(uavs.values()))["timestamp"]["sec"]
                          + next(iter(uavs.values()))["timestamp"]["nsec"] * 1e-9, 6)
                with lock:
                    truth = truths.get(t)
                if truth is None:
                    continue  # sent before this test's subscriber was declared
                for i in truth.ids:  # each drawn in its own frame, which /tf places
                    assert uavs[f"uav/{i}"]["frame_id"] == f"uav_{i}"
                    assert uavs[f"uav/{i}"]["arrows"][0]["pose"]["position"]["x"] == 0.0
                states = {e["id"] for e in scene["entities"] if e["id"].startswith("state/")}
                assert states == {f"state/{i}" for i in truth.ids}
                matched += 1
            assert matched >= 15, f"only {matched} of {len(scenes)} scenes matched a truth frame"
            placed = 0  # where each UAV's frame is: the truth's pose (to the centimetre)
            for tf in tfs:
                first = tf["transforms"][0]["timestamp"]
                with lock:
                    truth = truths.get(round(first["sec"] + first["nsec"] * 1e-9, 6))
                if truth is None:
                    continue
                by = {t["child_frame_id"]: t["translation"] for t in tf["transforms"]}
                for n, i in enumerate(truth.ids):
                    assert by[f"uav_{i}"]["x"] == pytest.approx(truth.x[n], abs=0.005)
                    assert by[f"uav_{i}"]["y"] == pytest.approx(truth.y[n], abs=0.005)
                    assert by[f"uav_{i}"]["z"] == pytest.approx(truth.z[n], abs=0.005)
                placed += 1
            assert placed >= 10, f"only {placed} of {len(tfs)} transforms matched a truth frame"
            bridge.send_signal(signal.SIGINT)
            assert bridge.wait(timeout=15) == 0
            assert run.poll() is None  # the swarm was not disturbed
        finally:
            if bridge.poll() is None:
                bridge.kill()
                bridge.wait(timeout=10)
            if run.poll() is None:
                os.killpg(run.pid, signal.SIGINT)
                try:
                    run.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    os.killpg(run.pid, signal.SIGKILL)
                    run.wait(timeout=10)


def test_a_busy_port_is_one_clear_error_that_offers_any_free_port() -> None:
    """Two servers on one port: the second says which port and what --port accepts (0
    too, as the CLI's own range check says), and the first keeps serving."""
    from emulator.errors import EmulatorError
    from emulator.foxglove_bridge import FoxgloveServer

    first = FoxgloveServer("127.0.0.1", 0)
    try:
        assert first.port > 0
        with pytest.raises(EmulatorError) as err:
            FoxgloveServer("127.0.0.1", first.port)
        text = str(err.value)
        assert text.startswith(f"--port: cannot serve on 127.0.0.1:{first.port} (")
        assert text.endswith("choose a free port (0..65535, 0 = any free one)")
        with socket.create_connection(("127.0.0.1", first.port), timeout=5):
            pass  # still listening
    finally:
        first.stop()
