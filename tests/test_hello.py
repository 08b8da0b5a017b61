"""An agent says it is alive only once the processes that feed it reach it on its own keys
(emulator/hello.py, docs/protocol.md "Joining"): the world and, in pose exchange, netem.

The greeter's logic is checked on its own; then a real agent process on a real router is
greeted by hand, role by role, and its liveliness token is watched.
"""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import zenoh
from conftest import ROOT, SCENARIOS, swarmemu_cmd

from emulator import bus
from emulator.hello import Greeter, Greetings
from emulator.keys import Keys
from emulator.protocol import Hello


class _Pub:
    def __init__(self, key: str, log: list[str]) -> None:
        self.key, self.log = key, log

    def put(self, payload: bytes) -> None:
        assert Hello.decode(payload).id == int(self.key.split("/")[-2])
        self.log.append(self.key)


def test_greeter_greets_only_agents_whose_token_is_not_up() -> None:
    keys, sent, stop = Keys("g1"), [], threading.Event()
    g = Greeter("world", keys, 3, lambda key: _Pub(key, sent), stop, period_s=0.02)
    g.alive(1, put=True)
    g.alive(7, put=True)  # not of this swarm: ignored
    with g:
        time.sleep(0.15)
        first = list(sent)
        g.alive(0, put=True)
        g.alive(2, put=True)
        time.sleep(0.06)  # one period may still be on its way
        sent.clear()
        time.sleep(0.15)
        quiet = list(sent)
        g.alive(2, put=False)  # agent 2 gone (crash, restart): greeted again
        time.sleep(0.15)
    assert set(first) == {keys.hello(0), keys.hello(2)} and len(first) >= 4
    assert quiet == []
    assert set(sent) == {keys.hello(2)}
    assert not g._thread.is_alive()


def test_greetings_wait_for_every_needed_role() -> None:
    gr, stop = Greetings(4, {"world", "netem"}), threading.Event()
    gr.heard_from(Hello(role="world", id=4))
    gr.heard_from(Hello(role="netem", id=5))  # someone else's
    assert gr.missing() == ["netem"]
    threading.Timer(0.2, gr.heard_from, [Hello(role="netem", id=4)]).start()
    t0 = time.monotonic()
    assert gr.wait(stop) is True
    assert 0.15 < time.monotonic() - t0 < 2.0
    assert gr.missing() == []
    ended = Greetings(4, {"world"})
    assert ended.wait(stop, ended=lambda: True) is False


def test_agent_declares_its_token_only_once_world_and_netem_greeted_it(
        router_endpoint: str, run_id: str, tmp_path: Path) -> None:
    keys = Keys(run_id)
    seen: list[tuple[str, str]] = []  # (token key, PUT or DELETE)
    with zenoh.open(bus.client_config(router_endpoint)) as s:
        s.liveliness().declare_subscriber(f"{keys.prefix}/alive/**",
                                          lambda smp: seen.append((
                                              str(smp.key_expr),
                                              "PUT" if smp.kind == zenoh.SampleKind.PUT
                                              else "DELETE")))
        agent = subprocess.Popen(
            swarmemu_cmd("agent", "--scenario", str(SCENARIOS / "thesis_exchange.toml"),
                         "--run", run_id, "--connect", router_endpoint, "--id", "0"),
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            time.sleep(3.0)  # well past its start-up: subscribed, waiting to be greeted
            before = list(seen)
            for _ in range(5):
                s.put(keys.hello(0), Hello(role="world", id=0).encode())
                s.put(keys.hello(0), Hello(role="netem", id=1).encode())  # wrong id: dropped
                time.sleep(0.1)
            time.sleep(1.0)
            world_only = list(seen)
            for _ in range(5):
                s.put(keys.hello(0), Hello(role="netem", id=0).encode())
                time.sleep(0.1)
            deadline = time.monotonic() + 10
            while not seen and time.monotonic() < deadline:
                time.sleep(0.05)
            assert agent.poll() is None
        finally:
            agent.terminate()
            rc = agent.wait(timeout=20)
    assert before == [] and world_only == []
    assert seen[0] == (keys.alive("agent", 0), "PUT")
    assert rc == 0
