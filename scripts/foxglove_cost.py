"""The recorder's added cost of the Foxglove channels, measured on a finished run's log.

    .venv/bin/python scripts/foxglove_cost.py runs/<id>/run.mcap

Bytes: what the four channels add to the MCAP's message data, per sim second. CPU: the
recorder's own writing of every raw message of the log into a new MCAP, with and without
the Foxglove channels (best of 3, process CPU time), per sim second of the run.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from emulator.config import from_dict
from emulator.foxglove_scene import CHANNELS
from emulator.keys import Keys
from emulator.protocol import MESSAGE_TYPES
from emulator.recorder import McapRecorder
from emulator.report import read_mcap


def main(path: Path) -> None:
    meta, records, _ = read_mcap(path)
    scenario = from_dict(json.loads(meta["scenario"]))
    run_id = meta["run_id"]
    keys = Keys(run_id)
    raw: list[tuple[str, bytes]] = []
    fox_bytes = other_bytes = 0
    sim_s = 0.0
    for topic, type_name, obj in records:
        size = len(json.dumps(obj, separators=(",", ":")))
        if topic in CHANNELS:
            fox_bytes += size
            continue
        other_bytes += size
        cls = MESSAGE_TYPES.get(type_name)
        if cls is None or type_name == "netem_set":
            continue
        raw.append((topic, cls.from_json(obj).encode()))
        if type_name == "truth":
            sim_s = max(sim_s, obj["t"])
    assert all(keys.message_type(k) for k, _ in raw[:10])

    def cpu(with_foxglove: bool) -> float:
        best = float("inf")
        for _ in range(3):
            with tempfile.TemporaryDirectory() as d:
                rec = McapRecorder(Path(d) / "x.mcap", scenario, run_id)
                if not with_foxglove:
                    rec.write_foxglove = lambda msg, wall_ns: None  # type: ignore[method-assign]
                t0 = time.process_time()
                for key, payload in raw:
                    rec.write(key, payload, 0)
                rec.finish()
                best = min(best, time.process_time() - t0)
        return best

    with_fox, without = cpu(True), cpu(False)
    print(json.dumps({
        "sim_s": sim_s, "messages": len(raw),
        "foxglove_bytes_per_sim_s": round(fox_bytes / sim_s),
        "other_bytes_per_sim_s": round(other_bytes / sim_s),
        "foxglove_share_of_bytes": round(fox_bytes / (fox_bytes + other_bytes), 3),
        "recorder_cpu_s_without": round(without, 2), "recorder_cpu_s_with": round(with_fox, 2),
        "added_cpu_ms_per_sim_s": round((with_fox - without) / sim_s * 1e3, 2),
    }, indent=2))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
