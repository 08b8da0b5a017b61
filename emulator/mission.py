"""The mission timeline (thesis section 5.3.2): take off, hover, swarm, stop, land. Pure."""

from __future__ import annotations

from emulator.config import RunConfig

#: mission command -> the phase it starts (the world stamps it into ``truth.phase``; the
#: agent's state machine takes the same names)
PHASE_OF = {"none": "idle", "takeoff": "hover", "start": "swarming", "stop": "stopped",
            "land": "landing"}

#: the phase the flocking law runs in and the order series is sampled in
SWARMING_PHASE = PHASE_OF["start"]


def plan(run: RunConfig) -> list[tuple[float, str]]:
    """(sim time s, command) in order. Swarming lasts ``duration_s`` after ``hover_s``;
    ``stop`` takes effect on the last frame. No run sends ``land``: the run ends with its
    stop frame (the agent stack takes it, for a mission that lands)."""
    end = run.hover_s + run.duration_s
    return [(0.0, "takeoff"), (run.hover_s, "start"), (end, "stop")]


def command_at(timeline: list[tuple[float, str]], t: float, eps: float = 1e-9) -> str:
    """The latest command in effect at sim time ``t``."""
    cmd = "none"
    for at, c in timeline:
        if at <= t + eps:
            cmd = c
    return cmd
