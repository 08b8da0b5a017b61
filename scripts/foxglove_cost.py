"""The recorder's added cost of the Foxglove channels, measured on the wire messages of a run.

    .venv/bin/python scripts/foxglove_cost.py [SCENARIO] [[--set] SECTION.KEY=VALUE ...]

SCENARIO defaults to scenarios/thesis_exchange.toml; each SECTION.KEY=VALUE overrides a
scenario key as `swarmemu run --set` does (e.g. run.duration_s=60). Lockstep only. The script runs the scenario once with the in-process engine
(the same messages a distributed lockstep run's recorder gets, in the same order) and
keeps every message on the bus. Bytes: what the Foxglove channels (/scene, /tf, /order,
/events) add to the log's message data, per sim second. CPU: the recorder's own writing
of those wire messages into a new MCAP, with and without the Foxglove channels (best of
3, process CPU time), per sim second of the run.

A log cannot be measured this way after the fact: its `rx` records hold deliveries
(sender, sequence), not the bytes netem delivered (docs/logs.md).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from emulator import config, inprocess
from emulator.errors import EmulatorError
from emulator.foxglove_scene import CHANNELS
from emulator.recorder import McapRecorder

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return 0
    args = [a for a in argv if a != "--set"]
    bad = [a for a in args if a.startswith("-")]
    path = (Path(args[0]) if args and "=" not in args[0]
            else ROOT / "scenarios/thesis_exchange.toml")
    overrides = [a for a in args if "=" in a]
    extra = [a for a in args[1:] if "=" not in a] + bad
    try:
        if extra:
            raise EmulatorError(f"unexpected arguments {' '.join(extra)}; usage: "
                                "foxglove_cost.py [SCENARIO] [[--set] SECTION.KEY=VALUE ...]")
        scenario = config.load(path, overrides)
        if scenario.run.clock != "lockstep":
            raise EmulatorError(f"run.clock = {scenario.run.clock!r}: this script runs the "
                                "in-process engine, lockstep only; set run.clock=\"lockstep\"")
    except EmulatorError as e:
        print(f"foxglove_cost: error: {e}", file=sys.stderr)
        return 2
    wire: list[tuple[str, bytes]] = []
    put = inprocess.LocalBus.put

    def tap(self: inprocess.LocalBus, key: str, payload: bytes) -> None:
        wire.append((key, payload))
        put(self, key, payload)

    inprocess.LocalBus.put = tap  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as d:
        run_id = "fgcost"
        report = inprocess.run(scenario, Path(d), run_id, figures=False)
        fox_bytes = other_bytes = 0
        with open(Path(d) / "run.mcap", "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                if channel.topic in CHANNELS:
                    fox_bytes += len(message.data)
                else:
                    other_bytes += len(message.data)
    inprocess.LocalBus.put = put  # type: ignore[method-assign]
    sim_s = report["sim_duration_s"]

    def cpu(with_foxglove: bool) -> float:
        best = float("inf")
        for _ in range(3):
            with tempfile.TemporaryDirectory() as d:
                rec = McapRecorder(Path(d) / "x.mcap", scenario, run_id)
                if not with_foxglove:
                    rec.write_foxglove = lambda *_: None  # type: ignore[method-assign]
                t0 = time.process_time()
                for key, payload in wire:
                    rec.write(key, payload, 0)
                rec.finish()
                best = min(best, time.process_time() - t0)
        return best

    with_fox, without = cpu(True), cpu(False)
    print(json.dumps({
        "sim_s": sim_s, "messages": len(wire),
        "foxglove_bytes_per_sim_s": round(fox_bytes / sim_s),
        "other_bytes_per_sim_s": round(other_bytes / sim_s),
        "foxglove_share_of_bytes": round(fox_bytes / (fox_bytes + other_bytes), 3),
        "recorder_cpu_s_without": round(without, 2), "recorder_cpu_s_with": round(with_fox, 2),
        "added_cpu_ms_per_sim_s": round((with_fox - without) / sim_s * 1e3, 2),
    }, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
