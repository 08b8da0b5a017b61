"""Docs stay true: generated tables are current, README commands exist, --help matches."""

from __future__ import annotations

import math
import re
import shlex
import subprocess
import sys
import tomllib

import pytest
from conftest import ROOT

from emulator import config, docgen
from emulator.cli import build_parser


def test_generated_tables_are_current() -> None:
    for rel, fn in docgen.TARGETS.items():
        text = (ROOT / rel).read_text()
        assert docgen.splice(text, fn()) == text, f"{rel} is stale: run python -m emulator.docgen"


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _schema_defaults() -> dict[str, object]:
    return {path: default for path, _unit, default, _acc, _doc in config.field_docs()}


def _toml_value(text: str) -> object:
    return tomllib.loads(f"v = {text}")["v"]


def _key_tables(text: str, header: str) -> dict[str, dict[str, str]]:
    """{section: {key: default cell}} of the markdown tables whose header row starts with
    ``header``, the section taken from the last ``### [section]`` heading (or none)."""
    tables: dict[str, dict[str, str]] = {}
    section, columns = "", None
    for line in text.splitlines():
        if m := re.match(r"^#+ .*\[(\w+)\]", line):
            section = m.group(1)
        if line.startswith(header):
            columns = [c.strip() for c in line.strip("|").split("|")]
            tables.setdefault(section, {})
        elif columns and line.startswith("| `"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            tables[section][cells[0].strip("`")] = cells[columns.index("default")].strip("`")
        elif not line.startswith("|"):
            columns = None
    return tables


def test_configuration_md_keys_and_defaults_equal_the_schema() -> None:
    defaults = _schema_defaults()
    tables = _key_tables((ROOT / "docs/configuration.md").read_text(), "| key | default |")
    documented = {f"{sec}.{key}": value for sec, rows in tables.items()
                  for key, value in rows.items()}
    assert set(documented) == set(defaults)
    for path, text in documented.items():
        assert _toml_value(text) == defaults[path], path


@pytest.mark.parametrize(("doc", "section", "header"), [
    ("docs/netem.md", "network", "| key | unit | default |"),
    ("docs/uvdar.md", "uvdar", "| key | default |"),
])
def test_hand_written_key_tables_name_real_keys_with_their_defaults(doc: str, section: str,
                                                                    header: str) -> None:
    defaults = _schema_defaults()
    rows = next(iter(_key_tables((ROOT / doc).read_text(), header).values()))
    assert {f"{section}.{k}" for k in rows} == {p for p in defaults if p.startswith(section + ".")}
    for key, text in rows.items():
        want = defaults[f"{section}.{key}"]
        if key == "rad_per_px":  # written in degrees there
            assert text == f"{math.degrees(want):.2f} deg"  # type: ignore[arg-type]
            continue
        try:
            got = _toml_value(text)
        except tomllib.TOMLDecodeError:
            got = text  # a bare word: a string default
        assert got == want, f"{doc}: {key}"


def test_flags_and_keys_in_docs_exist() -> None:
    """Every --flag written after `swarmemu CMD` is an option of CMD, and every
    --set/netem set key in the docs is a real key (the error examples aside)."""
    sub = build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    defaults = _schema_defaults()
    checked = 0
    for doc in DOCS:
        for line in doc.read_text().splitlines():
            for m in re.finditer(r"swarmemu (\w+)([^`|]*)", line):
                cmd, rest = m.group(1), m.group(2)
                if cmd not in sub:
                    continue
                for flag in re.findall(r"(?<![\w-])(--[a-z][a-z-]*)", rest):
                    assert flag in sub[cmd]._option_string_actions, f"{doc.name}: {cmd} {flag}"
                    checked += 1
                if cmd == "netem" and rest.lstrip().startswith("set "):
                    for key in re.findall(r"(?<![\w-])([a-z_]+[a-zA-Z_0-9]*)=", rest):
                        assert f"network.{key}" in defaults, f"{doc.name}: netem set {key}"
            for path in re.findall(r"--set ([a-z_]+\.[A-Za-z_0-9]+)=", line):
                if "error:" in line or path in ("section.key", "flocking.gama"):
                    continue  # a placeholder, or the unknown-key example (tested below)
                assert path in defaults, f"{doc.name}: --set {path}"
                checked += 1
    assert checked > 20


def test_error_transcripts_in_configuration_md_are_what_the_cli_prints() -> None:
    lines = (ROOT / "docs/configuration.md").read_text().splitlines()
    transcripts = [(cmd[2:], out) for cmd, out in zip(lines, lines[1:], strict=False)
                   if cmd.startswith("$ swarmemu ") and ": error: " in out]
    assert len(transcripts) >= 2
    for cmd, out in transcripts:
        proc = subprocess.run([sys.executable, "-m", "emulator.cli", *shlex.split(cmd)[1:]],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, cmd
        assert proc.stderr.strip().startswith(out.removesuffix("...").strip()), cmd


def test_readme_has_exactly_the_two_setup_commands_and_ci_calls_the_test_one() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "./scripts/run-swarm" in readme and "./scripts/test" in readme
    ci = [line for line in (ROOT / ".ci/run").read_text().splitlines()
          if line.strip() and not line.startswith("#") and not line.startswith("set ")
          and not line.startswith("cd ")]
    # the README's test command, exactly, and nothing else (a review: it provisioned the
    # container engine first; the docker test does that itself)
    assert ci == ["exec ./scripts/test"], ci


def test_cli_help_lists_every_command_in_the_readme() -> None:
    out = subprocess.run([sys.executable, "-m", "emulator.cli", "--help"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    commands = re.findall(r"^\s{4}(\w+)\s", out, flags=re.M)
    parser_cmds = set(build_parser()._subparsers._group_actions[0].choices)  # type: ignore[union-attr]
    assert set(commands) == parser_cmds
    readme = (ROOT / "README.md").read_text()
    for cmd in parser_cmds:
        assert f"swarmemu {cmd}" in readme, cmd


def test_pure_cores_import_no_zenoh_or_msgpack() -> None:
    # docs/architecture.md "Import rules": the science runs without the bus or the wire format
    cores = ["agent.flocking", "world.vehicle", "world.uvdar", "world.placement", "netem.links",
             "netem.geometry", "netem.stats", "emulator.metrics"]
    code = ("import importlib, sys\n"
            f"for m in {cores!r}: importlib.import_module(m)\n"
            "print(sorted(m for m in ('zenoh', 'msgpack') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"
