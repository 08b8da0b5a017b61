"""`swarmemu replay`: a finished run's log played back gives the live dashboard's view."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from conftest import ROOT

from emulator.errors import EmulatorError
from emulator.replay import Pacer, ReplayFeed, check_speed, load_log

pytestmark = pytest.mark.integration

# differ by construction: the live feed keeps only the latest of some message types and
# counts what its subscribers heard; wall-time fields are not in the log
_NOT_COMPARED = {"messages", "invalid_dashboard"}


def test_speed_out_of_range_is_a_clear_error() -> None:
    with pytest.raises(EmulatorError, match=r"--speed: expected a number in \(0, 1e\+06\]"):
        check_speed(0.0)


def test_bridge_options_without_the_bridge_are_refused(tmp_path: Path) -> None:
    """A review: `replay RUN.mcap --port 9000` ignored the port and replayed in the
    terminal; the bridge's options now need --foxglove, checked before the log is read."""
    r = subprocess.run([sys.executable, "-m", "emulator.cli", "replay",
                        str(tmp_path / "absent.mcap"), "--port", "9000"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip() == ("swarmemu replay: error: --host and --port are the Foxglove "
                                "bridge's: add --foxglove (the dashboard replays in this "
                                "terminal)")


def test_a_message_claiming_a_later_time_cannot_hold_the_replay_back(tmp_path: Path) -> None:
    """A review: an event at t=500 s (anyone without the run's secret can publish one)
    stamped every later message 500 s, and the replay stopped until wall 500 s. The
    replay's clock is the world's truth; an event plays within the frame after it."""
    from emulator import config
    from emulator.protocol import Event, Summary, Truth
    from emulator.recorder import McapRecorder

    key = "swarm/r1"
    sc = config.load(None, ["swarm.n=1", "run.duration_s=1", "run.hover_s=0"])
    rec = McapRecorder(tmp_path / "run.mcap", sc, "r1")
    for k in range(10):
        rec.write(f"{key}/truth", Truth(k=k, t=k / 10, ids=(0,), x=(0.0,), y=(0.0,), z=(2.5,),
                                        yaw=(0.0,), vx=(0.0,), vy=(0.0,), phase="swarming",
                                        alive=(0,)).encode(), 0)
        if k == 3:
            rec.write(f"{key}/event", Event(t=500.0, kind="info", id=-1, text="a lie").encode(),
                      0)
    rec.write(f"{key}/summary", Summary(t=0.9, wall_s=1.0, frames=10, lost=(), lost_why=(),
                                        invalid=0, contacts=0, completed=True).encode(), 0)
    rec.finish()
    log = load_log(tmp_path / "run.mcap")
    times = [round(at, 6) for at, _ in log.messages]
    assert max(times) <= 0.9 + 1e-9, times
    lie = [at for at, m in log.messages if getattr(m, "text", "") == "a lie"]
    assert lie == [pytest.approx(0.4)]  # held to the frame after the clock (0.3)


def test_pacer_releases_sim_time_at_speed_times_the_wall_clock() -> None:
    now = [100.0]
    msgs = [(t / 10, object()) for t in range(100)]  # 0.0 .. 9.9 s
    p = Pacer(msgs, speed=4.0, clock=lambda: now[0])  # type: ignore[arg-type]
    assert len(p.due()) == 1  # t = 0 at the first call
    now[0] += 0.5  # 2 s of sim time
    assert len(p.due()) == 20  # 0.1 .. 2.0
    now[0] += 10
    assert len(p.due()) == 79 and p.done


def test_replay_of_a_finished_run_reproduces_the_live_dashboards_final_snapshot(
        tmp_path: Path) -> None:
    import zenoh

    from dashboard.app import Feed
    from emulator.bus import open_client, router_config
    from emulator.config import load
    from emulator.launcher import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = f"rep{uuid.uuid4().hex[:8]}"
    # agent 1 dies mid-run (SIGKILL at 8 s): a death; the others leave at the end
    scenario_path = tmp_path / "crash.toml"
    scenario_path.write_text((ROOT / "scenarios/thesis_exchange.toml").read_text()
                             + '\n[[faults]]\nat_s = 8.0\nkind = "crash"\ntarget = 1\n')
    args = ["--set", "run.hover_s=2", "--duration", "15"]
    with zenoh.open(router_config(endpoint)), open_client(endpoint) as session, \
            Feed.for_scenario(session, run_id, load(scenario_path, ["run.hover_s=2",
                                                                    "run.duration_s=15"])) as feed:
        run = subprocess.Popen(
            [sys.executable, "-m", "emulator", "run", str(scenario_path), *args,
             "--no-dashboard", "--quiet", "--connect", endpoint, "--run-id", run_id,
             "--out", str(tmp_path / "out")],
            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, start_new_session=True)
        try:
            deadline = time.monotonic() + 180
            live = feed.poll()
            while run.poll() is None:  # the swarm ends: its processes leave
                assert time.monotonic() < deadline, "the run did not finish"
                time.sleep(0.05)
                live = feed.poll()
            time.sleep(1.0)
            live = feed.poll()  # the dashboard's final view: summary in, every agent gone
            assert run.returncode == 0, run.stderr.read() if run.stderr else ""
        finally:
            if run.poll() is None:
                os.killpg(run.pid, signal.SIGKILL)
                run.wait(timeout=10)
    # the agents that left after the summary are not lost; the one killed mid-run is
    assert live.finished and live.psi_series
    assert [a.id for a in live.dead] == [1] and live.alive == 3 and live.expected == 4
    assert [(e.kind, e.id, e.local) for e in live.events if e.kind == "lost"] == [
        ("lost", 1, False)]
    log = load_log(tmp_path / "out" / "run.mcap")
    assert log.run_id == run_id
    now = [0.0]
    replayed = ReplayFeed(log, speed=1e6, clock=lambda: now[0])
    first = replayed.poll()
    assert not first.finished  # only t = 0 so far
    now[0] = 1.0
    snap = replayed.poll()
    assert replayed.pacer.done
    a, b = dataclasses.asdict(live), dataclasses.asdict(snap)
    for key in _NOT_COMPARED:
        a.pop(key, None), b.pop(key, None)
    # events of one sim time from different publishers (world, netem) in either order; the
    # agents leaving at the end add none of the dashboard's own in either view
    def _events(evs: list) -> list:
        return sorted(evs, key=lambda v: (v["t_s"], v["kind"], v["id"], v["text"]))

    a["events"], b["events"] = _events(a["events"]), _events(b["events"])
    differing = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
    assert differing == {}, "\n".join(f"{k}: live {v[0]!r}\n   replay {v[1]!r}" for k, v in differing.items())


def _replay_to_the_end(path: Path):
    now = [0.0]
    feed = ReplayFeed(load_log(path), speed=1e6, clock=lambda: now[0])
    feed.poll()
    now[0] = 10.0
    return feed.poll()


def test_a_cut_or_damaged_log_replays_with_its_damage_said_and_no_agent_lost(
        tmp_path: Path) -> None:
    """A review: a log cut mid-run replayed with every agent lost (its end was read as the
    agents leaving) and nothing said of the cut; a damaged middle chunk went unsaid."""
    from dashboard.app import status_line
    out = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "emulator.cli", "run",
                    str(ROOT / "scenarios" / "thesis_exchange.toml"), "--engine", "inprocess",
                    "--duration", "40", "--out", str(out), "--quiet", "--no-figures",
                    "--set", 'record.compression="none"'],  # JSON to damage by hand
                   cwd=ROOT, check=True, capture_output=True, timeout=120)
    data = (out / "run.mcap").read_bytes()
    intact = _replay_to_the_end(out / "run.mcap")
    assert intact.finished and intact.log_flags == () and "log=" not in status_line(intact)
    cut = tmp_path / "cut.mcap"
    # in the middle of the chunk at a third of the file (a cut at exactly a third can land
    # in the message indexes after a chunk, where the mcap package's streaming reader
    # fails with a struct.error, not EndOfFile: that hangs on the log's size)
    import io

    from mcap.reader import make_reader
    chunks = make_reader(io.BytesIO(data)).get_summary().chunk_indexes  # type: ignore[union-attr]
    third = next(c for c in sorted(chunks, key=lambda c: c.chunk_start_offset)
                 if c.chunk_start_offset + c.chunk_length >= len(data) // 3)
    cut.write_bytes(data[:third.chunk_start_offset + third.chunk_length // 2])
    # docs/logs.md: the mcap package's streaming reader reads the cut file to the cut
    from mcap.exceptions import EndOfFile
    from mcap.reader import NonSeekingReader
    read = 0
    with cut.open("rb") as f, pytest.raises(EndOfFile):
        for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
            read += 1
    assert read > 500  # the closed chunks of the first third
    snap = _replay_to_the_end(cut)
    assert not snap.finished and snap.t_s < 40.0
    assert snap.dead == () and snap.alive == snap.expected == 4
    assert snap.log_flags == ("damaged", "ends_early")
    assert status_line(snap).endswith("log=damaged,ends_early")
    notes = [e.text for e in snap.events if e.kind == "log"]
    assert len(notes) == 2 and notes[0].startswith("the log ends here, before the run's end")
    # replayed without a terminal, it ends at the log's end (a review: its status lines
    # went on for ever, with no summary to end on)
    cli = subprocess.run([sys.executable, "-m", "emulator.cli", "replay", str(cut), "--speed",
                          "1000"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert cli.returncode == 0, cli.stderr
    assert cli.stdout.strip().splitlines()[-1].endswith("log=damaged,ends_early")
    assert notes[1].startswith("the log is damaged: truncated tail (") and "to the end" in notes[1]
    # cut inside its first chunk: nothing to show, and the line says the log is damaged (a
    # review: it said "nothing heard yet (waiting for its world's clock and truth)")
    early = tmp_path / "early.mcap"
    early.write_bytes(data[:data.index(b'"k":1,')])
    snap = _replay_to_the_end(early)
    assert snap.messages == 0 and snap.log_flags == ("damaged", "ends_early")
    assert status_line(snap) == (f"run {snap.run}: the log ends before anything of the run "
                                 "could be shown log=damaged,ends_early")
    cli = subprocess.run([sys.executable, "-m", "emulator.cli", "replay", str(early),
                          "--speed", "1000"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert cli.returncode == 0, cli.stderr
    assert cli.stdout.strip().splitlines()[-1].endswith("log=damaged,ends_early")
    # a damaged chunk in the middle: said, and the run's end still there
    at = data.index(b'"k":150,')
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data[:at] + b'"k"#150,' + data[at + 8:])
    snap = _replay_to_the_end(bad)
    assert snap.finished and snap.log_flags == ("damaged",)
    [note] = [e.text for e in snap.events if e.kind == "log"]
    assert note.startswith("the log is damaged: damaged chunk (") and ", before t=" in note


def test_the_foxglove_replay_plays_from_the_start_for_each_client(tmp_path: Path) -> None:
    """A review: `replay --foxglove` played the log as the server bound, so a client that
    connected 6 s later got nothing, and one 0.5 s late missed the start. Now it plays from
    the start when a client subscribes, and again for each new client after its end."""
    import asyncio

    from conftest import swarmemu_cmd
    from test_foxglove_bridge import _free_port, _scene_messages

    from emulator import inprocess
    from emulator.config import load

    inprocess.run(load(ROOT / "scenarios" / "thesis_exchange.toml",
                       ["run.duration_s=4", "run.hover_s=1"]), tmp_path / "o", "fx",
                  figures=False)
    frames = 51  # 5 s of sim: a /scene message per truth frame
    port = _free_port()
    replay = subprocess.Popen(swarmemu_cmd("replay", str(tmp_path / "o" / "run.mcap"),
                                           "--foxglove", "--port", str(port), "--speed", "20",
                                           "--max-wall", "60"),
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
    try:
        time.sleep(4.0)  # the whole log is 0.25 s at 20x: it used to be over by now
        for _ in range(2):  # a first client, then a second after the first's end
            scenes, _, _ = asyncio.run(_scene_messages(f"ws://127.0.0.1:{port}", frames, 30.0))
            stamps = [s["entities"][0]["timestamp"] for s in scenes if s.get("entities")]
            assert len(scenes) == frames
            assert stamps[0] == {"sec": 0, "nsec": 0}, stamps[:3]
            time.sleep(1.0)
    finally:
        replay.send_signal(signal.SIGINT)
        out, err = replay.communicate(timeout=30)
    assert "plays from the start when a Foxglove client subscribes" in out, out + err
    assert out.count("playing run fx") == 2, out
