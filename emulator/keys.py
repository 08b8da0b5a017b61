"""Key expressions: the one module that spells them (docs/architecture.md "Keys").

Everything of a run lives under ``swarm/<run>/``; processes ignore other runs.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from emulator.errors import ConfigError

_RUN_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_\-]{0,63}$")

# key suffix pattern -> message type name; the recorder and report use it to decode.
_AGENT_CHANNELS = ("odom", "uvdar", "ref", "rx")


def check_run_id(run: str, what: str = "run id") -> str:
    """``what``: how the user gave it (``--run-id``, ``--run``), named in the error."""
    if not _RUN_ID.fullmatch(run):
        raise ConfigError(f"{what} {run!r}: expected 1-64 characters of A-Z a-z 0-9 _ -, "
                          "not starting with - (each process takes it as an option's value)")
    return run


def run_id_stem(name: str) -> str:
    """The start of a default run id from ``run.name``: A-Z a-z 0-9 _ - kept, every other
    run of characters a single -, at most 43 characters (run ids are at most 64)."""
    stem = re.sub(r"[^A-Za-z0-9_\-]+", "-", name).strip("-")[:43].strip("-")
    return stem or "run"


@dataclass(frozen=True)
class Keys:
    """All key expressions of one run."""

    run: str

    def __post_init__(self) -> None:
        check_run_id(self.run)

    @property
    def prefix(self) -> str:
        return f"swarm/{self.run}"

    def all(self) -> str:
        return f"{self.prefix}/**"

    def agent(self, agent_id: int | str, channel: str) -> str:
        if channel not in _AGENT_CHANNELS:
            raise ValueError(f"unknown agent channel {channel!r}")
        return f"{self.prefix}/agent/{agent_id}/{channel}"

    def agent_keys(self, agent_id: int | str) -> str:
        """Every key of one agent (its inputs, its ``ref``, its ``hello``): what the agent
        subscribes to for its inputs, so that one thread takes them in arrival order."""
        return f"{self.prefix}/agent/{agent_id}/*"

    def agents(self, channel: str) -> str:
        return self.agent("*", channel)

    def hello(self, agent_id: int | str) -> str:
        """Where the world and netem greet an agent before its token is up (protocol.Hello);
        not a logged channel: ``message_type`` knows nothing of it."""
        return f"{self.prefix}/agent/{agent_id}/hello"

    def is_hello(self, key: str) -> bool:
        rest = key[len(self.prefix) + 1:].split("/") if key.startswith(self.prefix + "/") else []
        return len(rest) == 3 and rest[0] == "agent" and rest[2] == "hello"

    @property
    def truth(self) -> str:
        return f"{self.prefix}/truth"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/clock"

    @property
    def mission(self) -> str:
        return f"{self.prefix}/mission"

    @property
    def join(self) -> str:
        return f"{self.prefix}/join"

    @property
    def events(self) -> str:
        return f"{self.prefix}/event"

    @property
    def summary(self) -> str:
        return f"{self.prefix}/summary"

    @property
    def netem_stats(self) -> str:
        return f"{self.prefix}/netem/stats"

    @property
    def netem_set(self) -> str:
        return f"{self.prefix}/netem/set"

    @property
    def fault_request(self) -> str:
        """`swarmemu fault` -> world: a live fault table (JSON)."""
        return f"{self.prefix}/fault/request"

    def alive(self, role: str, ident: int | str = "") -> str:
        """Liveliness token of a process: ``alive/agent/<id>``, ``alive/world``, ..."""
        return f"{self.prefix}/alive/{role}" + (f"/{ident}" if ident != "" else "")

    def alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    def message_type(self, key: str) -> str | None:
        """Message type carried on ``key`` (None when the key is not of this run or unknown)."""
        if not key.startswith(self.prefix + "/"):
            return None
        rest = key[len(self.prefix) + 1:].split("/")
        if rest[0] == "agent" and len(rest) == 3 and rest[2] in _AGENT_CHANNELS:
            return rest[2]
        return {
            ("truth",): "truth", ("clock",): "clock", ("mission",): "mission",
            ("event",): "event", ("summary",): "summary", ("netem", "stats"): "netem_stats",
            ("netem", "set"): "netem_set", ("fault", "request"): "fault_request",
        }.get(tuple(rest))

    @staticmethod
    def foreign(key: str, msg: Any) -> str | None:
        """Why ``msg`` (a message, or a log record's dict) cannot stand on ``key``: it
        names an agent (its ``id``) other than the one in ``.../agent/<id>/...`` (one
        UAV's credentials speaking for another); None when it can. Every reader of agent
        keys drops such a message."""
        aid = Keys.agent_id(key)
        ident = msg.get("id", aid) if isinstance(msg, dict) else getattr(msg, "id", aid)
        if aid is None or ident == aid:
            return None
        return f"{getattr(msg, 'TYPE', type(msg).__name__)} of agent {ident} published on {key}"

    @staticmethod
    def agent_id(key: str) -> int | None:
        """The agent id in ``.../agent/<id>/...`` or ``.../alive/agent/<id>``."""
        parts = key.split("/")
        # from the right: the run id may itself be "agent" (a review: swarm/agent/agent/1/ref
        # read as no agent at all, and no agent could join)
        for i in range(len(parts) - 2, -1, -1):
            if parts[i] == "agent":
                try:
                    return int(parts[i + 1])
                except ValueError:
                    continue
        return None
