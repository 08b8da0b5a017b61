"""Tests of emulator/report.py reading a log: a truncated file is reported as truncated,
a damaged chunk is skipped and said, a file that is not MCAP is a clear error."""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import pytest
from conftest import ROOT, swarmemu_cmd

from emulator import config
from emulator.errors import EmulatorError
from emulator.keys import Keys
from emulator.protocol import Summary, Truth
from emulator.recorder import McapRecorder
from emulator.report import report_from_mcap

FRAMES = 300  # 30 s of sim time at 10 Hz: hover 10 s, then swarming


def _write_log(path: Path, compression: str = "none") -> None:
    sc = config.load(None, ["swarm.n=2", f'record.compression="{compression}"'])
    rec = McapRecorder(path, sc, "r1")
    key = Keys("r1").truth
    for k in range(FRAMES):
        t = k / 10
        msg = Truth(k=k, t=t, ids=(0, 1), x=(0.0, 6.0), y=(0.0, 0.0), z=(2.5, 2.5),
                    yaw=(0.0, 0.0), vx=(0.0, 0.0), vy=(0.0, 0.0),
                    phase="swarming" if t >= 10.0 else "hover", alive=(0, 1))
        rec.write(key, msg.encode(), wall_ns=k)
        if k % 50 == 49:
            rec.writer.flush()  # what the recorder does every second: one chunk each
    rec.finish()


@pytest.fixture
def log(tmp_path: Path) -> Path:
    path = tmp_path / "run.mcap"
    _write_log(path)
    return path


def test_complete_log_reads_whole(log: Path) -> None:
    report, _ = report_from_mcap(log)
    assert report["log_complete"] is True and report["report_source"] == "mcap"
    assert report["truth_frames"] == FRAMES
    assert len(report["order_series"]) == 20  # swarming from 10.0 s to 29.9 s


@pytest.mark.parametrize("compression", ["none", "zstd"])
@pytest.mark.parametrize("keep", [0.5, 0.8, 0.99])
def test_truncated_log_keeps_the_complete_records(log: Path, keep: float,
                                                  compression: str) -> None:
    _write_log(log, compression)
    data = log.read_bytes()
    cut = log.with_name("cut.mcap")
    cut.write_bytes(data[:int(len(data) * keep)])
    report, _ = report_from_mcap(cut)
    assert report["log_complete"] is False
    assert report["report_source"] == "mcap (truncated log)"
    # every flushed chunk before the cut is read, the cut one is lost
    assert report["truth_frames"] % 50 == 0
    assert FRAMES * keep - 100 <= report["truth_frames"] <= FRAMES


def test_a_corrupt_chunk_is_skipped_and_the_rest_kept(log: Path) -> None:
    """Issue 15 row 12: a damaged chunk (its CRC fails) is skipped, every intact chunk
    before and after it is kept, and the report says what was lost."""
    data = log.read_bytes()
    frame = b'"k":150,'  # a message of the uncompressed log, made into invalid JSON
    at = data.index(frame)
    bad = log.with_name("bad.mcap")
    bad.write_bytes(data[:at] + b'"k"#150,' + data[at + len(frame):])
    report, _ = report_from_mcap(bad)
    assert report["log_complete"] is False
    assert report["report_source"] == "mcap (1 damaged chunk(s) skipped)"
    assert report["truth_frames"] == FRAMES - 50  # the chunk of frames 150..199 only
    gap = report["log_damage"]["gaps"][0]
    assert (gap["sim_from_s"], gap["sim_to_s"]) == (14.9, 20.0)
    assert report["log_damage"]["chunks_skipped"] == 1


    assert report["truth_gaps"] == [[150, 199]]
    # the log cannot vouch for what it lost: not "degraded" (a review: the lost chunk's
    # refs read as the network's exchange-rate shortfall)
    reasons = report["fidelity"]["reasons"]
    assert report["fidelity"]["verdict"] == "unknown"
    assert reasons[0].startswith("the log is damaged (1 damaged chunk(s) skipped): the "
                                 "verdict cannot vouch for what it lost")
    assert "50 frames missing in 1 gap(s), first 150-199" in reasons


def test_a_damaged_last_chunk_before_an_intact_footer_is_a_damaged_chunk(log: Path) -> None:
    """The last chunk damaged, the summary and footer after it intact: a damaged chunk
    skipped (the file was not cut), its frames missing to the end."""
    data = log.read_bytes()
    frame = f'"k":{FRAMES - 1},'.encode()
    at = data.index(frame)
    bad = log.with_name("bad_last.mcap")
    bad.write_bytes(data[:at] + f'"k"#{FRAMES - 1},'.encode() + data[at + len(frame):])
    report, _ = report_from_mcap(bad)
    assert report["report_source"] == "mcap (1 damaged chunk(s) skipped)"
    damage = report["log_damage"]
    assert damage["truncated_tail"] is False and damage["chunks_skipped"] == 1
    assert report["truth_frames"] == FRAMES - 50  # the last chunk: frames 250..299
    assert (damage["gaps"][0]["sim_from_s"], damage["gaps"][0]["sim_to_s"]) == (24.9, None)
    # its summary went with the chunk: the log does not say the run failed, it says it
    # cannot tell (a review: "the run did not complete" of a run that had)
    reasons = report["fidelity"]["reasons"]
    assert report["completed"] is False and report["fidelity"]["verdict"] == "unknown"
    assert not any(r.startswith("the run did not complete") for r in reasons)
    [end] = [r for r in reasons if r.startswith("the log holds no end of the run")]
    assert "whether it completed is not in it (the log ends at sim time" in end
    assert "the frames that ran" not in end  # they ran; the log lost them


@pytest.mark.parametrize("cut", [1, 4, 8])
def test_a_log_cut_inside_its_closing_magic_is_a_truncated_tail(log: Path, cut: int) -> None:
    """Review E1: a file cut by 1-8 bytes (the closing magic) read `log_complete: true`,
    while MCAP readers refuse it."""
    bad = log.with_name("cut.mcap")
    bad.write_bytes(log.read_bytes()[:-cut])
    report, _ = report_from_mcap(bad)
    assert report["log_complete"] is False and report["log_damage"]["truncated_tail"] is True
    assert report["truth_frames"] == FRAMES  # every record is still there, and kept
    assert report["fidelity"]["verdict"] == "unknown"


def test_a_flipped_byte_in_the_summarys_channel_copy_is_damage_not_a_new_channel(
        log: Path) -> None:
    """Review E2: the summary section repeats the channel records without a CRC of their
    own; one byte flipped there (type "truth" -> "Truth") re-typed the channel, every
    truth was dropped, and the report said the log was whole (truth_frames 0). The
    chunk's (CRC-checked) definition stands; the disagreement is a `damaged summary`."""
    import struct

    data = bytearray(log.read_bytes())
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)
    topic = data.find(b"/truth", summary_start)
    at = data.find(b"truth", topic + len(b"/truth"))
    assert summary_start < topic < at, (summary_start, topic, at)
    data[at] = ord("T")
    bad = log.with_name("flip.mcap")
    bad.write_bytes(bytes(data))
    report, _ = report_from_mcap(bad)
    assert report["truth_frames"] == FRAMES and report["truth_digest"] is not None
    assert report["log_complete"] is False
    assert [g["what"] for g in report["log_damage"]["gaps"]] == ["damaged summary"]
    assert report["log_damage"]["bytes_skipped"] == 0
    assert report["report_source"] == "mcap (its summary section damaged)"


def test_frames_the_recorder_never_heard_make_the_report_degraded(tmp_path: Path) -> None:
    """A recorder whose link was closed misses frames without any damage in the file:
    the report lists them and says degraded (docs/reliability.md)."""
    sc = config.load(None, ["swarm.n=2"])
    rec = McapRecorder(tmp_path / "run.mcap", sc, "r1")
    for k in [*range(0, 40), *range(70, 100)]:
        msg = Truth(k=k, t=k / 10, ids=(0, 1), x=(0.0, 6.0), y=(0.0, 0.0), z=(2.5, 2.5),
                    yaw=(0.0, 0.0), vx=(0.0, 0.0), vy=(0.0, 0.0), phase="hover", alive=(0, 1))
        rec.write(Keys("r1").truth, msg.encode(), wall_ns=k)
    rec.finish()
    report, _ = report_from_mcap(tmp_path / "run.mcap")
    assert report["log_complete"] is True and report["truth_frames"] == 70
    assert report["truth_gaps"] == [[40, 69]]
    assert report["fidelity"]["verdict"] == "degraded"


@pytest.mark.parametrize("kept, ran, gaps", [
    (range(30, 100), 100, [[0, 29]]),  # the log lost its start
    (range(0, 60), 100, [[60, 99]]),  # ... its end, before the world's summary
    ([*range(10, 40), *range(70, 90)], 100, [[0, 9], [40, 69], [90, 99]]),
    (range(0, 100), 100, []),  # a whole log
])
def test_frames_missing_at_a_logs_start_or_end_are_gaps_too(
        tmp_path: Path, kept: range | list[int], ran: int, gaps: list[list[int]]) -> None:
    """The world's frames run from 0 to its summary's frames - 1: what the log lacks
    before its first truth or after its last is as missing as a hole between two."""
    sc = config.load(None, ["swarm.n=2", "run.duration_s=8", "run.hover_s=2"])
    keys = Keys("r1")
    rec = McapRecorder(tmp_path / "run.mcap", sc, "r1")
    for k in kept:
        msg = Truth(k=k, t=k / 10, ids=(0, 1), x=(0.0, 6.0), y=(0.0, 0.0), z=(2.5, 2.5),
                    yaw=(0.0, 0.0), vx=(0.0, 0.0), vy=(0.0, 0.0), phase="hover", alive=(0, 1))
        rec.write(keys.truth, msg.encode(), wall_ns=k)
    rec.write(keys.summary, Summary(t=(ran - 1) / 10, wall_s=1.0, frames=ran, lost=(),
                                    lost_why=(), invalid=0, contacts=0,
                                    completed=True).encode(), wall_ns=ran)
    rec.finish()
    report, _ = report_from_mcap(tmp_path / "run.mcap")
    assert report["truth_frames"] == len(kept)
    assert report["truth_gaps"] == gaps
    missing = sum(b - a + 1 for a, b in gaps)
    assert missing + len(kept) == ran
    reasons = report["fidelity"].get("reasons", [])
    if gaps:
        assert report["fidelity"]["verdict"] == "degraded"
        assert f"{missing} frames missing in {len(gaps)} gap(s), first {gaps[0][0]}-{gaps[0][1]}" \
            in reasons
    else:
        assert not any("missing" in r for r in reasons)


def test_not_an_mcap_file_is_a_clear_error_on_the_command_line(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("these are not the logs you are looking for\n" * 20)
    with pytest.raises(EmulatorError, match=r"not a readable MCAP log \(InvalidMagic: "):
        report_from_mcap(path)
    cli = subprocess.run(swarmemu_cmd("report", str(path)), cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert cli.returncode == 2 and cli.stdout == ""
    lines = cli.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("swarmemu report: error: ") and "truncated" not in lines[0]


@pytest.mark.parametrize("n, named", [(4, 4), (10, 10), (11, 0), (100, 0)])
def test_trajectories_legend_names_each_uav_only_while_each_has_its_own_colour(
        n: int, named: int) -> None:
    from emulator import plots

    paths = {i: [(0.1 * k, float(i), 0.5 * k, 0.0) for k in range(5)] for i in range(n)}
    fig = plots.trajectories_figure(paths)
    ax = fig.axes[0]
    legend = ax.get_legend()
    assert (len(legend.get_texts()) if legend is not None else 0) == named
    notes = [t.get_text() for t in ax.texts]
    assert notes == ([] if named else [f"{n} UAVs (colours repeat every 10; o: start)"])
    assert len(ax.lines) == 2 * n  # a path and a start marker each
    plots.plt.close(fig)


def test_the_live_report_reaches_back_to_netems_last_statistics_with_links() -> None:
    """The launcher decodes netem's statistics only at the end: when the last valid ones
    leave the links out (a large swarm whose netem stopped before its final message), the
    report takes the latest totals and the links of the last message that has them."""
    from emulator import bus
    from emulator.keys import Keys
    from emulator.launcher import LiveView
    from emulator.protocol import NetemStats

    class Payload:
        def __init__(self, data: bytes) -> None:
            self.data = data

        def to_bytes(self) -> bytes:
            return self.data

    class Sample:  # what LiveView reads of a zenoh.Sample
        def __init__(self, key: str, data: bytes) -> None:
            self.key_expr, self.payload, self.attachment = key, Payload(data), None

    view = LiveView(config.load(None, ["swarm.n=40"]), "lv", bus.RunSigner(None))
    key = Keys("lv").netem_stats
    links = {"0->1": {"sent": 3, "delivered": 2}}
    for t, omitted in [(1.0, False), (2.0, True), (3.0, True)]:
        view.on_sample(Sample(key, NetemStats(t=t, totals={"sent": int(t)},
                                              links={} if omitted else links,
                                              links_omitted=omitted).encode()))
    view.on_sample(Sample(key, b"\x93garbage"))  # an invalid last one is passed over
    assert view.report()["network"] == {"totals": {"sent": 3}, "links": links, "sources": {},
                                        "t": 3.0, "final": False}


def test_the_live_view_waits_for_netems_final_statistics() -> None:
    """CI, under load: the launcher made its report before netem's final statistics had
    reached it (the recorder had them), and reported 1 520 relay deliveries of the 2 280
    the log held. The view now waits for them (``wait_netem_final``), and says whether the
    network's numbers are the final ones."""
    from emulator import bus
    from emulator.launcher import LiveView
    from emulator.protocol import NetemStats

    class Payload:
        def __init__(self, data: bytes) -> None:
            self.data = data

        def to_bytes(self) -> bytes:
            return self.data

    class Sample:
        def __init__(self, key: str, data: bytes) -> None:
            self.key_expr, self.payload, self.attachment = key, Payload(data), None

    view = LiveView(config.load(None, ["swarm.n=4"]), "lv", bus.RunSigner(None))
    key = Keys("lv").netem_stats

    def stats(t: float, final: bool) -> Sample:
        return Sample(key, NetemStats(t=t, totals={"relay_deliveries": int(4 * t)}, links={},
                                      final=final).encode())

    view.on_sample(stats(2.0, False))
    t0 = time.monotonic()
    assert view.wait_netem_final(0.2) is False
    assert 0.2 <= time.monotonic() - t0 < 2.0
    late = threading.Timer(0.3, lambda: view.on_sample(stats(3.0, True)))
    late.start()
    try:
        assert view.wait_netem_final(10.0) is True
    finally:
        late.join()
    with view.lock:
        network = view.report()["network"]
    assert network["final"] is True and network["t"] == 3.0
    assert network["totals"] == {"relay_deliveries": 12}


@pytest.mark.parametrize("final", [True, False])
def test_a_completed_run_without_netems_final_statistics_says_so(
        tmp_path: Path, final: bool) -> None:
    """A completed run whose last netem statistics are not the final ones (netem died, or
    they never reached the report) counts the network short of the run's end: the report
    says where its counts stop, and the verdict is not ``ok``."""
    from emulator.protocol import NetemStats

    sc = config.load(None, ["swarm.n=2", "run.duration_s=8", "run.hover_s=2"])
    keys = Keys("r1")
    rec = McapRecorder(tmp_path / "run.mcap", sc, "r1")
    for k in range(100):
        msg = Truth(k=k, t=k / 10, ids=(0, 1), x=(0.0, 6.0), y=(0.0, 0.0), z=(2.5, 2.5),
                    yaw=(0.0, 0.0), vx=(0.0, 0.0), vy=(0.0, 0.0), phase="hover", alive=(0, 1))
        rec.write(keys.truth, msg.encode(), wall_ns=k)
        if k % 10 == 0 and k:
            rec.write(keys.netem_stats, NetemStats(t=k / 10, totals={}, links={}).encode(),
                      wall_ns=k)
    rec.write(keys.summary, Summary(t=9.9, wall_s=1.0, frames=100, lost=(), lost_why=(),
                                    invalid=0, contacts=0, completed=True).encode(), wall_ns=100)
    if final:
        rec.write(keys.netem_stats, NetemStats(t=9.9, totals={}, links={}, final=True).encode(),
                  wall_ns=101)
    rec.finish()
    report, _ = report_from_mcap(tmp_path / "run.mcap")
    assert report["completed"] is True
    assert report["network"]["final"] is final
    assert report["network"]["t"] == (9.9 if final else 9.0)
    said = [r for r in report["fidelity"].get("reasons", [])
            if r.startswith("netem's final statistics are not in this report")]
    if final:
        assert said == []
    else:
        assert said == ["netem's final statistics are not in this report (the counts stop at "
                        "sim time 9.0 of 9.9 s): the network's numbers and the relay's "
                        "lateness leave out its last statistics"]
        assert report["fidelity"]["verdict"] != "ok"


def test_a_log_from_before_late_answers_were_counted_says_null_not_zero(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # a realtime run's clocks carry the world's late answers since 24 Dec; a log written
    # before has clocks without the field, and its report must not claim 0 of them
    from emulator import logformat
    from emulator.protocol import Clock

    def write(path: Path, late: int) -> None:
        sc = config.load(None, ["swarm.n=2", 'run.clock="realtime"'])
        rec = McapRecorder(path, sc, "r1")
        for k in range(FRAMES):
            t = k / 10
            rec.write(Keys("r1").truth, Truth(
                k=k, t=t, ids=(0, 1), x=(0.0, 6.0), y=(0.0, 0.0), z=(2.5, 2.5), yaw=(0.0, 0.0),
                vx=(0.0, 0.0), vy=(0.0, 0.0), phase="swarming" if t >= 10.0 else "hover",
                alive=(0, 1)).encode(), wall_ns=k)
            rec.write(Keys("r1").clock, Clock(
                k=k, t=t, mode="realtime", frame_s=0.1, wall_s=t, rtf=1.0, overruns=0,
                expected=2, alive=2, duration_s=30.0, late_answers=late,
                answers_due=2 * k).encode(), wall_ns=k)
        rec.finish()

    write(tmp_path / "new.mcap", late=7)
    new, _ = report_from_mcap(tmp_path / "new.mcap")
    due = 2 * (FRAMES - 1)  # the last clock's count (this log has no refs)
    assert new["fidelity"]["world"]["late_answers"] == 7
    assert new["fidelity"]["world"]["answers"] == due
    assert f"7 of {due} answers came after the next frame's physics began" \
        in new["fidelity"]["reasons"]
    # 24 Dec, before answers_due: the refs in the log stand for the answers (none here)
    fields = logformat._FIELDS["clock"]
    monkeypatch.setitem(logformat._FIELDS, "clock",
                        tuple(f for f in fields if f != "answers_due"))
    write(tmp_path / "mid.mcap", late=7)
    mid, _ = report_from_mcap(tmp_path / "mid.mcap")
    assert mid["fidelity"]["world"]["answers"] == 0
    assert "7 of 0 answers came after the next frame's physics began" in mid["fidelity"]["reasons"]
    monkeypatch.setitem(logformat._FIELDS, "clock",  # the recorder before either
                        tuple(f for f in fields if f not in ("late_answers", "answers_due")))
    write(tmp_path / "old.mcap", late=0)
    old, _ = report_from_mcap(tmp_path / "old.mcap")
    assert old["fidelity"]["world"]["late_answers"] is None
    assert old["fidelity"]["world"]["answers"] is None
    assert not any("answers came after" in r for r in old["fidelity"]["reasons"])


def test_report_beside_a_run_keeps_the_runs_report_and_draws_the_figures(
        tmp_path: Path) -> None:
    """`swarmemu report OUT/run.mcap` after `swarmemu run --no-figures`: the run's own
    report.json (which holds what the log cannot: a failure, an interrupt) stays byte for
    byte, the figures are drawn; with --out the log's report is written there."""
    import json

    out = tmp_path / "run"
    run = subprocess.run(swarmemu_cmd("run", "scenarios/thesis_exchange.toml", "--out", str(out),
                                      "--duration", "3", "--set", "run.hover_s=1",
                                      "--no-figures", "--quiet"),
                         cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr
    written = (out / "report.json").read_bytes()
    assert not (out / "order.png").exists()
    cli = subprocess.run(swarmemu_cmd("report", str(out / "run.mcap"), "--json"), cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    assert (out / "report.json").read_bytes() == written
    assert f"kept {out / 'report.json'} (the run's own" in cli.stderr
    for name in ("order.png", "trajectories.png"):
        assert (out / name).stat().st_size > 1000
    printed = json.loads(cli.stdout)
    assert printed["truth_frames"] == json.loads(written)["truth_frames"] == 41
    elsewhere = tmp_path / "from_log"
    cli = subprocess.run(swarmemu_cmd("report", str(out / "run.mcap"), "--out", str(elsewhere)),
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    from_log = json.loads((elsewhere / "report.json").read_text())
    assert from_log["truth_frames"] == 41 and "interrupted" not in from_log
    assert "kept" not in cli.stderr


def test_the_order_plot_of_a_run_stopped_before_swarming_warns_nothing(tmp_path: Path) -> None:
    """A review: a short interrupted run printed matplotlib's 'No artists with labels
    found to put in legend' on stderr."""
    import warnings

    from emulator import plots
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plots.order_plot({"order_series": [], "scenario": "s", "n_agents": 4}, tmp_path / "o.png")
    assert (tmp_path / "o.png").stat().st_size > 1000


def test_sim_duration_is_the_frames_time_as_written(tmp_path: Path) -> None:
    """A review: report.json said sim_duration_s 7.1000000000000005 (k * frame_s)."""
    sc = config.load(None, ["swarm.n=2"])
    rec = McapRecorder(tmp_path / "run.mcap", sc, "r1")
    for k in range(72):
        msg = Truth(k=k, t=k * 0.1, ids=(0, 1), x=(0.0, 6.0), y=(0.0, 0.0), z=(2.5, 2.5),
                    yaw=(0.0, 0.0), vx=(0.0, 0.0), vy=(0.0, 0.0), phase="swarming", alive=(0, 1))
        rec.write(Keys("r1").truth, msg.encode(), wall_ns=k)
    rec.finish()
    assert 71 * 0.1 == 7.1000000000000005
    report, _ = report_from_mcap(tmp_path / "run.mcap")
    assert repr(report["sim_duration_s"]) == "7.1"
    assert repr(report["swarming_end_s"]) == "7.1"
    from emulator.faultreport import fault_entries

    (entry,) = fault_entries([{"fault": 0, "phase": "start", "kind": "crash", "targets": [1],
                               "t": 82 * 0.1}], [], [], [], [], last_t=9.0)
    assert repr(entry["start_s"]) == "8.2"


def test_a_log_with_a_ref_on_another_agents_key_is_not_believed(tmp_path: Path) -> None:
    """A review: a log written before the recorder sent such a ref to _invalid kept it
    as agent 2's ref on agent/1/ref, and `swarmemu report` took its 500 late steps."""
    import json

    from mcap.writer import Writer

    from emulator.recorder import McapRecorder

    sc = config.load(None, ["swarm.n=2", "run.duration_s=2", "run.hover_s=1"])
    path = tmp_path / "run.mcap"
    rec = McapRecorder(path, sc, "r1")
    keys = Keys("r1")
    for k in range(31):
        msg = Truth(k=k, t=k / 10, ids=(0, 1), x=(0.0, 6.0), y=(0.0, 0.0), z=(2.5, 2.5),
                    yaw=(0.0, 0.0), vx=(0.0, 0.0), vy=(0.0, 0.0), phase="swarming",
                    alive=(0, 1))
        rec.write(keys.truth, msg.encode(), wall_ns=k)
    # what the old recorder wrote: a plain ref record, alone on the key it came on
    writer: Writer = rec.writer
    schema = writer.register_schema(name="swarmemu.ref", encoding="jsonschema", data=b"{}")
    channel = writer.register_channel(topic=keys.agent(1, "ref"), message_encoding="json",
                                      schema_id=schema, metadata={"type": "ref"})
    forged = {"v": 1, "k": 20, "t": 2.0, "id": 2, "x": 0.0, "y": 0.0, "z": 2.5, "yaw": 0.0,
              "state": "swarming", "neighbours": 0, "input_age_s": -1.0, "invalid": 777,
              "tx": [], "late_steps": 500, "skipped_steps": 400}
    writer.add_message(channel_id=channel, log_time=int(2e9), publish_time=0,
                       data=json.dumps(forged).encode())
    rec.finish()
    report, _ = report_from_mcap(path)
    assert report["fidelity"]["control"]["late_steps"] == 0
    assert report["invalid_by"]["agents"].get("2", 0) == 0
    assert report["invalid_logged"] == 1


def test_without_the_summary_the_worlds_lost_events_say_who_was_lost(tmp_path: Path) -> None:
    """A review: with the world SIGKILLed (no summary), lost_agents read [] while the
    report's own events held agent 2's loss, and its links were judged as live (verdict
    `degraded`, "24% of the promise"). The world's `lost` events now say who and why."""
    from emulator.protocol import Event, Ref

    sc = config.load(None, ["swarm.n=3", "run.hover_s=2", "run.duration_s=18"])
    rec = McapRecorder(tmp_path / "run.mcap", sc, "r1")
    keys = Keys("r1")
    for k in range(150):  # 15 s of 20: the world died, no summary
        t = round(k * 0.1, 9)
        ids = (0, 1, 2) if t < 6.0 else (0, 1)
        if k == 60:
            rec.write(keys.events, Event(t=t, kind="lost", id=2, text=(
                "agent 2 lost (liveliness lost); dropped from the barrier, the run goes "
                "on")).encode(), wall_ns=k)
        rec.write(keys.truth, Truth(k=k, t=t, ids=ids, x=tuple(6.0 * i for i in ids),
                                    y=(0.0,) * len(ids), z=(2.5,) * len(ids),
                                    yaw=(0.0,) * len(ids), vx=(0.0,) * len(ids),
                                    vy=(0.0,) * len(ids),
                                    phase="swarming" if t >= 2.0 else "hover",
                                    alive=ids).encode(), wall_ns=k)
        for i in ids:
            src = tuple(j for j in ids if j != i) if k % 5 == 0 else ()
            rec.write(keys.agent(i, "ref"), Ref(
                k=k, t=t, id=i, x=6.0 * i, y=0.0, z=2.5, yaw=0.0, state="swarming",
                neighbours=len(src), input_age_s=0.05, invalid=0, rx_src=src,
                rx_seq=(k // 5,) * len(src), rx_tx_s=(t - 0.05,) * len(src)).encode(),
                wall_ns=k)
    rec.finish()
    report, _ = report_from_mcap(tmp_path / "run.mcap")
    assert report["completed"] is False
    assert report["lost_agents"] == [2]
    assert report["lost_why"] == {"2": "liveliness lost"}
    ex = report["fidelity"]["exchange"]
    assert ex["links"] == 2, ex  # 0 <-> 1: the lost agent's links are not judged
    assert ex["rate_hz"]["p5"] == pytest.approx(2.0, abs=0.15), ex
    assert not any("exchange rate" in r for r in report["fidelity"].get("reasons", []))



def test_a_loss_has_one_wording_with_or_without_the_summary() -> None:
    """Review E3: one run's lost_why read "crash fault" from the summary and "crash fault
    3" from the lost event's text when the log had lost its summary. The event carries the
    summary's wording in its data; a log from before falls back to its text."""
    from emulator.protocol import Event, Truth
    from emulator.report import ReportBuilder

    sc = config.load(None, ["swarm.n=4"])
    for data, said in (({"why": "crash fault"}, "crash fault"), ({}, "crash fault 0")):
        b = ReportBuilder(sc, run_id="r")
        for k in range(5):
            b.ingest("truth", Truth(k=k, t=k / 10, ids=(0, 1, 2, 3), x=(0.0, 6.0, 0.0, 6.0),
                                    y=(0.0, 0.0, 6.0, 6.0), z=(2.5,) * 4, yaw=(0.0,) * 4,
                                    vx=(0.0,) * 4, vy=(0.0,) * 4, phase="hover",
                                    alive=(0, 1, 2, 3)))
        b.ingest("event", Event(t=0.3, kind="lost", id=3, text="agent 3 lost (crash fault 0)",
                                data=data))
        assert b.result("mcap")["lost_why"] == {"3": said}
