"""Bad command lines and files are one line each, before anything starts (review C, 25 Dec)."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import pytest
from conftest import ROOT, SCENARIOS, swarmemu_cmd

from emulator.config import load
from emulator.errors import ConfigError


def _cli(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(swarmemu_cmd(*args), cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout_s)


def _one_line(r: subprocess.CompletedProcess[str], starts: str, *has: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith(starts), lines[0]
    for text in has:
        assert text in lines[0], lines[0]


def test_a_run_id_starting_with_a_dash_is_refused_at_once(tmp_path: Path) -> None:
    """C1: `--run-id=-x` passed the check, and every child took `--run -x` for an option:
    the run failed after 5 s with a usage dump."""
    r = _cli("run", str(SCENARIOS / "thesis_exchange.toml"), "--run-id=-x", "--out",
             str(tmp_path / "o"))
    _one_line(r, "swarmemu run: error: --run-id '-x': expected 1-64 characters",
              "not starting with -")
    assert not (tmp_path / "o").exists()


def test_a_json_scenario_that_is_not_an_object_is_one_line(tmp_path: Path) -> None:
    """C2: a scenario.json holding a list or a text was an AttributeError traceback."""
    for text, kind in (("[1, 2]", "list"), ('"x"', "str")):
        path = tmp_path / "s.json"
        path.write_text(text)
        with pytest.raises(ConfigError, match=rf"s.json: expected a JSON object of sections "
                                              rf"\(as scenario.json holds\), got a JSON {kind}"):
            load(path)
    path.write_text("[1]")
    _one_line(_cli("run", str(path), "--out", str(tmp_path / "o")), "swarmemu run: error: ",
              "expected a JSON object of sections")


def test_report_out_that_cannot_be_a_folder_is_said_before_the_log_is_read(
        tmp_path: Path) -> None:
    """C3: `swarmemu report RUN.mcap --out afile` was a FileExistsError traceback after the
    whole log was read; the log need not even exist for the check."""
    afile = tmp_path / "afile"
    afile.write_text("")
    _one_line(_cli("report", str(tmp_path / "missing.mcap"), "--out", str(afile)),
              f"swarmemu report: error: --out {afile}: is a file, expected a folder")
    _one_line(_cli("report", str(tmp_path / "missing.mcap"), "--out", "/proc/no/such"),
              "swarmemu report: error: --out /proc/no/such: cannot write there")


def test_secrets_router_and_agent_options_are_checked_before_anything_is_done(
        tmp_path: Path) -> None:
    """C5: `secrets --out FILE` was a traceback; C7: `secrets --endpoint bogus` wrote ten
    configs pointing at it, `router --until-done 'a*b'` said "listening" first; C6: an
    `agent --id 99` in a swarm of 4 waited for ever ("is the run up?")."""
    afile = tmp_path / "afile"
    afile.write_text("")
    _one_line(_cli("secrets", "--out", str(afile), "--run", "x"),
              f"swarmemu secrets: error: --out {afile}: is a file, expected a folder")
    r = _cli("secrets", "--out", str(tmp_path / "sec"), "--run", "x", "--endpoint", "bogus")
    _one_line(r, "swarmemu secrets: error: --endpoint ")
    assert not (tmp_path / "sec").exists()
    r = _cli("router", "--until-done", "a*b", "--listen", "tcp/127.0.0.1:1")
    _one_line(r, "swarmemu router: error: --until-done 'a*b': expected 1-64 characters")
    assert "listening" not in r.stdout
    for agent in ("99", "-1"):
        r = _cli("agent", "--run", "r", "--id", agent, "--connect", "tcp/127.0.0.1:1")
        _one_line(r, f"swarmemu agent: error: --id {agent}: out of range; accepted [0, 3] "
                     "(swarm.n = 4)")


def test_force_replaces_a_secure_runs_secrets_too(tmp_path: Path) -> None:
    """C8: `--force` into a --secure run's folder left its credentials beside the new run."""
    from emulator.launcher import prepare_out

    (tmp_path / "secrets").mkdir()
    (tmp_path / "secrets" / "credentials.txt").write_text("agent0:pw\n")
    (tmp_path / "report.json").write_text("{}")
    prepare_out(tmp_path, force=True)
    assert list(tmp_path.iterdir()) == []


def test_a_value_that_would_do_nothing_is_shown_as_written() -> None:
    """C13: `network.partitions: ((0, 1), (2, 3)) would do nothing ...; accepted: the
    default ()`, Python's tuples, not what the file says."""
    with pytest.raises(ConfigError) as e:
        load(SCENARIOS / "thesis_uvdar.toml", ["network.partitions=[[0, 1], [2, 3]]"])
    assert str(e.value).startswith("network.partitions: [[0, 1], [2, 3]] would do nothing")
    assert "accepted: the default [], or" in str(e.value)


def test_a_polygon_of_too_many_points_is_refused_not_checked_for_seconds() -> None:
    """C14: a polygon's simplicity check tests every pair of edges, in every process: 5 000
    points took 8.6 s of CPU to load. At most 500."""
    from emulator.scene import POLYGON_POINTS_MAX, Obstacle

    def ring(n: int) -> list[list[float]]:
        return [[10 * math.cos(2 * math.pi * i / n), 10 * math.sin(2 * math.pi * i / n)]
                for i in range(n)]

    assert len(Obstacle.parse({"polygon": ring(POLYGON_POINTS_MAX)}).points) == 500
    with pytest.raises(ConfigError, match=r"world.obstacles\[0\].polygon: 501 points; "
                                          r"accepted: 3 to 500"):
        Obstacle.parse({"polygon": ring(501)})
    from emulator.config import from_dict
    with pytest.raises(ConfigError, match=r"world.obstacles\[1\].polygon: 5000 points"):
        from_dict({"world": {"obstacles": [{"circle": [50.0, 0.0, 1.0]},
                                           {"polygon": ring(5000)}]}})


@pytest.mark.parametrize("seed", ["1", "2", "3"])
def test_a_window_too_short_for_a_pose_is_unknown_whatever_the_seed(
        tmp_path: Path, seed: str) -> None:
    """C11: a 0.1 s swarming window read `degraded` for some seeds, with the old-log reason
    "the refs in this log do not list their receptions" (a format-4 log always does); it is
    `unknown`, for the window's length alone."""
    r = _cli("run", str(SCENARIOS / "thesis_exchange.toml"), "--engine", "inprocess", "--json",
             "--seed", seed, "--set", "run.duration_s=0.1", "--set", "run.hover_s=0",
             "--out", str(tmp_path / "o"), "--no-figures")
    assert r.returncode == 0, r.stderr[-2000:]
    fid = json.loads(r.stdout)["fidelity"]
    assert fid["verdict"] == "unknown", fid
    assert not any("do not list their receptions" in x for x in fid["reasons"]), fid
