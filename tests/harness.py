"""Fault and fuzz harness: real `swarmemu run`s, a real router, an outside Zenoh client.

* :class:`LiveRun` starts `swarmemu run`, finds its router (the router's log names it),
  follows the world's frames from outside, finds the pid of any role, and collects the
  exit status, the printed JSON report and stderr.
* :func:`fuzz_payloads` makes, for any message type, a seeded mix of random bytes,
  wrong-shape MessagePack, extreme numbers, oversized payloads and well-formed lies.
* :class:`Fuzzer` puts them on every key a run's processes subscribe to, from a client
  that does not hold the run's secret, and counts what it put where.
* :func:`expected_drops` says how many of them each receiver must have dropped and
  counted; :func:`check_truthful` is the checker (docs/reliability.md).
"""

from __future__ import annotations

import json
import math
import os
import random
import re
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
from conftest import ROOT, SCENARIOS, kill_all, processes_with, swarmemu_cmd

from emulator.protocol import (
    Clock,
    Event,
    Message,
    Mission,
    NetemStats,
    Odom,
    Pose,
    Ref,
    Rx,
    Summary,
    Truth,
    Uvdar,
)
from emulator.report import comparable, report_from_mcap

FRAME_S = 0.1


# --- a run, watched from outside -------------------------------------------------------------
class LiveRun:
    def __init__(self, out: Path, run_id: str, *extra: str, scenario: str = "thesis_exchange.toml",
                 env: dict[str, str] | None = None, quiet: bool = True) -> None:
        self.out = out
        self.run_id = run_id
        args = ["run", str(SCENARIOS / scenario), "--out", str(out), "--run-id", run_id]
        if quiet:
            args += ["--quiet", "--json"]
        self.proc = subprocess.Popen(swarmemu_cmd(*args, *extra), cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, **(env or {})})
        self.frame = -1
        self._session: Any = None
        self._cond = threading.Condition()
        self.stdout = ""
        self.stderr = ""

    def endpoint(self, timeout_s: float = 30.0) -> str:
        """The run's router, from its log (``swarmemu router listening on ...``)."""
        log = self.out / "logs" / "router.log"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self._early_exit()
            if log.exists():
                m = re.search(r"listening on (\S+)", log.read_text(errors="replace"))
                if m:
                    return m.group(1)
            time.sleep(0.05)
        raise AssertionError("the run's router never said where it listens")

    def _early_exit(self) -> str:
        out, err = self.proc.communicate()
        return f"swarmemu run ended early ({self.proc.returncode}):\n{err[-3000:]}"

    def watch(self, endpoint: str | None = None) -> None:
        """Follow the world's truth frames (self.frame) from an outside client."""
        import zenoh

        from emulator import bus

        self._session = zenoh.open(bus.client_config(endpoint or self.endpoint()))

        def on_truth(sample: zenoh.Sample) -> None:
            if sample.attachment is None:  # not the world's (it signs): a fuzz lie
                return
            try:
                k = msgpack.unpackb(sample.payload.to_bytes())["k"]
            except Exception:  # noqa: BLE001 - somebody's garbage on the truth key
                return
            if isinstance(k, int):
                with self._cond:
                    self.frame = max(self.frame, k)
                    self._cond.notify_all()

        self._session.declare_subscriber(f"swarm/{self.run_id}/truth", on_truth)

    def wait_frame(self, k: int, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.frame < k:
                assert self.proc.poll() is None, self._early_exit()
                left = deadline - time.monotonic()
                assert left > 0, f"frame {k} never came (last {self.frame})"
                self._cond.wait(min(left, 0.2))

    def pid(self, role: str, agent: int | None = None) -> int:
        if role == "router":  # its command line names its endpoint, not the run
            pids = set(processes_with(f"emulator.cli router --listen {self.endpoint()}"))
            assert len(pids) == 1, f"router: {pids}"
            return pids.pop()
        command = {"recorder": "record"}.get(role, role)
        pids = set(processes_with(self.run_id)) & set(processes_with(f"emulator.cli {command} "))
        if agent is not None:
            pids &= set(processes_with(f"--id {agent}"))
        assert len(pids) == 1, f"{role}: {pids}"
        return pids.pop()

    def signal(self, role: str, sig: int, agent: int | None = None) -> None:
        os.kill(self.pid(role, agent), sig)

    def finish(self, timeout_s: float = 120.0) -> tuple[int, dict[str, Any] | None]:
        try:
            self.stdout, self.stderr = self.proc.communicate(timeout=timeout_s)
        finally:
            if self._session is not None:
                self._session.close()
            kill_all(self.run_id)
        try:
            report = json.loads(self.stdout)
        except ValueError:
            report = None
        return self.proc.returncode, report

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        if self._session is not None:
            self._session.close()
        kill_all(self.run_id)


# --- fuzz payloads ---------------------------------------------------------------------------
KINDS = ("random_bytes", "wrong_shape", "extreme", "oversized", "lie")
EXTREMES = (2**64 - 1, 2**63, -(2**63), 1e308, -1e308, math.inf, -math.inf, math.nan, 5e-324)


def sample_message(type_name: str, agent: int, k: int, rng: random.Random) -> Message:
    """A well-formed message of ``type_name`` that no process of the run sent: a lie."""
    t = k * FRAME_S
    x, y = rng.uniform(-50, 50), rng.uniform(-50, 50)
    if type_name == "odom":
        return Odom(k=k, t=t, id=agent, x=x, y=y, z=2.5, yaw=0.3, vx=1.0, vy=0.0,
                    mission=rng.choice(("start", "land", "stop")), rx=False, uvdar=False)
    if type_name == "uvdar":
        return Uvdar(k=k, t=t, id=agent, detections=({"id": (agent + 1) % 4, "x": 1.0, "y": 0.0,
                                                      "z": 0.0, "cov": (1.0,) * 9},))
    if type_name == "ref":
        return Ref(k=k, t=t, id=agent, x=x, y=y, z=2.5, yaw=1.0, state="swarming", neighbours=3,
                   input_age_s=0.1, invalid=0,
                   payloads=(Pose(src=agent, seq=k, t=t, x=x, y=y, z=2.5, yaw=0.0).encode(),))
    if type_name == "rx":
        return Rx(k=k, t=t, id=agent,
                  payloads=(Pose(src=(agent + 1) % 4, seq=k, t=t, x=x, y=y, z=2.5,
                                 yaw=0.0).encode(),))
    if type_name == "truth":
        return Truth(k=k, t=t, ids=(0, 1, 2, 3), x=(x,) * 4, y=(y,) * 4, z=(2.5,) * 4,
                     yaw=(0.0,) * 4, vx=(0.0,) * 4, vy=(0.0,) * 4, phase="swarming",
                     alive=(0, 1, 2, 3))
    if type_name == "clock":
        return Clock(k=k, t=rng.choice((t, 1e9)), mode="lockstep", frame_s=FRAME_S, wall_s=1.0,
                     rtf=1.0, overruns=0, expected=4, alive=4, duration_s=1e9)
    if type_name == "summary":
        return Summary(t=t, wall_s=1.0, frames=k + 1, lost=(), lost_why=(), invalid=0,
                       contacts=0, completed=True)
    if type_name == "event":
        return Event(t=rng.choice((t, 1e9, 1e300)), kind="lost", id=agent, text="a lie")
    if type_name == "mission":
        return Mission(seq=3, cmd="land", at_s=t)
    if type_name == "netem_stats":
        return NetemStats(t=t, totals={"sent": 1e9}, links={})
    raise ValueError(type_name)


def fuzz_payloads(type_name: str, count: int, rng: random.Random, agent: int = 0,
                  k_near: int = 10) -> list[tuple[str, bytes]]:
    """``count`` seeded (kind, payload) pairs for one key carrying ``type_name``."""
    out: list[tuple[str, bytes]] = []
    for i in range(count):
        kind = KINDS[i % len(KINDS)]
        if type_name == "netem_set":  # operator text: only bytes that are not UTF-8 at all
            out.append(("random_bytes", b"\xff\xfe" + rng.randbytes(rng.randrange(0, 40))))
            continue
        k = max(0, k_near + rng.randrange(-5, 5))
        if kind == "random_bytes":
            data = rng.randbytes(rng.randrange(0, 64))
        elif kind == "wrong_shape":
            body = sample_message(type_name, agent, k, rng).to_json()
            choice = rng.randrange(6)
            if choice == 0:
                shaped: Any = list(body.values())
            elif choice == 1:
                shaped = rng.choice((42, "text", None, 1.5, True))
            elif choice == 2:
                shaped = {**body, "extra": 1}
            elif choice == 3:
                shaped = {key: v for key, v in body.items() if key != rng.choice(list(body))}
            elif choice == 4:
                shaped = {**body, "v": rng.choice((0, 2, "1", 1.0))}
            else:
                field_name = rng.choice([key for key in body if key != "v"])
                shaped = {**body, field_name: rng.choice(("str", [1, 2], {"a": 1}, None))}
            data = msgpack.packb(shaped, use_bin_type=True)
        elif kind == "extreme":
            body = sample_message(type_name, agent, k, rng).to_json()
            numeric = [key for key, v in body.items() if key != "v" and isinstance(v, (int, float))
                       and not isinstance(v, bool)]
            if numeric:
                body[rng.choice(numeric)] = rng.choice(EXTREMES)
            else:
                body["v"] = 2**64 - 1
            data = msgpack.packb(_blobs_back(type_name, body), use_bin_type=True)
        elif kind == "oversized":
            if i % 1000 == 3 and rng.random() < 0.25:  # now and then 0.5 .. 2 MB of bytes
                data = rng.randbytes(rng.randrange(500_000, 2_000_000))
            else:  # a long list where a number belongs, or a 64 kB string
                body = sample_message(type_name, agent, k, rng).to_json()
                body[rng.choice([key for key in body if key != "v"])] = (
                    "x" * 65_536 if rng.random() < 0.05 else [1] * 1_000)
                data = msgpack.packb(_blobs_back(type_name, body), use_bin_type=True)
        else:  # a well-formed lie, not signed by the run
            data = sample_message(type_name, agent, k, rng).encode()
        out.append((kind, data))
    return out


def _blobs_back(type_name: str, body: dict[str, Any]) -> dict[str, Any]:
    """to_json() base64-encodes blobs; on the wire they are bytes."""
    import base64

    if type_name in ("ref", "rx") and isinstance(body.get("payloads"), list):
        body["payloads"] = [base64.b64decode(p) if isinstance(p, str) else p
                            for p in body["payloads"]]
    return body


# --- the fuzzer ------------------------------------------------------------------------------
def run_keys(run_id: str, n: int) -> dict[str, tuple[str, int]]:
    """key -> (message type, agent id or -1): every key a process of the run subscribes to."""
    pre = f"swarm/{run_id}"
    keys = {f"{pre}/{suffix}": (t, -1) for suffix, t in (
        ("truth", "truth"), ("clock", "clock"), ("summary", "summary"), ("event", "event"),
        ("mission", "mission"), ("netem/stats", "netem_stats"), ("netem/set", "netem_set"))}
    for i in range(n):
        for ch in ("odom", "uvdar", "ref", "rx"):
            keys[f"{pre}/agent/{i}/{ch}"] = (ch, i)
    return keys


@dataclass
class Fuzzer:
    endpoint: str
    run_id: str
    n: int
    per_key: int
    seed: int = 15
    sent: dict[str, int] = field(default_factory=dict)
    by_kind: dict[str, int] = field(default_factory=dict)

    def run(self, k_near: int = 10) -> None:
        """Put ``per_key`` payloads on every key, interleaved, reliably (congestion: block)."""
        import zenoh

        from emulator import bus

        rng = random.Random(self.seed)
        plan = {key: fuzz_payloads(t, self.per_key, rng, max(agent, 0), k_near)
                for key, (t, agent) in run_keys(self.run_id, self.n).items()}
        with zenoh.open(bus.client_config(self.endpoint)) as s:
            pubs = {key: s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                    for key in plan}
            for i in range(self.per_key):
                for key, items in plan.items():
                    kind, data = items[i]
                    pubs[key].put(data)
                    self.sent[key] = self.sent.get(key, 0) + 1
                    self.by_kind[kind] = self.by_kind.get(kind, 0) + 1
            time.sleep(0.5)  # let the router hand the last ones on before the session closes

    def count(self, run_id: str, type_name: str, agent: int | None = None) -> int:
        return sum(c for key, c in self.sent.items()
                   if run_keys(run_id, self.n)[key][0] == type_name
                   and (agent is None or run_keys(run_id, self.n)[key][1] == agent))


def expected_drops(f: Fuzzer, lockstep_exchange: bool = True) -> dict[str, Any]:
    """How many fuzz messages each receiver of a lockstep pose-exchange run drops."""
    c = f.count
    rid = f.run_id
    world = c(rid, "ref") + (c(rid, "rx") if lockstep_exchange else 0)
    # netem also listens to the world's events (fault events, netem/faults.py)
    netem = (c(rid, "ref") + c(rid, "truth") + c(rid, "summary") + c(rid, "netem_set")
             + c(rid, "event")
             + (c(rid, "odom") if lockstep_exchange else 0))
    agents = {str(i): c(rid, "odom", i) + c(rid, "rx", i) + c(rid, "uvdar", i) + c(rid, "summary")
              for i in range(f.n)}
    return {"world": world, "netem": netem, "agents": agents}


def check_truthful(report: dict[str, Any], mcap: Path, reference_digest: str | None = None,
                   fuzz: Fuzzer | None = None) -> dict[str, Any]:
    """The checker: a report either says the run completed -- and then it did, truthfully
    (same truth as an undisturbed run when ``reference_digest`` is given) -- or says
    ``completed: false`` with the cause; every fuzz message was dropped and counted by
    each receiver and kept on the log's _invalid channel; the log and the live report
    agree. Returns the report recomputed from the log."""
    logged, _ = report_from_mcap(mcap)
    if report["completed"]:
        assert "failure" not in report
        assert logged["completed"] is True
        assert logged["truth_frames"] == report["truth_frames"]
        if reference_digest is not None:
            assert report["truth_digest"] == reference_digest
    else:
        assert report.get("failure") or report.get("interrupted"), \
            "a run that did not complete must say why"
    if fuzz is not None:
        want = expected_drops(fuzz)
        assert report["invalid_by"] == want, (report["invalid_by"], want)
        assert report["invalid_dropped"] == want["world"] + want["netem"] + sum(
            want["agents"].values())
        assert logged["invalid_logged"] == sum(fuzz.sent.values())
    if report.get("report_source") == "live" and "failure" not in report:
        assert comparable(logged) == comparable(report)
    return logged


def kill_frame(role: str, last_k: int, seed: int) -> int:
    """The seeded random frame at which ``role`` is killed."""
    return random.Random(f"{seed}:{role}").randrange(20, max(21, last_k - 20))


SIGKILL = signal.SIGKILL
