"""netem's share of live faults, frame by frame without processes (netem/faults.py)."""

from __future__ import annotations

import json

import numpy as np

from emulator.config import from_dict
from emulator.protocol import Truth


def test_a_live_mute_holds_from_its_frame_when_that_frames_truth_never_came() -> None:
    """A review: a live `radio mute=tx` let the pose of its first frame through in a
    realtime run (the log said muted from that frame). netem took live faults into its
    schedule only at a truth, and realtime may drop one under load; the world's start
    event comes before the frame's odometry, so before the ref that answers it."""
    from netem.faults import NetemFaults
    from netem.links import Netem
    from world.faults import WorldFaults
    from world.model import WorldModel

    sc = from_dict({"swarm": {"n": 3}, "run": {"duration_s": 20.0, "hover_s": 3.0}})
    netem = NetemFaults(sc, Netem(sc.network, [0, 1, 2], np.random.SeedSequence(1)))
    events: list[dict] = []

    def emit(t: float, kind: str, agent: int, text: str, data: dict) -> None:
        if kind == "fault":
            events.append(data)
            netem.on_event(data)

    world = WorldFaults(sc, WorldModel(sc, np.random.SeedSequence(0)), emit)
    for i in range(3):
        world.liveliness(i, put=True)
    zeros = (0.0,) * 3
    sent = {}
    for k in range(60):
        if k == 40:
            world.request(json.dumps({"kind": "radio", "target": 1, "mute": "tx",
                                      "duration_s": 1.0}))
        world.begin_frame(k, k * 0.1)
        if k != 40:  # truth 40 lost on the way to netem
            netem.frame(Truth(k=k, t=k * 0.1, ids=(0, 1, 2), x=zeros, y=zeros, z=zeros,
                              yaw=zeros, vx=zeros, vy=zeros, phase="hover"))
        sent[k] = netem.may_send(1, k)
    assert [(e["phase"], e["k"]) for e in events] == [("start", 40), ("end", 50)]
    assert [k for k in range(60) if not sent[k]] == list(range(40, 50))
    assert netem.counts["fault_muted_tx"] == 10
    assert all(netem.may_send(0, k) for k in range(60))  # agent 0 is not muted


def test_a_netem_set_to_the_values_in_force_changes_no_promise() -> None:
    """A review: `netem set rate_hz=2 delay_s=0` on a 2 Hz run without delay read as a
    live change of both keys, and rate and latency were no longer judged. netem's event
    says which keys it changed; the report reads those."""
    import threading

    from emulator.config import load
    from emulator.protocol import Event
    from emulator.report import ReportBuilder
    from netem.relay import NetemRelay

    sc = from_dict({"swarm": {"n": 4}, "run": {"duration_s": 20.0, "hover_s": 3.0}})
    relay = NetemRelay(sc, "t", "tcp/127.0.0.1:1", threading.Event())
    sent: list[Event] = []

    class Pub:
        def put(self, payload: bytes) -> None:
            sent.append(Event.decode(payload))

    relay.event_pub = Pub()
    for changes, text in [({"rate_hz": 2.0, "delay_s": 0.0}, "rate_hz=2 delay_s=0"),
                          ({"loss": 0.2, "rate_hz": 2.0}, "loss=0.2 rate_hz=2"),
                          ({"partitions": []}, "partitions=[]"),
                          ({"partitions": [[0, 1], [2, 3]]}, "partitions=[[0,1],[2,3]]")]:
        relay.changes.put((changes, text, None))
        relay.apply_changes(5.0)
    assert [e.data["changed"] for e in sent] == [[], ["loss"], [], ["partitions"]]
    report = ReportBuilder(load(None, ["swarm.n=4"]), run_id="t")
    report.ingest("event", sent[0])
    assert report.fidelity.changed_live == set()  # judged as promised
    for e in sent[1:]:
        report.ingest("event", e)
    assert report.fidelity.changed_live == {"loss", "partitions"}
