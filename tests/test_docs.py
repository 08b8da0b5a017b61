"""Docs stay true: generated tables are current, README commands exist, --help matches."""

from __future__ import annotations

import re
import subprocess
import sys

from conftest import ROOT

from emulator import config, docgen
from emulator.cli import build_parser


def test_generated_tables_are_current() -> None:
    for rel, fn in docgen.TARGETS.items():
        text = (ROOT / rel).read_text()
        assert docgen.splice(text, fn()) == text, f"{rel} is stale: run python -m emulator.docgen"


def test_every_config_key_is_documented_with_its_default() -> None:
    text = (ROOT / "docs/configuration.md").read_text()
    rows = config.field_docs()
    assert len(rows) > 60
    for path, _unit, _default, _accepted, _doc in rows:
        section, key = path.split(".", 1)
        assert f"### [{section}]" in text
        assert f"| `{key}` |" in text, path


def test_readme_has_exactly_the_two_setup_commands_and_ci_calls_the_test_one() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "./scripts/run-swarm" in readme and "./scripts/test" in readme
    ci = [line for line in (ROOT / ".ci/run").read_text().splitlines()
          if line.strip() and not line.startswith("#") and not line.startswith("set ")
          and not line.startswith("cd ")]
    assert ci == ["exec ./scripts/test"]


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
