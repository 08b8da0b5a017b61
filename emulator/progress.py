"""What `swarmemu run` shows while it runs: a rich progress bar of sim time on a terminal,
a one-line status every few seconds otherwise (logs, CI), nothing when quiet."""

from __future__ import annotations

import os
import sys
import time

from rich.console import Console
from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as RichProgress

from emulator.config import Scenario
from emulator.protocol import Clock

STATUS_EVERY_S = 5.0


class Progress:
    def __init__(self, scenario: Scenario, run_id: str, show: str = "auto",
                 endpoint: str = "") -> None:
        self.sc = scenario
        self.run_id = run_id
        self.endpoint = endpoint
        self.attach_config = ""  # a secure run: the dashboard's credentials file
        self.attach_scenario = ""  # the run's scenario.json: links, obstacles, order heading
        #: where the status goes: stdout, or stderr with ``show = "stderr"`` (`--json`:
        #: stdout is the report's alone; a review found the status lines before it)
        self.stream = sys.stdout
        if show == "stderr":
            show, self.stream = "lines", sys.stderr
        if show == "auto":
            show = "bar" if sys.stdout.isatty() else "lines"
        self.show = show
        self.console = Console(stderr=self.stream is sys.stderr)
        self.total = scenario.run.hover_s + scenario.run.duration_s
        self._bar: RichProgress | None = None
        self._task = None
        self._last_line = 0.0

    def _attach_hint(self) -> str:
        if not self.endpoint:
            return (f"swarmemu: run {self.run_id} in one process (--engine inprocess: no "
                    "router, nothing to attach to)")
        config = f" --zenoh-config {self.attach_config}" if self.attach_config else ""
        scenario = f" --scenario {self.attach_scenario}" if self.attach_scenario else ""
        return (f"swarmemu: run {self.run_id} on router {self.endpoint}; attach with "
                f"`swarmemu dashboard --connect {self.endpoint} --run {self.run_id}{scenario}"
                f"{config}`")

    def start(self) -> None:
        if self.show in ("bar", "lines"):
            self._say(self._attach_hint())
        if self.show == "bar":
            self._bar = RichProgress(
                TextColumn("[bold]{task.description}"), BarColumn(),
                TextColumn("{task.completed:.1f}/{task.total:.0f} s sim"),
                TextColumn("RTF {task.fields[rtf]:.1f}x"), TextColumn("{task.fields[alive]}"),
                TimeElapsedColumn(), console=self.console, transient=False)
            self._bar.start()
            self._task = self._bar.add_task(f"{self.sc.run.name} ({self.sc.run.clock})",
                                            total=self.total, rtf=0.0, alive="joining")
        elif self.show == "lines":
            self._say(f"swarmemu: {self.sc.swarm.n} UAVs, {self.sc.sensing.mode}, "
                      f"{self.sc.run.clock}, {self.total:.0f} s sim")

    def startup(self, started: int, total: int, joined: int, n: int) -> None:
        """Start-up progress (before frame 0): processes started, agents joined."""
        if self.show in ("bar", "lines"):
            self._say(f"swarmemu: starting: {started}/{total} processes started, {joined}/{n} "
                      "agents joined")

    def update(self, clock: Clock | None, events: list[str]) -> None:
        for e in events:
            if "lost" in e or "collision" in e or "rejected" in e:
                self._print(f"  event {e}")
        if clock is None:
            return
        alive = f"{clock.alive}/{clock.expected} alive"
        if self._bar is not None and self._task is not None:
            self._bar.update(self._task, completed=clock.t, rtf=clock.rtf, alive=alive)
        elif self.show == "lines":
            now = time.monotonic()
            if now - self._last_line >= STATUS_EVERY_S:
                self._last_line = now
                self._say(f"swarmemu: t={clock.t:7.1f}/{self.total:.0f} s  RTF {clock.rtf:5.1f}x  "
                          f"{alive}")

    def _print(self, text: str) -> None:
        if self._bar is not None:
            self._bar.console.print(text)
        elif self.show == "lines":
            self._say(text)

    def _say(self, text: str) -> None:
        """One status line on stdout (stderr under `--json`); a reader that went away
        (``| head``, a closed terminal) ends the status lines, not the run: its outputs
        are still written."""
        try:
            print(text, file=self.stream, flush=True)
        except (BrokenPipeError, OSError):
            self.show = "quiet"
            if self.stream is sys.stdout:  # stdout under --json is the report's: kept
                quiet_stdout()

    def stop(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


def quiet_stdout() -> None:
    """Point stdout's descriptor at /dev/null: later writes, and the interpreter's own
    flush at exit, go nowhere instead of raising BrokenPipeError."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass
