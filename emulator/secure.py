"""`swarmemu run --secure`: per-process Zenoh credentials (usrpwd) and a router ACL.

Each role gets its own user name and a random password; the router's ACL (default deny)
lets each role do exactly what its process does and nothing else:

- ``agentK`` puts only its ``ref`` (under ``swarm/<run>/agent/K/``), subscribes only to its
  own inputs (``odom``, ``rx``, ``uvdar``, ``hello``) and the run's ``summary``, holds only the
  liveliness token ``alive/agent/K`` and may ask the world's ``join`` queryable;
- ``world``, ``netem`` and ``recorder`` get their roles (docs/protocol.md "Key expressions");
- ``dashboard`` and ``launcher`` (the supervising `swarmemu run`) only subscribe; the
  launcher may also put ``netem/set`` (`swarmemu netem set` with its credentials);
- ``joiner`` may only ask ``join`` (compose: an agent replica before it has an id).

The tables below are the one place that says who may do what (pure: no I/O); ``write``
puts the files under ``OUT/secrets/`` (folder 0700, files 0600): ``router.json5`` (ACL +
the credentials dictionary), ``credentials.txt`` (the dictionary) and one client config
``<role>.json5`` per process, loadable with ``zenoh.Config.from_file``. Nothing secret is
printed or logged: processes get the *path* of their file (``--zenoh-config``).

What this does not stop: an agent lying on the *emulated radio*. Its ``ref`` carries its
radio transmissions, which netem relays to its neighbours; a payload claiming to be
another UAV's pose passes the middleware ACL (that is the ``spoof`` fault's business).
"""

from __future__ import annotations

import json
import os
import secrets as _secrets
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from emulator.keys import Keys

#: Zenoh ACL message kinds, grouped by what a process does with a key expression
_PUB = "pub"        # it puts there
_SUB = "sub"        # it subscribes there
_TOKEN = "token"    # it holds a liveliness token there
_WATCH = "watch"    # it watches liveliness tokens there
_QUERY = "query"    # it queries there
_SERVE = "serve"    # it answers queries there (a queryable)

#: (flow, Zenoh messages) that each kind of use allows on its key expressions
_ALLOWS: dict[str, list[tuple[str, list[str]]]] = {
    _PUB: [("ingress", ["put"])],
    _SUB: [("ingress", ["declare_subscriber"]), ("egress", ["put"])],
    _TOKEN: [("ingress", ["liveliness_token"])],
    _WATCH: [("ingress", ["declare_liveliness_subscriber", "liveliness_query"]),
             ("egress", ["liveliness_token"])],
    _QUERY: [("ingress", ["query"]), ("egress", ["reply"])],
    _SERVE: [("ingress", ["declare_queryable", "reply"]), ("egress", ["query"])],
}
#: declarations the router may tell every role about within the run: a publisher needs to
#: learn of matching subscribers (write-side filtering) and a querier of the queryable;
#: they carry key expressions only, no data
_DECLARATIONS = ["declare_subscriber", "declare_queryable"]


def agent_role(k: int) -> str:
    return f"agent{k}"


def role_uses(keys: Keys, n_agents: int) -> dict[str, dict[str, list[str]]]:
    """Role -> kind of use -> key expressions: the whole access policy of one run."""
    p = keys.prefix
    uses: dict[str, dict[str, list[str]]] = {}
    for k in range(n_agents):
        uses[agent_role(k)] = {
            _PUB: [keys.agent(k, "ref")],
            # its inputs (odom, rx, uvdar) through one subscriber on its own keys
            _SUB: [keys.agent_keys(k), keys.summary, keys.events, keys.hello(k)],
            _TOKEN: [keys.alive("agent", k)],
            # the world's token (it left without its summary: bus.watch_world_left) and
            # the recorder's (its session stays open until the log is whole): a review
            # found both invisible here, so a secure run's agents closed at once
            _WATCH: [keys.alive("world"), keys.alive("recorder")],
            _QUERY: [keys.join],
        }
    # compose --secure: an agent replica has no id before it joins; it asks the world with
    # this join-only identity, then reconnects with agent K's own credentials
    uses["joiner"] = {_QUERY: [keys.join]}
    uses["world"] = {
        _PUB: [keys.agents("odom"), keys.agents("uvdar"), keys.truth, keys.clock, keys.events,
               keys.mission, keys.summary, keys.hello("*")],
        # rx: the stall-proof barrier (an agent's inputs are out); fault/request: live faults
        _SUB: [keys.agents("ref"), keys.agents("rx"), keys.fault_request],
        _TOKEN: [keys.alive("world")],
        _WATCH: [f"{p}/alive/**"],
        # events: the standing ones (each active fault's start, each lost agent), for a
        # view attached mid-run
        _SERVE: [keys.join, keys.events],
    }
    uses["netem"] = {
        _PUB: [keys.agents("rx"), keys.netem_stats, keys.events, keys.hello("*")],
        # odom: the stall-proof barrier; events: the world's fault events (radio, spoof, ...)
        _SUB: [keys.agents("ref"), keys.agents("odom"), keys.truth, keys.summary,
               keys.netem_set, keys.events],
        _TOKEN: [keys.alive("netem")],
        # the agents' radios; the world's and the recorder's tokens (as the agents')
        _WATCH: [keys.alive_agents(), keys.alive("world"), keys.alive("recorder")],
    }
    uses["recorder"] = {
        _SUB: [keys.all()],
        _TOKEN: [keys.alive("recorder")],
        _WATCH: [f"{p}/alive/**"],
    }
    uses["dashboard"] = {_SUB: [keys.all()], _WATCH: [f"{p}/alive/**"],
                         _QUERY: [keys.events]}
    uses["launcher"] = {_SUB: [keys.all()], _WATCH: [f"{p}/alive/**"],
                        _TOKEN: [keys.alive("launcher")],
                        _PUB: [keys.netem_set, keys.fault_request]}
    return uses


def acl(keys: Keys, n_agents: int) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one subject per role."""
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    for role, uses in role_uses(keys, n_agents).items():
        ids = []
        for kind, exprs in uses.items():
            for flow, messages in _ALLOWS[kind]:
                rid = f"{role}-{kind}-{flow}"
                rules.append({"id": rid, "permission": "allow", "flows": [flow],
                              "messages": messages, "key_exprs": exprs})
                ids.append(rid)
        rid = f"{role}-declarations"
        rules.append({"id": rid, "permission": "allow", "flows": ["egress"],
                      "messages": _DECLARATIONS, "key_exprs": [keys.all()]})
        ids.append(rid)
        subjects.append({"id": role, "usernames": [role]})
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


@dataclass(frozen=True)
class Secrets:
    """Where one secure run's files are."""

    folder: Path
    roles: tuple[str, ...]

    @property
    def router(self) -> Path:
        return self.folder / "router.json5"

    def client(self, role: str) -> Path:
        if role not in self.roles:
            raise KeyError(f"no credentials for role {role!r}; roles: {', '.join(self.roles)}")
        return self.folder / f"{role}.json5"


def client_config(endpoint: str, role: str, password: str) -> dict[str, Any]:
    """A role's Zenoh client config (what ``zenoh.Config.from_file`` loads)."""
    return {"mode": "client", "connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"user": role, "password": password}}}}


def router_config(dictionary: Path, keys: Keys, n_agents: int) -> dict[str, Any]:
    return {"transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary)}}},
            "access_control": acl(keys, n_agents)}


def write(folder: Path, run_id: str, n_agents: int, endpoint: str,
          token: Callable[[], str] = lambda: _secrets.token_urlsafe(24)) -> Secrets:
    """Credentials and configs for every role of run ``run_id`` into ``folder`` (0700;
    files 0600, created with that mode so no other user can ever read them)."""
    keys = Keys(run_id)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    roles = tuple(role_uses(keys, n_agents))
    passwords = {role: token() for role in roles}

    def put(path: Path, text: str) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(path, 0o600)

    dictionary = folder / "credentials.txt"
    put(dictionary, "".join(f"{role}:{pw}\n" for role, pw in passwords.items()))
    put(folder / "router.json5",
        json.dumps(router_config(dictionary.resolve(), keys, n_agents), indent=1) + "\n")
    for role, pw in passwords.items():
        put(folder / f"{role}.json5", json.dumps(client_config(endpoint, role, pw), indent=1) + "\n")
    return Secrets(folder, roles)


def clear(folder: Path) -> int:
    """Remove a previous run's secret files from ``folder``; returns how many."""
    removed = 0
    if folder.is_dir():
        for path in folder.iterdir():
            if path.is_file() and (path.suffix == ".json5" or path.name == "credentials.txt"):
                path.unlink()
                removed += 1
    return removed


def set_endpoint(secrets: Secrets, endpoint: str) -> None:
    """Point every client config at ``endpoint`` (known once the router listens).

    Each file is replaced whole (a new 0600 file renamed over it), never rewritten in
    place: a process of the run may be reading it (a fresh-clone run: the world read an
    emptied file, "Empty config file", as the launcher rewrote it with the same endpoint).
    A file that already names ``endpoint`` is left as it is."""
    for role in secrets.roles:
        path = secrets.client(role)
        conf = json.loads(path.read_text())
        if conf["connect"]["endpoints"] == [endpoint]:
            continue
        conf["connect"]["endpoints"] = [endpoint]
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps(conf, indent=1) + "\n")
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise