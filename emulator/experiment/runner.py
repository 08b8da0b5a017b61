"""`swarmemu experiment FILE`: run every (cell x seed), then write the tables and plots.

OUT/
  .lock                    flock'ed by the experiment running on OUT (holds its PID)
  experiment.json          the header: file, resolved cells, seeds, version, sessions
  runs/<cell>/<seed>/      each run's own outputs (report.json, run.mcap, logs, ...)
                           + outcome.json (status, error, wall time); error.txt if it failed
  runs/.moving/            runs --resume is moving to the cell that now has their scenario
  results.csv, summary.json, summary.md, plots/*.png
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import secrets
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from emulator import __version__
from emulator.errors import ConfigError
from emulator.experiment import executors, spec, tables
from emulator.experiment.executors import RunOutcome, RunTask


@dataclass(frozen=True)
class Options:
    file: Path
    out: Path | None = None
    jobs: int | None = None
    resume: bool = False
    clock: str | None = None
    seeds: str | None = None
    executor: str = "local"
    scheduler: str | None = None
    engine: str = "processes"
    run_figures: bool = True  # each run draws its order.png and trajectories.png
    show: str = "auto"  # auto | bar | lines | quiet


LOCK_FILE = ".lock"
PLAN_QUIET_S = 1.0  # planning shorter than this shows nothing
STATUS_EVERY_S = 5.0  # without a terminal: a planning line this often


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def code_version() -> dict[str, Any] | None:
    """The git commit of the code that runs the experiment (this package's own checkout),
    and whether tracked files differ from it; None when it is not a git checkout (an
    installed package) or git is missing. A review: experiment.json said only the version,
    so rows that no longer reproduced to the digit could not be traced to their code."""
    pkg = Path(__file__).resolve().parents[2]  # the folder that holds emulator/

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(pkg), *args], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != pkg:
            return None  # some other repository around an installed package
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


@contextmanager
def lock_out(out: Path) -> Iterator[None]:
    """Hold OUT for one experiment: an exclusive flock on ``OUT/.lock``, taken without
    waiting before anything in OUT is read or written, held until the experiment ends.
    Another experiment on OUT (with --resume or not) is refused at once, naming the PID
    written in the file. The kernel drops the lock when its process ends however it ends
    (SIGKILL, a crash), so it is never stale; the file stays (unlinking it would let two
    experiments lock two different files)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited by runs
    except OSError as e:
        raise ConfigError(f"--out {out}: cannot open {out / LOCK_FILE}: {e.strerror}") from e
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
        os.close(fd)
        if not isinstance(e, BlockingIOError):
            raise ConfigError(f"--out {out}: cannot lock {out / LOCK_FILE}: {e.strerror}") from e
        pid = f" (PID {holder})" if holder.isdigit() else ""
        raise ConfigError(f"--out {out}: another experiment is running on it{pid}; wait for "
                          "it to end, or choose another --out") from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def run_dir(out: Path, cell: str, seed: int) -> Path:
    return out / "runs" / cell / str(seed)


def _same_scenario(run: Path, scenario: dict[str, Any]) -> bool:
    try:
        return json.loads((run / "scenario.json").read_text()) == json.loads(json.dumps(scenario))
    except (OSError, json.JSONDecodeError):
        return False


def _outcome(run: Path) -> dict[str, Any] | None:
    try:
        o = json.loads((run / "outcome.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return o if isinstance(o, dict) else None


def finished(run: Path, scenario: dict[str, Any]) -> bool:
    """The one rule of a run that is done, which ``--resume`` skips and the tables count
    as ``ok``: its outcome.json says ok, its report.json says completed (not interrupted)
    and its scenario.json is the cell's for that seed. Anything else is re-run by
    ``--resume``. (A review: the skip read report.json alone and the tables outcome.json,
    so a run that completed as the experiment died, before its outcome.json, was skipped
    by every --resume and stayed `pending`, exit status 0; and a run stopped by
    run_timeout_s after its report was written stayed `failed`.)"""
    o = _outcome(run)
    return (o is not None and o.get("status") == "ok" and executors.is_complete(run)
            and _same_scenario(run, scenario))


class ProgressView:
    """One rich bar (runs done / total, failures, ETA) on a terminal, else a line per run."""

    def __init__(self, show: str, total: int, label: str) -> None:
        if show == "auto":
            show = "bar" if sys.stderr.isatty() else "lines"
        self.show, self.total, self.label = show, total, label
        self.done = self.failed = self.instant = 0
        self._bar: Any = None
        self._task: Any = None
        self._t0 = time.monotonic()

    def start(self) -> None:
        if self.show != "bar":
            if self.show == "lines":
                print(f"swarmemu experiment: {self.label}: {self.total} "
                      f"run{'s' if self.total != 1 else ''} to do", flush=True)
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            ProgressColumn,
            TextColumn,
            TimeElapsedColumn,
        )
        from rich.text import Text

        class Eta(ProgressColumn):
            """Counts down to the finish that the mean time per finished run predicts (runs
            take tens of seconds each: too few for rich's own rate estimate)."""

            def render(self, task: Any) -> Text:
                finish = task.fields.get("finish_at")
                if finish is None:
                    return Text("ETA -:--:--", style="cyan")
                left = max(0, int(finish - time.monotonic()))
                return Text(f"ETA {left // 3600}:{left // 60 % 60:02d}:{left % 60:02d}", style="cyan")

        self._bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                             MofNCompleteColumn(), TextColumn("runs"),
                             TextColumn("[red]{task.fields[failed]} failed"), Eta(),
                             TextColumn("elapsed"), TimeElapsedColumn(), console=Console(stderr=True))
        self._bar.start()
        self._task = self._bar.add_task(self.label, total=self.total, failed=0, finish_at=None)

    def update(self, o: RunOutcome, instant: bool = False) -> None:
        """One run's end; ``instant``: one that took no time (refused at its start), left
        out of the time per run the ETA is from."""
        if o.status == "interrupted":
            return
        self.done += 1
        self.instant += instant
        self.failed += o.status == "failed"
        el = time.monotonic() - self._t0
        timed = self.done - self.instant
        left = el / timed * (self.total - self.done) if timed else None
        if self._bar is not None:
            self._bar.update(self._task, advance=1, failed=self.failed,
                             finish_at=None if left is None else time.monotonic() + left)
            if o.status == "failed":
                self._bar.console.print(f"  failed: {o.cell} seed {o.seed}: {o.error}")
        elif self.show == "lines":
            eta = "-" if left is None else f"{left:.0f} s"
            print(f"swarmemu experiment: {self.done}/{self.total} runs, {self.failed} failed, "
                  f"ETA {eta}; {o.cell} seed {o.seed}: {o.status}"
                  + (f" ({o.error})" if o.error else ""), flush=True)

    def stop(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


class PlanningStopped(Exception):
    """A stop (SIGINT, SIGTERM) came while the experiment was planning: nothing ran."""


class PlanView:
    """The planning before the first run starts (each cell resolved, then each run's
    scenario: about 1 ms a run), shown once it has lasted PLAN_QUIET_S: a transient bar on
    a terminal, else a line every STATUS_EVERY_S; nothing when quiet. Every step checks the
    stop, so a SIGINT or SIGTERM ends a long planning at once."""

    def __init__(self, show: str, stop: threading.Event) -> None:
        if show == "auto":
            show = "bar" if sys.stderr.isatty() else "lines"
        self.show, self.stop = show, stop
        self.what, self.done, self.total = "", 0, 0
        self._next = time.monotonic() + PLAN_QUIET_S
        self._bar: Any = None
        self._task: Any = None

    def step(self, what: str, done: int, total: int) -> None:
        self.what, self.done, self.total = what, done, total
        if self.stop.is_set():
            raise PlanningStopped()
        now = time.monotonic()
        if self.show == "quiet" or now < self._next:
            return
        if self.show == "lines":
            self._next = now + STATUS_EVERY_S
            print(f"swarmemu experiment: planning: {done}/{total} {what}", flush=True)
            return
        self._next = now + 0.1
        if self._bar is None:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(TextColumn("[bold]planning"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.description}"), TimeElapsedColumn(),
                                 console=Console(stderr=True), transient=True)
            self._bar.start()
        if self._task is None or self._bar.tasks[-1].description != what:
            self._task = self._bar.add_task(what, total=total)
        self._bar.update(self._task, completed=done, total=total)

    def stop_showing(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def stopped(self, name: str) -> int:
        """The line of an experiment stopped while planning; 130."""
        self.stop_showing()
        if self.show != "quiet":
            print(f"swarmemu experiment: {name}: stopped while planning ({self.done}/{self.total} "
                  f"{self.what}); nothing was run", flush=True)
        return 130


def run(opts: Options, stop: threading.Event | None = None) -> int:
    """Run the experiment; 0 when every run succeeded, 1 when some failed, 130 if stopped."""
    stop = stop or threading.Event()
    executors.check_engine(opts.engine)
    if opts.executor not in executors.EXECUTORS:
        raise ConfigError(f"--executor: unknown executor {opts.executor!r}; accepted: "
                          + ", ".join(executors.EXECUTORS))
    plan = PlanView(opts.show, stop)
    try:
        exp = spec.load(opts.file, clock=opts.clock, seeds=opts.seeds,
                        progress=lambda done, total: plan.step("cells resolved", done, total))
    except PlanningStopped:
        return plan.stopped(opts.file.stem)
    finally:
        plan.stop_showing()
    if opts.engine == "inprocess" and _clocks(exp) != "lockstep":
        raise ConfigError(f"--engine inprocess runs lockstep only, and this experiment's runs "
                          f"use run.clock = {_clocks(exp)}: pass --clock lockstep, or "
                          "--engine processes")
    if opts.engine == "inprocess" and os.environ.get("SWARMEMU_SECURE", "") not in ("", "0"):
        # every run would refuse it: say so once, before any run (a review)
        raise ConfigError("--engine inprocess has no bus to secure, and SWARMEMU_SECURE is set "
                          "(every run would refuse it): unset it, or use --engine processes")
    out = opts.out or Path("runs") / exp.name
    jobs = opts.jobs if opts.jobs is not None else (exp.jobs or spec.default_jobs())
    if not 1 <= jobs <= 1024:
        raise ConfigError(f"--jobs: expected an integer in [1, 1024], got {jobs}")
    executor = executors.make_executor(opts.executor, jobs, opts.scheduler,
                                       jobs_given=opts.jobs is not None or exp.jobs is not None)
    with lock_out(out):  # before OUT is read: the check below is not raced by another
        try:
            return _run_locked(opts, exp, out, jobs, executor, stop, plan)
        except PlanningStopped:
            return plan.stopped(exp.name)
        finally:
            plan.stop_showing()


def _run_locked(opts: Options, exp: spec.Experiment, out: Path, jobs: int,
                executor: executors.Executor, stop: threading.Event, plan: PlanView) -> int:
    header_file = out / "experiment.json"
    previous: dict[str, Any] = {}
    if header_file.exists():
        if not opts.resume:
            raise ConfigError(f"--out {out}: already holds an experiment; pass --resume to go on "
                              "with it, or choose another --out")
        try:
            previous = json.loads(header_file.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as e:
            previous = e  # type: ignore[assignment]
        if not isinstance(previous, dict):  # (a review: a traceback)
            why = (f"{type(previous).__name__}: {str(previous)[:200]}"
                   if isinstance(previous, Exception) else f"a JSON {type(previous).__name__}, "
                   "not an object")
            raise ConfigError(f"--out {out}: its experiment.json is not readable ({why}); "
                              "--resume needs the header a run of the experiment wrote: "
                              "choose another --out")
        if "name" in previous and previous["name"] != exp.name:
            # a review: another experiment's file was taken silently, its header replaced
            # and the old cells' folders left beside the new ones
            raise ConfigError(
                f"--out {out}: holds the experiment {previous.get('name')!r} (file "
                f"{previous.get('file')}), not {exp.name!r} (file {exp.file}); --resume goes "
                "on with the same experiment (its name; its grid may have changed): choose "
                f"another --out, or name = {json.dumps(previous.get('name'))} in the file "
                "if it is that experiment edited")
    token = secrets.token_hex(3)
    tasks: list[RunTask] = []
    refused: list[RunOutcome] = []
    skipped = 0
    # seed-major: an experiment stopped half-way has the first seeds of every cell
    todo: list[tuple[spec.Cell, int, Any, dict[str, Any]]] = []
    kept: set[Path] = set()  # run folders that stay where they are (finished in place)
    for seed in exp.seeds:
        for cell in exp.cells:
            plan.step("runs planned", len(todo) + skipped + len(refused), exp.n_runs)
            rd = run_dir(out, cell.name, seed)
            try:
                scenario = cell.scenario_for(seed)
            except ConfigError as e:
                # a start this seed's draw refuses (a jittered UAV inside an obstacle): that
                # run's failure, the others go on (a review: the whole experiment exited 2
                # before any run, the error naming neither the cell nor the seed)
                refused.append(RunOutcome(cell.name, seed, "failed",
                                          f"cell {cell.name} seed {seed}: refused at its "
                                          f"start: {e}"))
                continue
            d = scenario.to_dict()
            if opts.resume and finished(rd, d):
                skipped += 1
                kept.add(rd)
                continue
            todo.append((cell, seed, scenario, d))
    plan.step("runs planned", len(todo) + skipped + len(refused), exp.n_runs)  # a stop at the very end
    moves: list[tuple[Path, Path]] = []
    if opts.resume and todo:
        # a run finished under another cell's folder with this very scenario (a grid value
        # inserted before it renumbered the cells): moved here, not run again
        donors = _finished_runs(out, kept, lambda: plan.step("runs planned", exp.n_runs, exp.n_runs))
        left = []
        for cell, seed, scenario, d in todo:
            src = donors.pop(_scenario_key(d), None)
            if src is not None and _same_scenario(src, d):
                moves.append((src, run_dir(out, cell.name, seed)))
            else:
                left.append((cell, seed, scenario, d))
        todo = left
    for cell, seed, scenario, d in todo:
        tasks.append(RunTask(cell.name, seed, f"x{token}-c{cell.index}-s{seed}", d,
                             exp.timeout_for(scenario), opts.engine, opts.run_figures))
    plan.stop_showing()
    _move_runs(out, moves)
    for o in refused:  # no launcher: the folder holds its outcome and error only
        rd = run_dir(out, o.cell, o.seed)
        if rd.exists():
            shutil.rmtree(rd)
        _record(rd, o)
    sessions = list(previous.get("sessions", []))
    session: dict[str, Any] = {"started": _now(), "finished": None, "to_run": len(tasks),
                               "resumed": skipped + len(moves), "moved": len(moves),
                               "refused": len(refused), "executor": opts.executor, "jobs": jobs,
                               "scheduler": opts.scheduler, "engine": opts.engine,
                               "run_figures": opts.run_figures, "argv": sys.argv[1:],
                               "code": code_version()}
    sessions.append(session)
    # `code`: this session's (each session's runs ran its own, in sessions[])
    header = {"swarmemu_version": __version__, "code": session["code"], **exp.header(),
              "clock": _clocks(exp),
              "seeds_text": _seeds_text(exp.seeds), "n_cells": len(exp.cells),
              "n_runs": exp.n_runs, "started": previous.get("started", session["started"]),
              "finished": None, "interrupted": None, "sessions": sessions}
    _write_json(header_file, header)

    label = f"{exp.name}" + (f" ({skipped + len(moves)} resumed"
                             + (f", {len(moves)} moved from another cell's folder" if moves else "")
                             + ")" if skipped or moves else "")
    progress = ProgressView(opts.show, len(tasks) + len(refused), label)
    outcomes: dict[tuple[str, int], RunOutcome] = {}
    progress.start()
    try:
        for o in refused:  # each shown as the failure it is
            progress.update(o, instant=True)
        for o in executor.run(tasks, lambda t: run_dir(out, t.cell, t.seed), stop):
            outcomes[(o.cell, o.seed)] = o
            _record(run_dir(out, o.cell, o.seed), o)
            progress.update(o)
    finally:
        progress.stop()
    interrupted = stop.is_set() or any(o.status == "interrupted" for o in outcomes.values())
    rows = collect_rows(exp, out)
    write_outputs(exp, out, rows, header)
    session["finished"] = _now()
    header.update(finished=session["finished"], interrupted=interrupted,
                  status={s: sum(r.status == s for r in rows) for s in tables.STATUSES})
    _write_json(header_file, header)
    n_failed = sum(r.status == "failed" for r in rows)
    n_not_run = sum(r.status in ("interrupted", "pending") for r in rows)
    # the final line, with --quiet too (its help: "no progress bar, only the final line")
    print(f"swarmemu experiment: {exp.name}: {sum(r.status == 'ok' for r in rows)}/{len(rows)} "
          f"runs ok, {n_failed} failed" + (f", {n_not_run} not run" if n_not_run else "")
          + _fidelity_note(rows)
          + (", interrupted (go on with --resume)" if interrupted else "")
          + f"; {out / 'summary.md'}", flush=True)
    if interrupted:
        return 130
    # a finished experiment with runs not in its tables did not succeed (a review: exit 0)
    return 1 if n_failed or n_not_run else 0


def _fidelity_note(rows: list[tables.Row]) -> str:
    """``, fidelity not ok in 2 of 4 ok runs (2 degraded)`` when a run that completed was
    not at full fidelity: it ran and is in the tables, but its report says where the
    emulation fell short of its promise (a review: 2 of 4 reports said `degraded`, and
    every output said 4/4 ok)."""
    ok = [r for r in rows if r.status == "ok"]
    counts = tables.fidelity_counts(ok)
    bad = [f"{n} {v}" for v, n in counts.items() if v != "ok" and n]
    if not bad:
        return ""
    return f", fidelity not ok in {len(ok) - counts['ok']} of {len(ok)} ok runs (" + ", ".join(bad) + ")"


def _scenario_key(scenario: Any) -> str:
    """One resolved scenario (a run's scenario.json, or a cell's for a seed) as a key:
    equal scenarios, equal keys."""
    text = json.dumps(json.loads(json.dumps(scenario)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha1(text.encode()).hexdigest()


def _finished_runs(out: Path, kept: set[Path], step: Any) -> dict[str, Path]:
    """Every finished run folder in OUT/runs (outcome ok, report complete) that no cell
    keeps where it is, by the key of its scenario.json: the runs ``--resume`` may move to
    the cell that now has their scenario. ``runs/.moving/`` is searched too (a move an
    experiment died in)."""
    found: dict[str, Path] = {}
    root = out / "runs"
    for rd in sorted(p for p in root.glob("*/*") if p.is_dir()):
        step()
        if rd in kept:
            continue
        o = _outcome(rd)
        if o is None or o.get("status") != "ok" or not executors.is_complete(rd):
            continue
        try:
            found.setdefault(_scenario_key(json.loads((rd / "scenario.json").read_text())), rd)
        except (OSError, json.JSONDecodeError):
            continue
    return found


MOVING = ".moving"  # OUT/runs/.moving/: runs on their way to their new cell's folder


def _move_runs(out: Path, moves: list[tuple[Path, Path]]) -> None:
    """Each (from, to) run folder moved (renamed, same file system): first all out of the
    way into ``runs/.moving/``, then each to its folder, so a run may go where another
    left. Its report.json's ``out_dir`` names its new folder, its outcome.json says where
    it was (``moved_from``); an old cell's folder left empty is removed."""
    if not moves:
        return
    staging = out / "runs" / MOVING
    staging.mkdir(parents=True, exist_ok=True)
    parked = []
    for i, (src, dst) in enumerate(moves):
        tmp = staging / f"{i}-{os.getpid()}"
        src.rename(tmp)
        parked.append((tmp, src, dst))
    for tmp, src, dst in parked:
        if dst.exists():  # not a finished run of its cell (kept), nor another's (moved
            shutil.rmtree(dst)  # out above): what the cell's re-run would replace
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp.rename(dst)
        report = dst / "report.json"
        if report.exists():
            report.write_bytes(executors._moved_report(report.read_bytes(), dst))
        o = _outcome(dst) or {}
        if src.parent.name != MOVING or "moved_from" not in o:  # (not a move resumed)
            o["moved_from"] = str(src.relative_to(out))
        _write_json(dst / "outcome.json", o)
    for _tmp, src, _dst in parked:
        for folder in (src.parent, staging):
            try:
                folder.rmdir()  # only when empty
            except OSError:
                pass


def _clocks(exp: spec.Experiment) -> str:
    return ",".join(sorted({c.scenario.run.clock for c in exp.cells}))


def _seeds_text(seeds: tuple[int, ...]) -> str:
    if len(seeds) == 1:
        return f"{seeds[0]} (1)"
    if list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]} ({len(seeds)})"
    return ", ".join(map(str, seeds)) + f" ({len(seeds)})"


def _write_json(path: Path, obj: Any) -> None:
    _write_text(path, json.dumps(obj, indent=1, default=str) + "\n")


def _write_text(path: Path, text: str) -> None:
    """Whole or not at all: a kill while the tables are written leaves the last ones (a
    review: results.csv and summary.md were written in place, and a kill there left them
    cut until the next --resume)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _record(rd: Path, o: RunOutcome) -> None:
    rd.mkdir(parents=True, exist_ok=True)
    _write_json(rd / "outcome.json", {"status": o.status, "error": o.error, "wall_s": o.wall_s,
                                      **({"worker": o.worker} if o.worker else {})})
    if o.status == "failed":
        (rd / "error.txt").write_text(o.error + "\n")


def collect_rows(exp: spec.Experiment, out: Path) -> list[tables.Row]:
    """Every planned run, in cell then seed order, read back from OUT (so a resumed
    experiment's table holds the runs of every session)."""
    rows = []
    for cell in exp.cells:
        for seed in exp.seeds:
            rd = run_dir(out, cell.name, seed)
            o = _outcome(rd) or {"status": "pending", "wall_s": None, "error": (
                "no outcome.json: the experiment ended before it recorded this run; "
                "--resume runs it again" if (rd / "report.json").exists() else "")}
            status = o.get("status", "pending")
            metrics: dict[str, Any] = {}
            fidelity: tables.Fidelity | None = None
            try:
                scenario: dict[str, Any] | None = cell.scenario_for(seed).to_dict()
                run_grid = cell.grid_for(seed)
            except ConfigError:  # this seed's start is refused: its outcome says so
                scenario, run_grid = None, cell.grid
            # a run that never got as far as its scenario.json (stopped before it started,
            # or failed at its start: refused) is what its outcome says, not pending
            never_started = (status in ("interrupted", "failed")
                             and not (rd / "scenario.json").exists())
            if (status != "pending" and not never_started
                    and (scenario is None or not _same_scenario(rd, scenario))):
                # a run of an earlier version of the file (not yet re-run): not this cell's
                status, o = "pending", {"status": "pending", "error": "", "wall_s": None}
            # (a run that finished as the stop came is `ok` in its outcome.json: execute();
            # an `interrupted` one is re-run by --resume, so it is not `ok` here either)
            if status == "ok":
                report = executors.read_report(rd)
                if report is None or not executors.is_complete(rd):
                    status, o["error"] = "failed", "report.json missing or incomplete"
                else:
                    metrics = tables.metric_values(report, exp.metrics)
                    fidelity = tables.fidelity_of(report)
            rows.append(tables.Row(cell.name, cell.index, cell.variant, cell.grid, seed, status,
                                   metrics, o.get("wall_s"), o.get("error") or "",
                                   None if run_grid is cell.grid else run_grid, fidelity,
                                   cell.scenario.swarm.n))
    return rows


def write_outputs(exp: spec.Experiment, out: Path, rows: list[tables.Row],
                  header: dict[str, Any]) -> None:
    with_variant = bool(exp.variants)
    _write_text(out / "results.csv",
                tables.results_csv(rows, exp.grid_keys, exp.metrics, with_variant))
    summary = tables.summarize(rows, exp.metrics, exp.success_mu, exp.bootstrap_seed,
                               exp.bootstrap_resamples)
    _write_json(out / "summary.json", {"experiment": exp.name, "metrics": list(exp.metrics),
                                        "grid_keys": list(exp.grid_keys), "cells": summary})
    from emulator.experiment import plots

    names = plots.write_all(exp, rows, summary, out / "plots")
    _write_text(out / "summary.md", tables.summary_markdown(
        summary, header, exp.metrics, exp.grid_keys, with_variant,
        [f"plots/{n}" for n in names]))
