"""Where runs execute. A run is always one ``swarmemu run`` subprocess (its own router on a
fresh loopback port, its own process group), so runs are isolated from each other and
from the experiment, and a stop is the launcher's own clean SIGTERM path.

- ``local``: a pool of ``jobs`` worker threads on this machine, each supervising one run
  process at a time.
- ``dask``: each run is a task on a Dask distributed worker; the task runs the swarm in a
  temporary folder on the worker host and returns its files, which are written into OUT.
  A stop sets a distributed Event the tasks poll.

Engines (how a run simulates the swarm): ``processes`` (one OS process per UAV, the
launcher) and ``inprocess`` (the whole swarm in the run's one process, lockstep only,
emulator/inprocess.py); either is the ``swarmemu run --engine`` of the run's subprocess.
"""

from __future__ import annotations

import concurrent.futures as cf
import ctypes
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from emulator.errors import ConfigError, EmulatorError

#: after SIGTERM a run's launcher stops its swarm in order; past this it is killed
STOP_GRACE_S = 45.0
ENGINES = {"processes": "one OS process per UAV through `swarmemu run` (the launcher)",
           "inprocess": "the whole swarm in one process, no middleware (lockstep only)"}


def check_engine(name: str) -> str:
    if name in ENGINES:
        return name
    raise ConfigError(f"--engine: unknown engine {name!r}; accepted engines: " + ", ".join(ENGINES))


@dataclass(frozen=True)
class RunTask:
    cell: str
    seed: int
    run_id: str
    scenario: dict[str, Any]  # resolved scenario (seed and clock applied)
    timeout_s: float
    engine: str = "processes"
    figures: bool = True  # the run draws its own order.png and trajectories.png


@dataclass
class RunOutcome:
    cell: str
    seed: int
    status: str  # ok | failed | interrupted
    error: str = ""
    wall_s: float = 0.0
    files: dict[str, bytes] = field(default_factory=dict)  # dask: the run folder's files
    worker: str = ""  # dask: HOST:FOLDER the run ran in on its worker (deleted since)


def _pdeathsig() -> None:  # in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _error_line(log: Path) -> str:
    try:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "no launcher log"
    for ln in reversed(lines):
        if "error:" in ln:
            return ln.strip()
    return " | ".join(lines[-3:]) if lines else "launcher printed nothing"


def execute(task: RunTask, out_dir: Path, should_stop: Callable[[], bool]) -> RunOutcome:
    """Run one swarm into ``out_dir`` (replaced); never raises for a failed run.

    The launcher gets an empty ``out_dir``; its input scenario and its console log live
    beside it while it runs, and the log moves in as ``launcher.log`` at the end."""
    t0 = time.monotonic()
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    scenario_file = out_dir.parent / f".{out_dir.name}.scenario.json"
    scenario_file.write_text(json.dumps(task.scenario, indent=2) + "\n")
    log = out_dir.parent / f".{out_dir.name}.launcher.log"
    cmd = [sys.executable, "-m", "emulator.cli", "run", str(scenario_file), "--out", str(out_dir),
           "--run-id", task.run_id, "--no-dashboard", "--quiet", "--engine", task.engine]
    if not task.figures:
        cmd.append("--no-figures")
    # a fresh router port per run: parallel runs never share a router
    env = {**os.environ, "SWARMEMU_FRESH_PORT": "1"}
    # the cell's resolved scenario is the whole run: a worker's SWARMEMU_SET (a dask
    # worker's environment, not the client's, where the experiment refuses it) must not
    # change it (a review: 6 UAVs flew where experiment.json said 4)
    env.pop("SWARMEMU_SET", None)
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True, preexec_fn=_pdeathsig, env=env)
    why = ""
    while True:
        try:
            proc.wait(timeout=0.5)
            break
        except subprocess.TimeoutExpired:
            pass
        if should_stop():
            why = "interrupted"
        elif time.monotonic() - t0 > task.timeout_s:
            why = f"timed out after {task.timeout_s:.0f} s (experiment.run_timeout_s)"
        if why:
            _stop(proc)
            break
    wall = time.monotonic() - t0
    out_dir.mkdir(parents=True, exist_ok=True)
    error = _error_line(log)
    shutil.move(log, out_dir / "launcher.log")
    scenario_file.unlink(missing_ok=True)
    if why == "interrupted" and not is_complete(out_dir):  # (it may have just finished)
        return RunOutcome(task.cell, task.seed, "interrupted", "stopped by the user", wall)
    if why and why != "interrupted":
        return RunOutcome(task.cell, task.seed, "failed", why, wall)
    if proc.returncode != 0 and why != "interrupted":
        return RunOutcome(task.cell, task.seed, "failed",
                          f"swarmemu run exited with status {proc.returncode}: {error}", wall)
    report = read_report(out_dir)
    if report is None:
        return RunOutcome(task.cell, task.seed, "failed", "no readable report.json", wall)
    if not report.get("completed"):
        return RunOutcome(task.cell, task.seed, "failed",
                          "the run did not complete (the world ended early); see logs/", wall)
    return RunOutcome(task.cell, task.seed, "ok", "", wall)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM to the launcher (it stops its swarm and writes its outputs), then SIGKILL."""
    try:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # its children die with it (PDEATHSIG)
        except ProcessLookupError:
            pass
        proc.wait(timeout=10)


def read_report(run_dir: Path) -> dict[str, Any] | None:
    try:
        r = json.loads((run_dir / "report.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return r if isinstance(r, dict) else None


def is_complete(run_dir: Path) -> bool:
    """A run that needs no re-run: its report says it completed and was not interrupted."""
    r = read_report(run_dir)
    return bool(r and r.get("completed") and not r.get("interrupted"))


# --- executors ------------------------------------------------------------------------------------
class Executor:
    """``run(tasks, out_dir_of, stop)`` yields each finished task's outcome as it ends."""

    def run(self, tasks: Sequence[RunTask], out_dir_of: Callable[[RunTask], Path],
            stop: threading.Event) -> Iterator[RunOutcome]:
        raise NotImplementedError


class LocalExecutor(Executor):
    def __init__(self, jobs: int) -> None:
        self.jobs = jobs

    def run(self, tasks: Sequence[RunTask], out_dir_of: Callable[[RunTask], Path],
            stop: threading.Event) -> Iterator[RunOutcome]:
        def one(task: RunTask) -> RunOutcome:
            if stop.is_set():
                return RunOutcome(task.cell, task.seed, "interrupted", "not started")
            return execute(task, out_dir_of(task), stop.is_set)

        pool = cf.ThreadPoolExecutor(max_workers=self.jobs, thread_name_prefix="run")
        try:
            pending = {pool.submit(one, t) for t in tasks}
            while pending:
                done, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    yield f.result()
        finally:
            stop.set() if pending else None  # a consumer that stopped early stops the runs
            pool.shutdown(wait=True)


def remote_run(task: RunTask, stop_event_name: str) -> RunOutcome:
    """A Dask task: run in a temporary folder on the worker, return the folder's files."""
    from distributed import Event

    stop = Event(stop_event_name)
    last = [0.0, False]

    def should_stop() -> bool:  # ask the scheduler at most once a second
        now = time.monotonic()
        if now - last[0] >= 1.0:
            last[0] = now
            try:
                last[1] = bool(stop.is_set())
            except Exception:  # scheduler gone: stop
                last[1] = True
        return bool(last[1])

    with tempfile.TemporaryDirectory(prefix="swarmemu-task-") as tmp:
        run_dir = Path(tmp) / "run"
        outcome = execute(task, run_dir, should_stop)
        outcome.files = {str(p.relative_to(run_dir)): p.read_bytes()
                         for p in sorted(run_dir.rglob("*")) if p.is_file()}
        outcome.worker = f"{socket.gethostname()}:{run_dir}"
    return outcome


class DaskExecutor(Executor):
    def __init__(self, scheduler: str, jobs: int | None) -> None:
        if not scheduler:
            raise ConfigError("--scheduler: required with --executor dask (e.g. tcp://HOST:8786)")
        if not re.fullmatch(r"(tcp|tls|inproc|ucx|ws|wss)://[^\s:/]+(:\d{1,5})?/?|[^\s:/]+:\d{1,5}",
                            scheduler):  # before anything is written (a review: a traceback)
            raise ConfigError(f"--scheduler: {scheduler!r} is not a Dask scheduler address; "
                              "accepted: tcp://HOST:PORT (e.g. tcp://10.0.0.5:8786)")
        self.scheduler = scheduler
        self.jobs = jobs

    def run(self, tasks: Sequence[RunTask], out_dir_of: Callable[[RunTask], Path],
            stop: threading.Event) -> Iterator[RunOutcome]:
        try:
            from distributed import Client, Event
        except ImportError as e:
            raise EmulatorError("--executor dask needs the `distributed` package: "
                                "pip install 'swarmemu[dask]'") from e
        try:
            client = Client(self.scheduler, timeout=20, set_as_default=False)
        except (OSError, ValueError) as e:
            raise EmulatorError(f"--scheduler {self.scheduler}: no Dask scheduler answered ({e})") from e
        name = f"swarmemu-stop-{os.getpid()}-{time.monotonic_ns()}"
        event = Event(name, client=client)
        event.clear()
        cap = self.jobs or len(tasks)
        queue = list(tasks)
        futures: dict[Any, RunTask] = {}
        try:
            stopping = False
            while queue or futures:
                if stop.is_set() and not stopping:
                    stopping = True
                    event.set()  # the tasks in flight stop their swarms
                    for t in queue:
                        yield RunOutcome(t.cell, t.seed, "interrupted", "not started")
                    queue.clear()
                while queue and len(futures) < cap:
                    t = queue.pop(0)
                    f = client.submit(remote_run, t, name, pure=False, key=f"swarmemu-{t.run_id}")
                    futures[f] = t
                done = [f for f in futures if f.done()]
                if not done:
                    time.sleep(0.2)
                    continue
                for f in done:
                    t = futures.pop(f)
                    try:
                        outcome = f.result()
                    except Exception as e:  # the worker died or the task could not run
                        outcome = RunOutcome(t.cell, t.seed, "failed", f"dask task failed: {e!r}")
                    _write_files(out_dir_of(t), outcome)
                    yield outcome
        finally:
            if futures:
                event.set()
            client.close()


def _write_files(run_dir: Path, outcome: RunOutcome) -> None:
    """A dask run's files into its folder in OUT. Its report.json's ``out_dir`` is this
    folder, as a local run's is (a review: it named the worker's temporary folder, deleted
    when the task ended); where it ran is ``worker`` in its outcome.json."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    for rel, data in outcome.files.items():
        p = run_dir / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if rel == "report.json":
            data = _moved_report(data, run_dir)
        p.write_bytes(data)
    outcome.files = {}


def _moved_report(data: bytes, run_dir: Path) -> bytes:
    """report.json's bytes with ``out_dir`` = ``run_dir``, written as the run writes it
    (emulator/report.py: indent 2); anything unreadable is kept as it came."""
    try:
        report = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return data
    if not isinstance(report, dict) or "out_dir" not in report:
        return data
    report["out_dir"] = str(run_dir)
    return (json.dumps(report, indent=2) + "\n").encode()


EXECUTORS = {"local": "a pool of --jobs runs on this machine",
             "dask": "Dask distributed: each run a task on a worker (--scheduler tcp://HOST:8786)"}


def make_executor(name: str, jobs: int, scheduler: str | None, jobs_given: bool) -> Executor:
    if name == "local":
        if scheduler:  # (a review: taken silently, and recorded in the sessions as used)
            raise ConfigError("--scheduler: only with --executor dask (the local executor "
                              "runs on this machine)")
        return LocalExecutor(jobs)
    if name == "dask":
        return DaskExecutor(scheduler or "", jobs if jobs_given else None)
    raise ConfigError(f"--executor: unknown executor {name!r}; accepted: " + ", ".join(EXECUTORS))
