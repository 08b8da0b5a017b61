"""netem with real processes: impairments measured end to end, and a live `netem set`."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest
from conftest import ROOT, SCENARIOS, kill_all, run_swarm, swarmemu_cmd

from emulator.report import read_mcap, report_from_mcap

pytestmark = pytest.mark.integration


def test_loss_and_delay_measured_per_link(tmp_path: Path, run_id: str) -> None:
    # 100 s of swarming after the 10 s hover: ~220 broadcasts a link. A link's delivery
    # ratio then has a standard deviation of sqrt(0.7 * 0.3 / 220) = 0.031, all 12 links'
    # together 0.009: per link within 0.1, pooled within 0.03 (both over 3 sigma)
    report = run_swarm(tmp_path, "thesis_exchange.toml", "--set", "network.loss=0.3",
                       "--set", "network.delay_s=0.2", "--duration", "100", run_id=run_id)
    links = report["network"]["links"]
    assert len(links) == 12  # 4 agents, every directed pair
    for name, link in links.items():
        assert 200 < link["sent"] <= 221, name  # 2 Hz for 110 s, from the first tick
        assert abs(link["delivery_ratio"] - 0.7) <= 0.1, (name, link["delivery_ratio"])
        assert abs(link["latency_p50_s"] - 0.2) <= 0.02, (name, link["latency_p50_s"])
        assert link["lost_loss"] == link["sent"] - link["delivered"] - link["in_flight"]
    assert all(link["duplicated"] == 0 for link in links.values())  # delivered = unique
    sent = sum(link["sent"] for link in links.values())
    delivered = sum(link["delivered"] + link["in_flight"] for link in links.values())
    assert abs(delivered / sent - 0.7) <= 0.03, delivered / sent
    recomputed, _ = report_from_mcap(tmp_path / "run.mcap")
    assert recomputed["network"] == report["network"]


def test_live_netem_set_partition_shows_in_stats_and_mcap(tmp_path: Path, run_id: str,
                                                          router_endpoint: str) -> None:
    endpoint = router_endpoint
    try:
        run = subprocess.Popen(
            swarmemu_cmd("run", str(SCENARIOS / "thesis_exchange.toml"), "--out", str(tmp_path),
                         "--run-id", run_id, "--connect", endpoint, "--quiet", "--json",
                         "--clock", "realtime", "--duration", "12", "--set", "run.hover_s=2"),
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # 4 s into the run by its clock (a fixed 7 s of wall was still its start-up on a
        # loaded machine: "no netem of that run is alive")
        from emulator import bus
        from emulator.keys import Keys
        from emulator.protocol import Clock
        now: list[float] = []
        with bus.open_client(endpoint) as session:
            sub = session.declare_subscriber(Keys(run_id).clock, lambda s: now.append(
                Clock.decode(s.payload.to_bytes()).t))
            deadline = time.monotonic() + 90
            while (not now or now[-1] < 4.0) and time.monotonic() < deadline:
                assert run.poll() is None, run.communicate()[1][-2000:]
                time.sleep(0.05)
            sub.undeclare()
        assert now and now[-1] >= 4.0, "the run did not reach 4 s"
        bogus = subprocess.run(swarmemu_cmd("netem", "set", "bogus_key=3", "--run", run_id,
                                            "--connect", endpoint),
                               cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert bogus.returncode == 2 and bogus.stdout == ""
        assert bogus.stderr.startswith("swarmemu netem: error: network.bogus_key: unknown key")
        cli = subprocess.run(swarmemu_cmd("netem", "set", "partitions=[[0,1],[2,3]]",
                                          "--run", run_id, "--connect", endpoint),
                             cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert cli.returncode == 0, cli.stderr
        assert cli.stdout.startswith(f"swarmemu netem set: run {run_id} took "
                                     '{"partitions": [[0, 1], [2, 3]]} at t='), cli.stdout
        # an id the swarm does not have passes the CLI's check (it knows no swarm.n) and is
        # rejected by the relay (a review: it was applied)
        bad = subprocess.run(swarmemu_cmd("netem", "set", "partitions=[[0,99],[1]]",
                                          "--run", run_id, "--connect", endpoint),
                             cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert bad.returncode == 2 and bad.stdout == "", bad
        assert bad.stderr.rstrip().endswith(
            "netem set rejected: network.partitions[0]: agent id 99 out of range [0, 3]"), bad
        # the rate and the delay change live: their promise changed mid-run, reported but
        # not judged (a review: "degraded", quoting the scenario's "delay 0 s")
        slow = subprocess.run(swarmemu_cmd("netem", "set", "rate_hz=1", "delay_s=0.5",
                                           "--run", run_id, "--connect", endpoint),
                              cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert slow.returncode == 0, slow.stderr
        out, err = run.communicate(timeout=60)
        assert run.returncode == 0, err[-2000:]
    finally:
        kill_all(run_id)
    report = json.loads(out)
    links = report["network"]["links"]
    for cut in ("0->2", "0->3", "1->2", "1->3", "2->0", "3->1"):
        assert links[cut]["lost_partition"] > 0, cut
    for kept in ("0->1", "1->0", "2->3", "3->2"):
        assert links[kept]["lost_partition"] == 0, kept
        # all but those still in flight at the end (the live delay_s = 0.5 below)
        assert links[kept]["window_delivery_ratio"] >= 0.85, kept
    # the verdict's promise is each link's delivery ratio in the swarming window: the
    # partition came ~2 s into the 12 s window, so a cut link kept a smaller share of the
    # window's poses than of the run's (whose 2 s hover had none cut). Taken over the run,
    # the promise exceeded what the window could hold, and the run read `degraded`
    # (a review: "exchange rate ... promised 2 Hz") although netem did what it was asked.
    # The later the partition lands (the CLIs start slowly on a loaded machine), the less
    # the two differ: cut at sim time p, about p / 14 of the run's poses and (p - 2) / 12
    # of the window's went through, (28 - 2p) / 168 apart (0.06 at p = 9 s, where a suite
    # beside a busy helper saw 0.70 against 0.75: the poses are counted whole); half of it
    [p] = [e["t"] for e in report["events"]
           if e["kind"] == "netem" and e["text"].startswith('netem set {"partitions"')]
    margin = max(0.0, (28 - 2 * p) / 168 / 2)
    for cut in ("0->2", "2->0"):
        assert links[cut]["window_delivery_ratio"] < links[cut]["delivery_ratio"] - margin, \
            (cut, p, links[cut])
    ex = report["fidelity"]["exchange"]
    # (the cut links' share depends on when the live partition landed in the window: on a
    # loaded machine the run starts later against the wall clock, so less of it is cut)
    assert ex["delivery_ratio"]["p5"] < 0.9 and ex["delivery_ratio"]["max"] == 1.0, ex
    assert not any(r.startswith("exchange rate") for r in report["fidelity"]["reasons"]), \
        report["fidelity"]
    assert any(e["kind"] == "netem" and "partitions" in e["text"] for e in report["events"])
    _, records, _ = read_mcap(tmp_path / "run.mcap")
    sets = [obj for topic, kind, obj in records if kind == "netem_set"]
    assert [json.loads(x["text"]) for x in sets] == [{"partitions": [[0, 1], [2, 3]]},
                                                     {"partitions": [[0, 99], [1]]},
                                                     {"rate_hz": 1.0, "delay_s": 0.5}]
    assert report["fidelity"]["exchange"]["changed_live"] == ["delay_s", "partitions", "rate_hz"]
    assert not any(r.startswith(("exchange rate", "latency"))
                   for r in report["fidelity"]["reasons"]), report["fidelity"]
    assert [e["text"] for e in report["events"] if "rejected" in e["text"]] == [
        "netem set rejected: network.partitions[0]: agent id 99 out of range [0, 3]"]


@pytest.mark.parametrize(("assignment", "message"), [
    ("bogus_key=3", "network.bogus_key: unknown key; accepted keys of [network]: "),
    ("loss=2", "network.loss: 2.0 is out of range; accepted [0.0, 1.0]"),
    ("jitter_dist=\"cauchy\"", "network.jitter_dist: 'cauchy' is not accepted; expected one of"),
    ("partitions=[[0,1],[1,2]]", "network.partitions[1]: agent 1 is in two groups"),
    ("run.seed=3", "netem set 'run.seed=3': only [network] keys change live"),
])
def test_netem_set_is_validated_against_the_schema_before_sending(assignment: str,
                                                                  message: str) -> None:
    # validated before any session opens: nothing listens on this endpoint
    from emulator.launcher import free_port

    cli = subprocess.run(swarmemu_cmd("netem", "set", assignment, "--run", "r1", "--connect",
                                      f"tcp/127.0.0.1:{free_port()}"),
                         cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert cli.returncode == 2 and cli.stdout == ""
    lines = cli.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"swarmemu netem: error: {message}")


def test_netem_set_takes_its_values_after_the_options_too() -> None:
    """`netem set --run R loss=2` parses as `netem set loss=2 --run R` (it was "unrecognized
    arguments"), so it reaches the schema check; `netem relay` refuses KEY=VALUE, which it
    used to ignore."""
    from emulator.launcher import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    after = subprocess.run(swarmemu_cmd("netem", "set", "--run", "r1", "--connect", endpoint,
                                        "loss=2"),
                           cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert after.returncode == 2
    assert after.stderr.strip().splitlines() == [
        "swarmemu netem: error: network.loss: 2.0 is out of range; accepted [0.0, 1.0]"]
    relay = subprocess.run(swarmemu_cmd("netem", "relay", "--run", "r1", "--connect", endpoint,
                                        "loss=0.3"),
                           cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert relay.returncode == 2
    assert "netem relay takes no KEY=VALUE (got loss=0.3)" in relay.stderr


def test_impaired_lockstep_runs_are_deterministic(tmp_path: Path, run_id: str) -> None:
    """Every impairment on, lockstep: same seed, same deliveries, same truth."""
    impaired = ("--duration", "20", "--set", "run.hover_s=3", "--set", "network.loss=0.2",
                "--set", "network.delay_s=0.3", "--set", "network.jitter_s=0.1",
                "--set", 'network.jitter_dist="pareto"', "--set", "network.duplicate=0.1",
                "--set", "network.reorder=0.1", "--set", "network.corrupt=0.05",
                "--set", "network.ge_p=0.05", "--set", "network.ge_r=0.3")
    a = run_swarm(tmp_path / "a", "thesis_exchange.toml", *impaired, run_id=run_id + "a")
    b = run_swarm(tmp_path / "b", "thesis_exchange.toml", *impaired, run_id=run_id + "b")
    assert a["truth_digest"] == b["truth_digest"]
    assert a["network"] == b["network"]
    totals = a["network"]["totals"]
    assert totals["corrupted"] > 0 and totals["duplicated"] > 0 and totals["lost_loss"] > 0
    # corrupted payloads reach the agents, whose validation drops and counts them
    assert a["invalid_by"]["netem"] == 0
    assert sum(a["invalid_by"]["agents"].values()) > 0


@pytest.mark.parametrize("command", [
    ("netem", "set", "loss=0.3"),
    ("fault", "freeze", "--target", "1", "--for", "2"),
])
def test_a_request_to_a_run_that_is_not_there_is_refused(router_endpoint: str,
                                                          command: tuple[str, ...]) -> None:
    """`--run` with a typo (or a run that ended): no netem / world of that run is alive on
    the router, so nothing is sent and the command says so (it used to print "sent")."""
    import zenoh

    from emulator import bus

    heard: list[str] = []
    with zenoh.open(bus.client_config(router_endpoint)) as spy:
        spy.declare_subscriber("swarm/no-such-run/**", lambda s: heard.append(str(s.key_expr)))
        cli = subprocess.run(swarmemu_cmd(*command, "--run", "no-such-run", "--connect",
                                          router_endpoint),
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
        time.sleep(0.5)
    assert cli.returncode == 2 and cli.stdout == "", (cli.stdout, cli.stderr)
    lines = cli.stderr.strip().splitlines()
    role = "netem" if command[0] == "netem" else "world"
    assert lines == [f"swarmemu {command[0]}: error: --run no-such-run: no such run on "
                     f"{router_endpoint} (no {role} of that run is alive there within 3 s); "
                     "nothing was sent"]
    assert heard == []
