"""Generate the tables of docs/configuration.md and docs/protocol.md from the code,
so the docs cannot drift (tests/test_docs.py checks they are current).

    python -m emulator.docgen        # rewrite the generated parts in place
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from emulator import config
from emulator.keys import Keys
from emulator.protocol import MESSAGE_TYPES

BEGIN = "<!-- BEGIN GENERATED: do not edit, run `python -m emulator.docgen` -->"
END = "<!-- END GENERATED -->"
ROOT = Path(__file__).resolve().parents[1]


def config_tables() -> str:
    lines = []
    current = None
    for path, unit, default, accepted, doc in config.field_docs():
        section = path.split(".")[0]
        if section != current:
            current = section
            lines += ["", f"### [{section}]", "", "| key | default | unit | accepted | meaning |",
                      "|---|---|---|---|---|"]
        shown = repr(default) if isinstance(default, str) else str(default).lower() \
            if isinstance(default, bool) else str(default)
        lines.append(f"| `{path.split('.', 1)[1]}` | `{shown}` | {unit} | {accepted} | {doc} |")
    return "\n".join(lines).strip() + "\n"


def protocol_tables() -> str:
    k = Keys("RUN")
    where = {
        "odom": k.agent("ID", "odom"), "uvdar": k.agent("ID", "uvdar"), "ref": k.agent("ID", "ref"),
        "rx": k.agent("ID", "rx"), "pose": "inside ref/rx payloads",
        "truth": k.truth, "clock": k.clock, "mission": k.mission, "join": k.join + " (query reply)",
        "hello": k.hello("ID") + " (not logged)",
        "event": k.events, "netem_stats": k.netem_stats, "summary": k.summary,
    }
    lines = []
    for name, cls in MESSAGE_TYPES.items():
        doc = (cls.__doc__ or "").strip().splitlines()[0]
        lines += ["", f"### `{name}`", "", f"{doc}", "", f"Key: `{where.get(name, '?')}`", "",
                  "| field | type | range | meaning |", "|---|---|---|---|",
                  "| `v` | int | = 1 | protocol version |"]
        for f in dataclasses.fields(cls):
            m = f.metadata
            rng = "" if m["lo"] is None and m["hi"] is None else f"[{m['lo']}, {m['hi']}]"
            opt = " (optional)" if (f.default is not dataclasses.MISSING
                                    or f.default_factory is not dataclasses.MISSING) else ""
            lines.append(f"| `{f.name}` | {m['kind']}{opt} | {rng} | {m['doc']} |")
    return "\n".join(lines).strip() + "\n"


def log_tables() -> str:
    """docs/logs.md: every record type of the MCAP log, from emulator.logformat."""
    from emulator.logformat import RECORD_TYPES

    lines = []
    for name, rt in RECORD_TYPES.items():
        counts = f"counts as one `{rt.counts_as}` message" if rt.counts_as else \
            "derived by the recorder (not a wire message)"
        lines += ["", f"### `{name}` (schema `swarmemu.{name}`)", "", f"{rt.doc}; {counts}.", "",
                  "| field | type | meaning |", "|---|---|---|"]
        required = set(rt.schema.get("required", ()))
        for field_name, prop in rt.schema["properties"].items():
            kind = prop.get("type", "")
            if kind == "array":
                kind = f"array of {prop.get('items', {}).get('type', '?')}"
            opt = "" if field_name in required else " (optional)"
            doc = prop.get("description", "protocol version" if field_name == "v" else "")
            lines.append(f"| `{field_name}` | {kind}{opt} | {doc} |")
    return "\n".join(lines).strip() + "\n"


def fault_tables() -> str:
    from emulator.faults import COMMON_KEYS, FAULT_KINDS, kind_fields

    lines = ["| kind | owner | key | unit | default; accepted | meaning |",
             "|---|---|---|---|---|---|"]
    for kind, cls in FAULT_KINDS.items():
        dur = {True: "duration_s > 0", False: "duration_s = 0", None: "duration_s >= 0"}[
            cls.NEEDS_DURATION]
        lines.append(f"| `{kind}` | {cls.OWNER} | | | {dur}"
                     f"{'' if cls.TARGETED else '; no target'} | {cls.SUMMARY} |")
        for f in kind_fields(cls):
            default = f.default
            shown = (list(default) if isinstance(default, tuple) else default)
            shown = str(shown).lower() if isinstance(shown, bool) else repr(shown)
            m = f.metadata
            acc = ("one of " + ", ".join(repr(c) for c in m["choices"]) if m.get("choices")
                   else f"[x, y], each in [{m['lo']}, {m['hi']}]"
                   if m.get("lo") is not None and m.get("shape") == "xy"
                   else f"[{m['lo']}, {m['hi']}]" if m.get("lo") is not None else
                   {"xy": "[x, y]", "names": "list of camera names",
                    "groups": "list of lists of agent ids"}.get(m.get("shape", ""), "")
                   or ("true or false" if isinstance(default, bool) else ""))
            lines.append(f"| | | `{f.name}` | {m.get('unit', '')} | `{shown}`; {acc} | "
                         f"{m['doc']} |")
    lines += ["", "Every kind also takes " + ", ".join(f"`{k}`" for k in COMMON_KEYS) + "."]
    return "\n".join(lines) + "\n"


def splice(text: str, generated: str) -> str:
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{generated}{END}{tail}"


TARGETS = {"docs/configuration.md": config_tables, "docs/protocol.md": protocol_tables,
           "docs/logs.md": log_tables, "docs/faults.md": fault_tables}


def main() -> int:
    for rel, fn in TARGETS.items():
        path = ROOT / rel
        path.write_text(splice(path.read_text(), fn()))
        print(f"updated {rel}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
