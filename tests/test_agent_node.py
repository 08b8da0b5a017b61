"""The agent process's own handling of its inputs (agent/node.py), on a real router: a
real `AgentNode` session, and the world's inputs published by hand."""

from __future__ import annotations

import threading
import time

import zenoh

from emulator import bus, config
from emulator.keys import Keys
from emulator.protocol import Odom, Ref, Uvdar

FRAMES = 20


def _odom(k: int, frame_s: float) -> bytes:
    return Odom(k=k, t=k * frame_s, id=0, x=0.0, y=0.0, z=0.0, yaw=0.0, vx=0.0, vy=0.0,
                mission="none", rx=False, uvdar=True).encode()


def test_a_busy_agent_takes_its_inputs_in_the_order_they_came(router_endpoint: str) -> None:
    # realtime UVDAR: the world sends odometry k, then UVDAR k, then odometry k+1. An
    # agent busy with the first UVDAR frame as the rest come (here: 0.5 s) must still
    # take UVDAR k before odometry k+1, and step every frame complete: no late step.
    # (With a subscriber per input, each on its own Python thread, the odometry thread
    # took odometry 1-19 meanwhile, and 19 frames were stepped late.)
    from agent.node import AgentNode

    sc = config.from_dict({"swarm": {"n": 2}, "sensing": {"mode": "uvdar"},
                           "run": {"clock": "realtime", "hover_s": 1.0, "duration_s": 5.0}})
    frame_s = sc.run.frame_s
    keys, stop = Keys("order1"), threading.Event()
    node = AgentNode(sc, "order1", router_endpoint, 0, stop)
    store, busy = node._store, []

    def slow_store(box, cls, sample, key):  # the agent is busy as the first UVDAR frame comes
        if cls is Uvdar and not busy:
            busy.append(1)
            time.sleep(0.5)
        store(box, cls, sample, key)

    node._store = slow_store
    runner = threading.Thread(target=node.run, daemon=True)
    refs: list[int] = []
    with zenoh.open(bus.client_config(router_endpoint)) as world:
        world.declare_subscriber(keys.agent(0, "ref"),
                                 lambda s: refs.append(Ref.decode(s.payload.to_bytes()).k))
        pubs = {c: world.declare_publisher(keys.agent(0, c), reliability=zenoh.Reliability.RELIABLE,
                                           congestion_control=zenoh.CongestionControl.BLOCK)
                for c in ("odom", "uvdar")}
        runner.start()
        try:
            deadline = time.monotonic() + 20
            while not all(p.matching_status.matching for p in pubs.values()):
                assert time.monotonic() < deadline, "the agent's inputs were never routed"
                time.sleep(0.05)
            while node._stack is None or not node._ready:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            for k in range(FRAMES):
                pubs["odom"].put(_odom(k, frame_s))
                pubs["uvdar"].put(Uvdar(k=k, t=k * frame_s, id=0, detections=()).encode())
            while len(refs) < FRAMES:
                assert time.monotonic() < deadline, refs
                time.sleep(0.01)
        finally:
            stop.set()
            runner.join(10)
    assert refs == list(range(FRAMES))
    assert node._stack.late_steps == 0 and node._stack.skipped_steps == 0
    assert node.drops.total == 0
