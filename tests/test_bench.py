"""`swarmemu bench --profile`: py-spy attached to every process of a real run."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, swarmemu_cmd

from emulator import bench
from emulator.errors import EmulatorError


def test_summarise_profile_counts_leaf_functions_and_leaves_out_skipped_stacks(tmp_path: Path
                                                                              ) -> None:
    raw = tmp_path / "world.txt"
    raw.write_text(
        "Thread._bootstrap (threading.py:1002);WorldModel.step (world/model.py:240) 30\n"
        "main (world/server.py:10);WorldModel.step (world/model.py:251) 10\n"
        "main (world/server.py:10);SignedPublisher.put (emulator/bus.py:258) 50\n"
        "bench_lockstep.<locals>.sample (emulator/bench.py:9);Path.open (pathlib.py:1) 100\n"
        "garbage line\n")
    p = bench.summarise_profile(raw, skip=("bench_lockstep.<locals>.sample (",))
    assert p["samples"] == 90
    assert p["top"] == [("SignedPublisher.put (emulator/bus.py)", pytest.approx(50 / 90)),
                        ("WorldModel.step (world/model.py)", pytest.approx(40 / 90))]
    assert bench.summarise_profile(raw)["samples"] == 190
    empty, log = tmp_path / "router.txt", tmp_path / "router.log"
    empty.write_text("")
    log.write_text("py-spy> Sampling process 100 times a second. Press Control-C to exit.\n"
                   "py-spy> Wrote raw flamegraph data to 'x'. Samples: 0 Errors: 0\n")
    assert "native threads only" in bench.summarise_profile(empty, log)["error"]
    log.write_text("Error: Permission Denied: Try running again with elevated permissions\n")
    assert bench.summarise_profile(empty, log)["error"].startswith("Error: Permission Denied")


def test_profile_without_py_spy_says_how_to_get_it(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setattr("sys.executable", str(tmp_path / "python"))
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(EmulatorError, match=r"pip install 'swarmemu\[profile\]'"):
        bench.find_py_spy()


def test_profile_is_for_lockstep_and_log_benches() -> None:
    proc = subprocess.run(swarmemu_cmd("bench", "scale", "--profile", "/tmp/x"), cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "--profile: bench lockstep and bench log only, not scale" in proc.stderr


def test_scale_sim_between_frames_is_refused_as_given() -> None:
    """A review: `--sim 5.03` printed the table's header, then named run.duration_s =
    3.83 s, a value nobody gave."""
    proc = subprocess.run(swarmemu_cmd("bench", "scale", "--sim", "5.03", "--ns", "4"),
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip() == ("swarmemu bench: error: --sim: 5.03 s is not a whole "
                                   "number of 0.1 s frames (run.frame_s), two or more; "
                                   "accepted: a multiple of 0.1 from 0.2, e.g. 20")
    for bad in ("nan", "inf", "0.1"):  # a traceback for nan and inf; one frame is no run
        proc = subprocess.run(swarmemu_cmd("bench", "scale", "--sim", bad, "--ns", "4"),
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and proc.stderr.startswith(
            f"swarmemu bench: error: --sim: {bad} s is not a whole number"), proc.stderr
    # the frame is the scenario's: 0.05 s frames take 0.05 s steps
    ok = subprocess.run(swarmemu_cmd("bench", "scale", "--sim", "2.05", "--ns", "2",
                                     "--engines", "inprocess", "--modes", "exchange",
                                     "--no-floor", "--set", "run.frame_s=0.05",
                                     "--set", "flocking.control_hz=10"),
                        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "| exchange | 2 | inprocess |" in ok.stdout


#: per role, code that only that role's process runs (not merely imports)
_MAIN_CODE = {"world": "WorldServer.", "netem": "NetemRelay.", "record": "McapRecorder.",
              "launcher": "LiveView.", "agent": "AgentNode."}


@pytest.mark.integration
def test_bench_profile_attaches_py_spy_to_every_process_of_a_real_run(tmp_path: Path) -> None:
    """A real 2-UAV lockstep run through a real router: every role's py-spy samples are
    written as collapsed stacks of that role's own code, and the summary table names them."""
    out = tmp_path / "prof"
    proc = subprocess.run(
        swarmemu_cmd("bench", "lockstep", "--set", "swarm.n=2", "--set", "run.duration_s=120",
                     "--set", "run.hover_s=2", "--profile", str(out)),
        cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    own = {"world": "world/server.py", "netem": "netem/", "record": "emulator/recorder.py",
           "launcher": "emulator/launcher.py", "agent0": "agent/node.py",
           "agent1": "agent/node.py"}
    samples: dict[str, int] = {}
    for role, code in own.items():
        p = bench.summarise_profile(out / f"{role}.txt",
                                    skip=bench._BENCH_THREADS if role == "launcher" else ())
        log = (out / f"{role}.log").read_text()
        if role.startswith("agent"):
            # an agent's Python is ~0.25 ms a frame, inside Zenoh's callback thread: on a
            # loaded machine py-spy may find none of it active (3 samples seen once beside
            # another profiled run, 0 of 14 beside two busy loops). Here: the spy was
            # attached to the agent until it exited and wrote what it sampled
            m = re.search(r"Wrote .* Samples: (\d+) Errors: \d+", log)
            assert m is not None and int(m.group(1)) >= 1, (role, log[-500:])
        else:  # active threads only: a 2-UAV netem is busy a few % of a core
            assert p["samples"] >= 5, (role, log[-500:])
        samples[role] = p["samples"]
        text = (out / f"{role}.txt").read_text()
        # never another role's running code: each spy is on its own process
        mine = role.rstrip("0123456789")
        assert not [c for r, c in _MAIN_CODE.items() if r != mine and c in text], role
        if not role.startswith("agent"):
            assert code in text, role
        assert f"| {role} | {p['samples']} | `" in proc.stdout
    # with a few active samples between them (an unloaded machine: 20-100), the agents'
    # own code shows in at least one (one agent's can all fall in Zenoh's native part)
    if samples["agent0"] + samples["agent1"] >= 5:
        assert any("agent/node.py" in (out / f"agent{k}.txt").read_text() for k in (0, 1))
    # Zenoh's own threads: no Python, but the main thread's stop wait, which wakes every
    # 0.5 s (a signal a Zenoh thread took is seen only then), can fall in a sample or two
    row = re.search(r"^\| router \| (\d+) \| (.*)$", proc.stdout, re.M)
    assert row is not None, proc.stdout[-2000:]
    assert row.group(1) == "0" and row.group(2).startswith("none: no Python code running") \
        or int(row.group(1)) <= 5 and "threading.py" in row.group(2), row.group(0)
    assert not list(out.glob("agent2*"))  # two agents are profiled, not every one
    # the bench's own memory sampling is counted apart from the launcher's CPU
    rows = dict(line.split(" | ")[:2] for line in proc.stdout.splitlines()
                if line.startswith("| CPU time "))
    assert {"| CPU time launcher (last run, sampled every 0.25 s)",
            "| CPU time bench sampler (last run, sampled every 0.25 s)"} <= rows.keys()
    sampler_s = float(rows["| CPU time bench sampler (last run, sampled every 0.25 s)"].split()[0])
    assert 0.0 < sampler_s < 2.0


def _fake(run_id: str, role: str, *extra: str) -> subprocess.Popen:
    """A sleeping process whose command line reads like a run's ``role``, returned once its
    interpreter is up (just after its exec its RSS is a few hundred kB: seen once in CI,
    on a loaded machine)."""
    proc = subprocess.Popen([sys.executable, "-c",
                             "import time; print('up', flush=True); time.sleep(60)", "-m",
                             "emulator.cli", role, "--run", run_id, *extra],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline() == "up\n"
    return proc


def test_run_processes_reads_each_command_line_once_and_rechecks_strangers() -> None:
    run_id = "bench-test-procs"
    world, agent = _fake(run_id, "world"), _fake(run_id, "agent", "--id", "7")
    other = _fake("another-run", "world")
    try:
        procs = bench.RunProcesses(run_id)
        deadline = time.monotonic() + 10
        while len(found := dict(procs.scan())) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)  # a child between fork and exec shows this interpreter's line
        assert found == {world.pid: "world", agent.pid: "agent7"}
        assert procs._roles[other.pid] is None
        # a PID taken for a stranger (caught before its exec) is looked at again in time
        procs._roles[world.pid] = None
        seen = [dict(procs.scan()).get(world.pid) for _ in range(procs.RECHECK_EVERY)]
        assert seen.count("world") >= 1 and seen[-1] == "world"
        rss = bench._rss_by_role(procs, cpu := {})
        assert set(rss) == {"world", "agent7"} and all(v > 1_000_000 for v in rss.values())
        assert set(cpu) == {"world", "agent7"} and all(v >= 0.0 for v in cpu.values())
        world.kill()
        world.wait()
        assert dict(procs.scan()) == {agent.pid: "agent7"} and world.pid not in procs._roles
    finally:
        for p in (world, agent, other):
            p.kill()
            p.wait()
