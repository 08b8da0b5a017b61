"""`swarmemu foxglove`: a running swarm's scene served live over the Foxglove WebSocket protocol.

Attaches read-only to a run (it subscribes to the truth, the agents' refs and the events
and declares nothing else on the swarm's keys), turns them into the same /scene, /tf,
/events and /order channels the recorder writes (emulator.foxglove_scene), and serves
them with the foxglove-sdk WebSocket server. Open Foxglove, "Open connection", Foxglove
WebSocket, ``ws://HOST:PORT``.
"""

from __future__ import annotations

import json
import logging
import threading
from typing import Any

import zenoh

from emulator import bus, foxglove_scene
from emulator.config import Scenario
from emulator.errors import EmulatorError
from emulator.keys import Keys, check_run_id
from emulator.protocol import MESSAGE_TYPES, DropCounter

_LOG = logging.getLogger("swarmemu.foxglove")
DEFAULT_PORT = 8765


class FoxgloveServer:
    """The foxglove-sdk WebSocket server with one channel per Foxglove topic."""

    def __init__(self, host: str, port: int, name: str = "swarmemu") -> None:
        import foxglove

        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port,
                                                context=self.context)
        except Exception as e:  # the sdk raises its own error types for a busy port
            raise EmulatorError(f"--port: cannot serve on {host}:{port} ({e}); "
                                "choose a free port (0..65535, 0 = any free one)") from e
        self.port = self.server.port
        self.channels = {
            topic: foxglove.Channel(topic, schema=foxglove.Schema(
                name=name_, encoding="jsonschema",
                data=json.dumps(foxglove_scene.schema(topic)).encode()),
                message_encoding="json", context=self.context)
            for topic, (name_, _) in foxglove_scene.CHANNELS.items()}

    def publish(self, topic: str, obj: dict[str, Any], log_ns: int) -> None:
        self.channels[topic].log(obj, log_time=log_ns)

    def stop(self) -> None:
        self.server.stop()


class LiveScene:
    """Zenoh samples of one run in, Foxglove messages out to ``server``."""

    def __init__(self, scenario: Scenario, server: FoxgloveServer) -> None:
        self.feed = foxglove_scene.FoxgloveFeed(foxglove_scene.SceneSetup.from_scenario(scenario))
        self.server = server
        self.drops = DropCounter(_LOG)
        self.lock = threading.Lock()
        self.keys: Keys | None = None
        self.sent = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        keys = self.keys
        if keys is None:
            return
        key = str(sample.key_expr)
        kind = keys.message_type(key)
        cls = MESSAGE_TYPES.get(kind or "")
        if cls is None:
            return
        # not signed by this run (when it is signed), malformed, or a ref of another agent
        # than its key names: dropped and counted
        msg = bus.decode_sample(sample, cls, self.drops, owner_in_key=kind == "ref")
        if msg is None:
            return
        with self.lock:
            for topic, obj in self.feed.feed(msg):
                t = getattr(msg, "t", 0.0)
                self.server.publish(topic, obj, int(round(t * 1e9)))
                self.sent += 1


def main(scenario: Scenario, connect: str, run_id: str | None, host: str, port: int,
         stop: threading.Event) -> int:
    """Serve until SIGINT/SIGTERM. ``run_id`` None: the first run heard on swarm/*/clock."""
    if run_id is not None:
        check_run_id(run_id)
    server = FoxgloveServer(host, port)
    live = LiveScene(scenario, server)
    found = threading.Event()
    found_run: list[str] = []
    try:
        try:
            session = zenoh.open(bus.client_config(connect))
        except zenoh.ZError as e:
            raise EmulatorError(f"--connect: cannot reach a Zenoh router at {connect} ({e})") from e
        with session:
            discovery = None
            if run_id is None:
                def on_clock(sample: zenoh.Sample) -> None:
                    parts = str(sample.key_expr).split("/")
                    if not found_run and len(parts) == 3:
                        found_run.append(parts[1])
                        found.set()
                discovery = session.declare_subscriber("swarm/*/clock", on_clock)
                while not stop.is_set() and not found.wait(0.2):
                    pass
                discovery.undeclare()
                if stop.is_set():
                    return 0
                run_id = found_run[0]
            keys = Keys(run_id)
            live.keys = keys
            subs = [session.declare_subscriber(k, live.on_sample)
                    for k in (keys.truth, keys.agents("ref"), keys.events)]
            print(f"swarmemu foxglove: run {run_id} on ws://{host}:{server.port}", flush=True)
            stop.wait()
            for s in subs:
                s.undeclare()
    finally:
        server.stop()
    return 0
