"""`swarmemu experiment` without swarms: the file, the grid, the statistics, the tables."""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
import time
from math import comb
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from emulator import config
from emulator.errors import ConfigError
from emulator.experiment import executors, runner, spec, tables
from emulator.experiment.stats import bootstrap_median_ci, describe, rng_for

SCENARIO = str(ROOT / "scenarios" / "thesis_exchange.toml")


def write(tmp_path: Path, body: str, name: str = "exp.toml") -> Path:
    p = tmp_path / name
    p.write_text(f'[experiment]\nscenario = "{SCENARIO}"\n' + body)
    return p


# --- the file and the grid ------------------------------------------------------------------------
def test_grid_is_the_cartesian_product_in_file_order_with_typed_values(tmp_path: Path) -> None:
    exp = spec.load(write(tmp_path, 'seeds = "1-3,7"\n[experiment.set]\n"swarm.n" = 6\n'
                                    '[grid]\n"network.loss" = [0, 0.3, 0.6]\n'
                                    'flocking.bias_speed = [0.2, 0.3]\n'))
    assert exp.seeds == (1, 2, 3, 7)
    assert exp.grid_keys == ("network.loss", "flocking.bias_speed")  # quoted and dotted keys alike
    assert len(exp.cells) == 6 and exp.n_runs == 24
    assert [dict(c.grid) for c in exp.cells[:3]] == [
        {"network.loss": 0.0, "flocking.bias_speed": 0.2},
        {"network.loss": 0.0, "flocking.bias_speed": 0.3},
        {"network.loss": 0.3, "flocking.bias_speed": 0.2}]
    # the integer 0 of a float key is the float 0.0 the scenario holds
    assert isinstance(dict(exp.cells[0].grid)["network.loss"], float)
    c = exp.cells[5]
    assert c.name == "c05_loss=0.6_bias_speed=0.3"
    assert (c.scenario.swarm.n, c.scenario.network.loss, c.scenario.flocking.bias_speed) == (6, 0.6, 0.3)
    assert c.scenario_for(7).run.seed == 7 and c.scenario.run.seed == 1
    assert spec.load(exp.file, seeds="2-3").seeds == (2, 3)
    with pytest.raises(ConfigError, match="--seeds: 'x' is not a seed"):
        spec.load(exp.file, seeds="x")
    assert len({c.name for c in exp.cells}) == 6


def test_variants_cross_the_grid_and_the_header_resolves_every_cell(tmp_path: Path) -> None:
    exp = spec.load(write(tmp_path, 'seeds = [4, 5]\n[grid]\n"network.loss" = [0.0, 0.5]\n'
                                    '[[variants]]\nname = "clean"\n'
                                    '[[variants]]\nname = "late"\n"network.delay_s" = 1.5\n'),
                    clock="realtime")
    assert [(c.variant, dict(c.grid)["network.loss"]) for c in exp.cells] == [
        ("clean", 0.0), ("clean", 0.5), ("late", 0.0), ("late", 0.5)]
    assert [c.scenario.network.delay_s for c in exp.cells] == [0.0, 0.0, 1.5, 1.5]
    assert all(c.scenario.run.clock == "realtime" for c in exp.cells)
    assert exp.cells[3].name == "c03_late_loss=0.5"
    h = json.loads(json.dumps(exp.header()))
    assert h["seeds"] == [4, 5] and len(h["cells"]) == 4
    assert h["cells"][3]["scenario"]["network"]["delay_s"] == 1.5


@pytest.mark.parametrize("body, message", [
    ('[grid]\n"network.los" = [0.1]\n', '[grid] "network.los": unknown key; accepted keys of [network]'),
    ('[grid]\n"netwrk.loss" = [0.1]\n', 'unknown section \'netwrk\''),
    ('[grid]\n"network.loss" = [0.1, 1.5]\n', '[grid] "network.loss"[1] = 1.5'),
    ('[grid]\n"network.loss" = [0.1, 1.5]\n', "out of range; accepted [0.0, 1.0]"),
    ('[grid]\n"swarm.n" = [4, 8.0]\n', "swarm.n: expected an integer"),
    ('[grid]\n"flocking.bias_speed" = ["0.3"]\n', "flocking.bias_speed: expected a number"),
    ('[grid]\n"network.loss" = 0.3\n', '[grid] "network.loss": expected a non-empty list'),
    ('[grid]\n"run.seed" = [1, 2]\n', "seeds go in [experiment] seeds"),
    ('[experiment.set]\n"swarm.placement" = "circle"\n', '[experiment.set] "swarm.placement"'),
    ('[[variants]]\nname = "a"\n"network.jitter_dist" = "cauchy"\n',
     "[[variants]] 'a' \"network.jitter_dist\""),
    ('[[variants]]\n"network.loss" = 0.1\n', "variants[0].name"),
    ('seeds = "5-1"\n', "experiment.seeds: range '5-1' is empty"),
    ('seeds = [1, 1]\n', "experiment.seeds: seeds repeated: [1]"),
    ('metrics = ["mu"]\n', "experiment.metrics: unknown metric 'mu'; accepted: order_steady_state"),
    ('jobs = 0\n', "experiment.jobs: expected an integer in [1, 1024]"),
    ('jbos = 2\n', "experiment.jbos: unknown key; accepted keys of [experiment]"),
    # a review: two identical cells, twice the runs, without a word
    ('[grid]\n"network.loss" = [0.0, 0.1, 0]\n',
     '[grid] "network.loss"[2] = 0: the same value as [0]; accepted: each value once'),
    ('[grid]\n"network.partitions" = [[[0, 1], [2, 3]], [[0, 1], [2, 3]]]\n',
     '[grid] "network.partitions"[1] = [[0, 1], [2, 3]]: the same value as [0]'),
    # a review: a key given twice was last-wins without a word, and experiment.json's
    # `set` then named a value no run had
    ('[experiment.set]\n"network.loss" = 0.5\nnetwork.loss = 0.3\n',
     '[experiment.set] "network.loss": given twice (as "network.loss" and as network.loss); '
     'accepted: each key once'),
    ('[grid]\nnetwork.loss = [0.1]\n"network.loss" = [0.2]\n',
     '[grid] "network.loss": given twice (as network.loss and as "network.loss")'),
    ('[[variants]]\nname = "a"\n"network.loss" = 0.5\nnetwork.loss = 0.3\n',
     '[[variants]] \'a\' "network.loss": given twice (as "network.loss" and as network.loss)'),
    ('[experiment.set]\n"network.loss" = 0.5\n[grid]\n"network.loss" = [0.1, 0.2]\n',
     '[grid] "network.loss": also an [experiment.set] key (every run would take the grid\'s '
     'value); accepted: a key in one of them'),
    ('[experiment.set]\nnetwork.loss = 0.5\n[[variants]]\nname = "a"\n"network.loss" = 0.3\n',
     '[[variants]] \'a\' "network.loss": also an [experiment.set] key'),
])
def test_bad_experiment_files_name_the_key(tmp_path: Path, body: str, message: str) -> None:
    with pytest.raises(ConfigError) as e:
        spec.load(write(tmp_path, body))
    assert message in str(e.value)


def test_clock_replaces_the_sets_clock_and_conflicts_with_a_variants(tmp_path: Path) -> None:
    exp = spec.load(write(tmp_path, '[experiment.set]\n"run.clock" = "realtime"\n"swarm.n" = 3\n'),
                    clock="lockstep")
    assert exp.fixed == (("swarm.n", 3), ("run.clock", "lockstep"))  # one run.clock, the command's
    assert exp.header()["set"] == {"swarm.n": 3, "run.clock": "lockstep"}
    assert exp.cells[0].scenario.run.clock == "lockstep"
    with pytest.raises(ConfigError, match=r"\[\[variants\]\] 'a' \"run.clock\": conflicts with --clock"):
        spec.load(write(tmp_path, '[[variants]]\nname = "a"\n"run.clock" = "realtime"\n'),
                  clock="lockstep")


def test_a_cell_that_fails_cross_validation_is_named(tmp_path: Path) -> None:
    # each value is valid alone; the combination (agent 3 in a 2-UAV swarm) is not
    body = '[grid]\n"swarm.n" = [4, 2]\n"network.partitions" = [[[0, 1], [2, 3]]]\n'
    with pytest.raises(ConfigError) as e:
        spec.load(write(tmp_path, body))
    assert "cell swarm.n=2" in str(e.value) and "network.partitions[1]" in str(e.value)


def test_scenario_path_is_beside_the_file_then_from_the_current_folder(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "s.toml").write_text('[swarm]\nn = 5\n')
    (tmp_path / "e.toml").write_text('[experiment]\nscenario = "s.toml"\n')
    assert spec.load(tmp_path / "e.toml").cells[0].scenario.swarm.n == 5
    monkeypatch.chdir(ROOT)
    (tmp_path / "f.toml").write_text('[experiment]\nscenario = "scenarios/thesis_exchange.toml"\n')
    assert spec.load(tmp_path / "f.toml").cells[0].scenario.flocking.d_des_m == 6.0
    (tmp_path / "g.toml").write_text('[experiment]\nscenario = "nope.toml"\n')
    with pytest.raises(ConfigError, match="experiment.scenario: 'nope.toml' not found"):
        spec.load(tmp_path / "g.toml")


def test_engines_and_executors_are_registries_with_clear_errors() -> None:
    assert executors.check_engine("processes") == "processes"
    assert executors.check_engine("inprocess") == "inprocess"
    with pytest.raises(ConfigError, match="unknown engine 'threads'; accepted engines: processes, inprocess"):
        executors.check_engine("threads")
    with pytest.raises(ConfigError, match="unknown engine 'gpu'; accepted engines: processes"):
        executors.check_engine("gpu")
    with pytest.raises(ConfigError, match="unknown executor 'slurm'; accepted: local, dask"):
        executors.make_executor("slurm", 2, None, False)
    with pytest.raises(ConfigError, match="--scheduler: required"):
        executors.make_executor("dask", 2, None, False)


# --- statistics -----------------------------------------------------------------------------------
def test_bootstrap_ci_of_the_median_matches_the_exact_bootstrap_distribution() -> None:
    """For odd n the resampled median is the m-th order statistic (m = (n+1)/2) of n draws,
    so P(median* <= x_(j)) = P(Binomial(n, j/n) >= m). n = 7: the 2.5% point falls on x_(2),
    the 97.5% point on x_(6), each far from the next jump."""
    x = [3.0, 1.0, 4.0, 1.5, 9.0, 2.6, 5.0]  # sorted: 1, 1.5, 2.6, 3, 4, 5, 9
    n, m = 7, 4
    cdf = [sum(comb(n, k) * (j / n) ** k * (1 - j / n) ** (n - k) for k in range(m, n + 1))
           for j in range(1, n + 1)]
    assert [round(c, 4) for c in cdf] == [0.0102, 0.1083, 0.3469, 0.6531, 0.8917, 0.9898, 1.0]
    s = sorted(x)
    lo_exact = s[next(j for j, c in enumerate(cdf) if c >= 0.025)]
    hi_exact = s[next(j for j, c in enumerate(cdf) if c >= 0.975)]
    assert (lo_exact, hi_exact) == (1.5, 5.0)
    assert bootstrap_median_ci(x, np.random.default_rng(0)) == (lo_exact, hi_exact)
    d = describe(x, np.random.default_rng(1))
    assert (d.n, d.median, d.q1, d.q3) == (7, 3.0, 2.05, 4.5)  # numpy's linear quartiles
    assert (d.ci_low, d.ci_high) == (1.5, 5.0)
    assert bootstrap_median_ci([2.5], np.random.default_rng(0)) == (2.5, 2.5)
    assert describe([None, float("nan")], np.random.default_rng(0)).median is None


def test_bootstrap_is_seeded_per_cell_and_metric() -> None:
    x = list(np.linspace(0.0, 1.0, 8) ** 2)
    a = bootstrap_median_ci(x, rng_for(0, "c00", "mu"), 500)
    assert a == bootstrap_median_ci(x, rng_for(0, "c00", "mu"), 500)
    others = {bootstrap_median_ci(x, rng_for(s, c, "mu"), 500) for s, c in ((1, "c00"), (0, "c01"))}
    assert others != {a}


def test_a_cells_bootstrap_does_not_depend_on_its_index() -> None:
    """A review: each cell's bootstrap was seeded from its name, which starts with its index,
    so a grid value inserted before a cell changed that cell's CI (stats.rng_for promises
    "independent of which other cells exist"). Seeded from the cell's values now."""
    mus = [0.31, 0.95, 0.42, 0.99, 0.57, 0.88, 0.12, 1.0]

    def rows(name: str, index: int, loss: float) -> list[tables.Row]:
        return [tables.Row(name, index, None, (("network.loss", loss),), s, "ok",
                           {"order_steady_state": mu}, 1.0) for s, mu in enumerate(mus, 1)]

    def ci(rs: list[tables.Row]) -> list[float]:
        return tables.summarize(rs, ["order_steady_state"], 0.9, 0, 2000)[0]["metrics"][
            "order_steady_state"]["ci95"]

    at0, at1 = ci(rows("c00_loss=0", 0, 0.0)), ci(rows("c01_loss=0", 1, 0.0))
    assert at0 == at1
    assert ci(rows("c00_loss=0.2", 0, 0.2)) != at0  # another cell draws its own resamples


# --- tables on synthetic reports ------------------------------------------------------------------
def _synthetic(tmp_path: Path) -> tuple[spec.Experiment, Path]:
    exp = spec.load(write(tmp_path, 'seeds = "1-4"\nmetrics = ["groups_final", "delivery_ratio"]\n'
                                    '[grid]\n"network.loss" = [0.0, 0.5]\n'))
    out = tmp_path / "out"
    mus = {0: [1.0, 0.95, 0.3, 0.99], 1: [0.92, 0.5, 0.6, None]}
    # the verdicts of the runs' reports (realtime on a loaded machine: docs/experiments.md)
    fidelity = {(0, 2): {"verdict": "degraded", "reasons": ["relay late by 21.9 ms at p99 (> 20 ms)"]},
                (1, 1): {"verdict": "unknown", "reasons": ["no link judged"]}}
    for cell in exp.cells:
        for i, seed in enumerate(exp.seeds):
            rd = runner.run_dir(out, cell.name, seed)
            rd.mkdir(parents=True)
            (rd / "scenario.json").write_text(json.dumps(cell.scenario_for(seed).to_dict()))
            mu = mus[cell.index][i]
            if mu is None:  # a failed run: no report
                runner._record(rd, executors.RunOutcome(cell.name, seed, "failed", "world exited 1", 3.0))
                continue
            report = {"completed": True, "interrupted": False, "order_steady_state": mu,
                      "groups_final": 1 if mu > 0.9 else 2,
                      "network": {"totals": {"delivery_ratio": 1.0 - dict(cell.grid)["network.loss"]}},
                      "fidelity": fidelity.get((cell.index, seed), {"verdict": "ok", "reasons": []})}
            (rd / "report.json").write_text(json.dumps(report))
            runner._record(rd, executors.RunOutcome(cell.name, seed, "ok", "", 10.0 + seed))
    return exp, out


def test_results_csv_and_summary_from_synthetic_reports(tmp_path: Path) -> None:
    exp, out = _synthetic(tmp_path)
    rows = runner.collect_rows(exp, out)
    header = {"name": exp.name, "seeds_text": "1-4 (4)"}
    runner.write_outputs(exp, out, rows, header)
    table = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    assert list(table[0]) == ["cell", "network.loss", "seed", "order_steady_state", "groups_final",
                              "delivery_ratio", "status", "fidelity", "wall_s", "error"]
    assert len(table) == 8
    assert table[2] == {"cell": "c00_loss=0", "network.loss": "0.0", "seed": "3",
                        "order_steady_state": "0.3", "groups_final": "2", "delivery_ratio": "1.0",
                        "status": "ok", "fidelity": "ok", "wall_s": "13.00", "error": ""}
    assert table[7]["status"] == "failed" and table[7]["error"] == "world exited 1"
    # a review: a run whose report said `degraded` read plain `ok` everywhere; it ran (ok)
    # and its verdict is beside it; a failed run has none
    assert [(r["status"], r["fidelity"]) for r in table] == [
        ("ok", "ok"), ("ok", "degraded"), ("ok", "ok"), ("ok", "ok"),
        ("ok", "unknown"), ("ok", "ok"), ("ok", "ok"), ("failed", "")]
    assert table[7]["order_steady_state"] == ""
    summary = json.loads((out / "summary.json").read_text())["cells"]
    c0, c1 = summary
    assert (c0["runs"], c0["ok"], c0["success"], c0["success_rate"]) == (4, 4, 3, 0.75)
    assert c0["seeds_no_success"] == [3]
    assert c0["metrics"]["order_steady_state"]["median"] == pytest.approx(0.97)
    assert c0["metrics"]["order_steady_state"]["q1"] == pytest.approx(0.7875)
    assert (c1["ok"], c1["failed"], c1["success"]) == (3, 1, 1)
    assert c1["success_rate"] == pytest.approx(1 / 3) and c1["seeds_failed"] == [4]
    assert c1["metrics"]["delivery_ratio"]["median"] == 0.5
    assert c0["fidelity"] == {"ok": 3, "degraded": 1, "unknown": 0}
    assert c1["fidelity"] == {"ok": 2, "degraded": 0, "unknown": 1}  # over its 3 ok runs
    assert c0["fidelity_not_ok"] == [{"seed": 2, "verdict": "degraded",
                                      "reasons": ["relay late by 21.9 ms at p99 (> 20 ms)"]}]
    md = (out / "summary.md").read_text()
    assert "| c00_loss=0 | 0.0 | 4/4 | 3/4 (75%) | 1 degraded | 0.97 [0.787, 0.992]" in md
    assert "| c01_loss=0.5 | 0.5 | 3/4, 1 failed | 1/3 (33%) | 1 unknown |" in md
    assert "fidelity of the ok runs (each report's verdict): ok 5, degraded 1, unknown 1" in md
    assert ("c00_loss=0 seed 2: degraded (relay late by 21.9 ms at p99 (> 20 ms)); "
            "c01_loss=0.5 seed 1: unknown (no link judged)") in md
    assert runner._fidelity_note(rows) == ", fidelity not ok in 2 of 7 ok runs (1 degraded, 1 unknown)"
    assert runner._fidelity_note([r for r in rows if r.fidelity and r.fidelity.verdict == "ok"]) == ""
    assert tables.metric_values({"fidelity": {"verdict": "degraded"}}, ["fidelity_ok"]) == {"fidelity_ok": 0}
    assert tables.metric_values({"fidelity": {"verdict": "ok"}}, ["fidelity_ok"]) == {"fidelity_ok": 1}
    assert tables.metric_values({}, ["fidelity_ok"]) == {"fidelity_ok": None}
    assert "c01_loss=0.5 seed 4" in md
    assert (out / "plots" / "order_steady_state_vs_network.loss.png").stat().st_size > 5000
    # a run made with an earlier version of the file is not counted as this cell's
    stale = runner.run_dir(out, exp.cells[0].name, 1) / "scenario.json"
    stale.write_text(json.dumps(exp.cells[1].scenario_for(1).to_dict()))
    assert [r.status for r in runner.collect_rows(exp, out)][:2] == ["pending", "ok"]
    # a run that failed at its start, before it wrote its scenario.json (refused), is
    # failed with its error, not pending (a review: "0 failed", exit 0)
    refused = runner.run_dir(out, exp.cells[0].name, 2)
    (refused / "scenario.json").unlink()
    (refused / "report.json").unlink()
    runner._record(refused, executors.RunOutcome(exp.cells[0].name, 2, "failed",
                                                 "swarmemu run exited with status 2", 0.4))
    row = runner.collect_rows(exp, out)[1]
    assert (row.status, row.error) == ("failed", "swarmemu run exited with status 2")


class _Fake(executors.Executor):
    """Stands for the runs: records the tasks it is given, and ends each with ``ok`` after
    writing a complete report, except the runs in ``die`` (as if the experiment had died
    between their report and their outcome.json: nothing comes back)."""

    def __init__(self, die: set[tuple[str, int]]) -> None:
        self.die, self.tasks = die, []  # type: ignore[var-annotated]

    def run(self, tasks, out_dir_of, stop):  # type: ignore[no-untyped-def]
        for t in tasks:
            self.tasks.append((t.cell, t.seed))
            rd = out_dir_of(t)
            rd.mkdir(parents=True, exist_ok=True)
            (rd / "scenario.json").write_text(json.dumps(t.scenario))
            (rd / "report.json").write_text(json.dumps(
                {"completed": True, "interrupted": False, "order_steady_state": 0.5,
                 "groups_final": 1, "network": {"totals": {"delivery_ratio": 0.5}},
                 "fidelity": {"verdict": "ok", "reasons": []}}))
            if (t.cell, t.seed) not in self.die:
                yield executors.RunOutcome(t.cell, t.seed, "ok", "", 1.0)


def test_resume_skips_exactly_the_runs_the_tables_count_ok(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """A review: --resume skipped every run whose report.json was complete, the tables read
    outcome.json; a run that completed as the experiment died (no outcome.json) was skipped
    by every --resume and `pending` forever, exit status 0; one stopped by run_timeout_s
    after its report was written stayed `failed`. One rule now (runner.finished), and a
    finished experiment with runs not in its tables exits 1."""
    exp, out = _synthetic(tmp_path)
    c0, c1 = (c.name for c in exp.cells)
    (runner.run_dir(out, c0, 1) / "outcome.json").unlink()  # died before _record
    runner._record(runner.run_dir(out, c0, 2), executors.RunOutcome(
        c0, 2, "failed", "timed out after 20 s (experiment.run_timeout_s)", 20.0))
    runner._record(runner.run_dir(out, c0, 3), executors.RunOutcome(
        c0, 3, "interrupted", "not started"))
    rows = {(r.cell, r.seed): r for r in runner.collect_rows(exp, out)}
    assert [rows[c0, s].status for s in (1, 2, 3, 4)] == ["pending", "failed", "interrupted", "ok"]
    assert "--resume runs it again" in rows[c0, 1].error
    for (cell, seed), r in rows.items():  # the tables' ok is the skip's rule
        d = exp.cells[cell == c1].scenario_for(seed).to_dict()
        assert (r.status == "ok") == runner.finished(runner.run_dir(out, cell, seed), d)

    # --resume re-runs the 4 runs that are not ok (c1 seed 4 failed); c0 seed 1 "dies" again
    fake = _Fake({(c0, 1)})
    monkeypatch.setattr(executors, "make_executor", lambda *a, **k: fake)
    code = runner.run(runner.Options(exp.file, out=out, resume=True, show="quiet"))
    assert sorted(fake.tasks) == [(c0, 1), (c0, 2), (c0, 3), (c1, 4)]
    statuses = [r.status for r in runner.collect_rows(exp, out)]
    assert statuses == ["pending"] + ["ok"] * 7
    assert code == 1  # not 0: a run is missing from the tables
    # (c1 seed 1's report says `unknown`: the line says so, and it is no failure)
    assert ("7/8 runs ok, 0 failed, 1 not run, fidelity not ok in 1 of 7 ok runs (1 unknown);"
            in capsys.readouterr().out)
    header = json.loads((out / "experiment.json").read_text())
    assert header["sessions"][-1]["to_run"] == 4 and header["sessions"][-1]["resumed"] == 4
    assert header["status"]["pending"] == 1 and header["interrupted"] is False
    # the code's commit (a review: docs/data's rows could not be traced to their code)
    git = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if git.returncode == 0:  # a checkout (not an installed package, not a bare copy)
        assert header["code"]["commit"] == git.stdout.strip() and len(git.stdout.strip()) == 40
        assert isinstance(header["code"]["dirty"], bool)
    assert header["sessions"][-1]["code"] == header["code"]
    monkeypatch.setattr(runner, "__file__", str(tmp_path / "emulator" / "experiment" / "runner.py"))
    assert runner.code_version() is None  # not a git checkout

    fake = _Fake(set())  # the next --resume runs it, and the experiment is whole
    monkeypatch.setattr(executors, "make_executor", lambda *a, **k: fake)
    assert runner.run(runner.Options(exp.file, out=out, resume=True, show="quiet")) == 0
    assert fake.tasks == [(c0, 1)]
    assert [r.status for r in runner.collect_rows(exp, out)] == ["ok"] * 8


def test_a_dask_runs_report_names_its_folder_in_out(tmp_path: Path) -> None:
    """A review: with --executor dask every report.json's out_dir was the worker's
    temporary folder, deleted when the task ended. It is the run's folder in OUT now, as
    with the local executor; where the run ran is `worker` in its outcome.json."""
    report = {"completed": True, "out_dir": "/tmp/swarmemu-task-bfr56uml/run", "seed": 3}
    mcap = bytes(range(256)) * 4
    o = executors.RunOutcome("c00", 3, "ok", "", 2.5, worker="node7:/tmp/swarmemu-task-bfr56uml/run",
                             files={"report.json": (json.dumps(report, indent=2) + "\n").encode(),
                                    "run.mcap": mcap, "logs/world.log": b"x\n"})
    rd = runner.run_dir(tmp_path / "out", "c00", 3)
    executors._write_files(rd, o)
    runner._record(rd, o)
    text = (rd / "report.json").read_text()
    assert json.loads(text) == {**report, "out_dir": str(rd)}
    assert text == json.dumps({**report, "out_dir": str(rd)}, indent=2) + "\n"
    assert (rd / "run.mcap").read_bytes() == mcap and (rd / "logs" / "world.log").read_text() == "x\n"
    assert json.loads((rd / "outcome.json").read_text()) == {
        "status": "ok", "error": "", "wall_s": 2.5, "worker": "node7:/tmp/swarmemu-task-bfr56uml/run"}
    assert executors._moved_report(b"{not json", rd) == b"{not json"  # kept as it came


def test_an_experiment_refuses_what_every_run_would_refuse_or_redo(tmp_path: Path) -> None:
    """A review: SWARMEMU_SET was applied again by every run, on top of its cell (5 UAVs
    flew where experiment.json said 3), and SWARMEMU_SECURE with --engine inprocess failed
    every run one by one. Both are refused before anything is written."""
    exp = write(tmp_path, 'seeds = "1-2"\n[experiment.set]\n"swarm.n" = 3\n')
    for env, args, message in (
            ({"SWARMEMU_SET": "swarm.n=5"}, (), "SWARMEMU_SET is set ('swarm.n=5'): an "
             "experiment's runs are its file's cells"),
            ({"SWARMEMU_SECURE": "1"}, ("--engine", "inprocess"),
             "--engine inprocess has no bus to secure, and SWARMEMU_SECURE is set")):
        r = subprocess.run([sys.executable, "-m", "emulator.cli", "experiment", str(exp),
                            "--out", str(tmp_path / "out"), *args], cwd=ROOT,
                           capture_output=True, text=True, timeout=120,
                           env={**os.environ, **env})
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().splitlines()[-1].startswith(
            f"swarmemu experiment: error: {message}"), r.stderr
        assert not (tmp_path / "out").exists()


def test_two_key_grid_gets_heatmaps_and_per_key_plots(tmp_path: Path) -> None:
    exp = spec.load(write(tmp_path, 'seeds = [1, 2]\n[grid]\n"flocking.k2" = [1.0, 2.0]\n'
                                    '"flocking.bias_speed" = [0.2, 0.3, 0.4]\n'))
    rows = [tables.Row(c.name, c.index, None, c.grid, s, "ok",
                       {"order_steady_state": 0.5 + 0.1 * c.index + 0.01 * s, "settling_time_s": 10.0 * s},
                       1.0) for c in exp.cells for s in exp.seeds]
    summary = tables.summarize(rows, exp.metrics, 0.9)
    assert [c["success"] for c in summary] == [0, 0, 0, 0, 2, 2]
    from emulator.experiment import plots

    names = plots.write_all(exp, rows, summary, tmp_path / "plots")
    assert "heatmap.png" in names
    assert "order_steady_state_vs_flocking.k2.png" in names
    assert "order_steady_state_vs_flocking.bias_speed.png" in names
    assert len(names) == 2 * len(exp.metrics) + 1
    assert plots.heatmap_title(exp, summary, None) == "exp: 2 seeds per cell"
    # a review: the title said "6 seeds per cell" over cells of 1 and 2 runs (interrupted)
    short = [r if (r.cell_index, r.seed) not in {(0, 2), (3, 2), (5, 1)}
             else tables.Row(r.cell, r.cell_index, None, r.grid, r.seed, "pending", {}, None)
             for r in rows]
    summary = tables.summarize(short, exp.metrics, 0.9)
    assert [c["ok"] for c in summary] == [1, 2, 2, 1, 2, 1]
    assert plots.heatmap_title(exp, summary, None) == (
        "exp: 1-2 of 2 seeds per cell completed (n in each square)")
    assert plots.heatmap_title(exp, summary[:1], "v") == "exp [v]: 1 of 2 seeds per cell completed"
    assert "heatmap.png" in plots.write_all(exp, short, summary, tmp_path / "plots2")


def test_every_experiment_file_of_the_project_loads() -> None:
    files = sorted((ROOT / "experiments").glob("*.toml"))
    assert len(files) >= 6
    sizes = {f.stem: spec.load(f).n_runs for f in files}
    assert sizes["thesis_table"] == 4 * 20
    assert sizes["phase_bias_k2"] == 25 * 10 and sizes["phase_n_eps"] == 4 * 3 * 10
    assert sizes["radio_loss_delay"] == 16 * 10
    assert sizes["faults"] == 6 * 10 and sizes["thesis_flight_bias"] == 2 * 20


def test_fault_metrics_read_the_first_fault_entry() -> None:
    from emulator.experiment.tables import check_metrics, metric_values

    names = check_metrics(["fault_order_min", "fault_recovered", "fault_recovery_s",
                           "fault_groups_after"])
    entry = {"fault": 0, "kind": "freeze", "order_before": 0.97, "order_min": 0.81,
             "order_after": 0.95, "recovered": True, "recovery_s": 6.0, "groups_after": 2}
    later = dict(entry, order_min=0.1, recovered=False)
    got = metric_values({"order_steady_state": 0.96, "faults": [entry, later]}, names)
    assert got == {"order_steady_state": 0.96, "fault_order_min": 0.81, "fault_recovered": 1,
                   "fault_recovery_s": 6.0, "fault_groups_after": 2}
    assert metric_values({"faults": [dict(entry, recovered=False, recovery_s=None)]},
                         names)["fault_recovered"] == 0
    # a run without a fault has none of them (the "none" variant of experiments/faults.toml)
    none = metric_values({"order_steady_state": 0.9, "faults": []}, names)
    assert [none[m] for m in names[1:]] == [None] * 4


def test_a_random_fault_target_is_drawn_for_each_seed_as_swarmemu_run_draws_it(
        tmp_path: Path) -> None:
    """Found in our own fault experiment: every seed got the target seed 1 drew (the cell's
    resolved scenario was re-seeded instead of re-resolved)."""
    from emulator import config

    (tmp_path / "e.toml").write_text(
        f'[experiment]\nscenario = "{ROOT / "scenarios" / "thesis_exchange.toml"}"\n'
        'seeds = "1-12"\n[experiment.set]\n"swarm.n" = 6\n'
        '[[variants]]\nname = "crash"\n'
        'faults = [{ at_s = 100.0, kind = "crash", target = "random" }]\n')
    exp = spec.load(tmp_path / "e.toml")
    cell = exp.cells[0]
    drawn = [cell.scenario_for(seed).faults[0].targets for seed in exp.seeds]
    assert len(set(drawn)) > 1  # not one target for every seed
    for seed, targets in zip(exp.seeds, drawn, strict=True):
        run = config.load(ROOT / "scenarios" / "thesis_exchange.toml",
                          ["swarm.n=6", f"run.seed={seed}"])
        run = config.from_dict(spec.with_overrides(run.to_dict(), []) | {
            "faults": [{"at_s": 100.0, "kind": "crash", "target": "random"}]})
        assert targets == run.faults[0].targets, seed
        assert cell.scenario_for(seed).run.seed == seed


# --- grid keys whose values are lists or tables ---------------------------------------------------
LIST_GRID = ('seeds = [1, 2]\n[grid]\n'
             'faults = [[], [{at_s = 3.0, kind = "crash", target = 1}]]\n'
             '"network.partitions" = [[[0, 1], [2, 3]], [[0, 1, 2], [3]], []]\n')


def _fake_runs(exp: spec.Experiment, out: Path) -> None:
    """A completed report per (cell, seed): mu = 0.5 + 0.1 x cell index + 0.01 x seed."""
    for cell in exp.cells:
        for seed in exp.seeds:
            rd = runner.run_dir(out, cell.name, seed)
            rd.mkdir(parents=True)
            (rd / "scenario.json").write_text(json.dumps(cell.scenario_for(seed).to_dict()))
            report = {"completed": True, "interrupted": False,
                      "order_steady_state": 0.5 + 0.1 * cell.index + 0.01 * seed,
                      "groups_final": 1 + cell.index % 2}
            (rd / "report.json").write_text(json.dumps(report))
            runner._record(rd, executors.RunOutcome(cell.name, seed, "ok", "", 1.0))


def test_list_valued_grid_values_name_cells_apart(tmp_path: Path) -> None:
    exp = spec.load(write(tmp_path, LIST_GRID))
    assert [c.name for c in exp.cells] == [
        "c00_faults=none_partitions=0-1+2-3", "c01_faults=none_partitions=0-1-2+3",
        "c02_faults=none_partitions=none",
        "c03_faults=crash-3-0-1-3cf4b0_partitions=0-1+2-3",
        "c04_faults=crash-3-0-1-3cf4b0_partitions=0-1-2+3",
        "c05_faults=crash-3-0-1-3cf4b0_partitions=none"]
    assert dict(exp.cells[4].grid) == {
        "faults": [{"kind": "crash", "at_s": 3.0, "duration_s": 0.0, "target": [1]}],
        "network.partitions": [[0, 1, 2], [3]]}
    # exact where the text can tell values apart; else shortened, with a hash of the value
    assert spec.name_value([[0, 1], [2, 3]]) == "0-1+2-3"
    assert spec.name_value([0.5, 2]) == "0.5-2"
    assert spec.name_value([]) == spec.name_value({}) == "none"
    assert spec.name_value([12]) == "12"
    # "-2" and a "none" that is not the empty list, an empty group, a text over 40
    # characters, a table: hashed
    assert [spec.name_value(v) for v in ([1, -2], ["none"], [[0, 1], []], list(range(30)),
                                         {"a": 1})] == [
        "1-2-3d1f2e", "none-c3c880", "0-1-431177", "0-1-2-3-4-5-6-7-8-9-10-1-66aa65", "1-9f89c7"]
    # the header of a list-valued grid is JSON
    assert json.loads(json.dumps(exp.header()))["grid"]["network.partitions"][2] == []


def test_list_valued_grid_keys_give_tables_and_categorical_plots(tmp_path: Path) -> None:
    """Found with `[grid] "network.partitions" = [...]`: every run completed, then the plots
    raised (a list is not hashable), so there was no summary.md, no plot, and the header
    never said finished; --resume met the same."""
    exp = spec.load(write(tmp_path, LIST_GRID))
    out = tmp_path / "out"
    _fake_runs(exp, out)
    rows = runner.collect_rows(exp, out)
    assert [r.status for r in rows] == ["ok"] * 12
    runner.write_outputs(exp, out, rows, {"name": exp.name, "seeds_text": "1-2 (2)"})
    table = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    assert [(t["faults"], t["network.partitions"], t["seed"]) for t in table[2:4]] == [
        ("[]", "[[0,1,2],[3]]", "1"), ("[]", "[[0,1,2],[3]]", "2")]
    assert table[9]["faults"] == '[{"kind":"crash","at_s":3.0,"duration_s":0.0,"target":[1]}]'
    assert float(table[9]["order_steady_state"]) == pytest.approx(0.5 + 0.4 + 0.02)
    summary = json.loads((out / "summary.json").read_text())["cells"]
    assert summary[1]["grid"] == {"faults": [], "network.partitions": [[0, 1, 2], [3]]}
    assert summary[1]["metrics"]["order_steady_state"]["median"] == pytest.approx(0.615)
    md = (out / "summary.md").read_text()
    assert "| c01_faults=none_partitions=0-1-2+3 | [] | [[0,1,2],[3]] | 2/2 | 0/2 (0%) |" in md
    names = [p.name for p in sorted((out / "plots").iterdir())]
    assert "heatmap.png" in names and len(names) == 2 * len(exp.metrics) + 1
    for name in ("order_steady_state_vs_network.partitions.png", "order_steady_state_vs_faults.png",
                 "heatmap.png"):
        assert (out / "plots" / name).stat().st_size > 5000
    assert "![plots/heatmap.png](plots/heatmap.png)" in md
    # a key that is not all numbers is categorical: one tick per distinct value, in cell
    # order, labelled by its compact text
    from emulator.experiment import plots

    values = [dict(r.grid)["network.partitions"] for r in rows]
    assert plots.axis(values) == (False, [0.0, 1.0, 2.0], ["[[0,1],[2,3]]", "[[0,1,2],[3]]", "[]"])
    assert plots.axis([0.3, 0.0, 0.3]) == (True, [0.3, 0.0], ["0.3", "0.0"])
    assert plots.tick_label(dict(rows[-1].grid)["faults"]) == (
        '[{"kind":"crash",\n"at_s":3.0,\n"duration_s":0.0,\n"target":[1]}]')


# --- one experiment at a time on an OUT -----------------------------------------------------------
def _snapshot(folder: Path) -> dict[str, tuple[int, int, bytes]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_an_out_that_another_experiment_holds_is_refused_untouched(tmp_path: Path) -> None:
    """Found running a second experiment (one with --resume) on a running one's OUT: each
    deleted the other's run folders and both crashed. The lock is taken before OUT is read,
    so the second is refused, with or without --resume, and OUT stays as it was."""
    exp_file = write(tmp_path, 'seeds = [1]\n[experiment.set]\n"run.duration_s" = 1.0\n')
    out = tmp_path / "out"
    out.mkdir()
    (out / "experiment.json").write_text('{"sessions": []}\n')
    (out / "runs" / "c00" / "1").mkdir(parents=True)
    (out / "runs" / "c00" / "1" / "outcome.json").write_text('{"status": "ok"}\n')
    with runner.lock_out(out):
        assert (out / ".lock").read_text() == f"{os.getpid()}\n"
        before = _snapshot(out)
        for resume in (True, False):
            with pytest.raises(ConfigError) as e:
                runner.run(runner.Options(exp_file, out=out, resume=resume, engine="inprocess",
                                          show="quiet"))
            assert str(e.value) == (f"--out {out}: another experiment is running on it "
                                    f"(PID {os.getpid()}); wait for it to end, or choose another --out")
            assert _snapshot(out) == before
    with runner.lock_out(out):  # released at the end of the with
        pass


def test_the_lock_of_a_killed_experiment_is_not_stale(tmp_path: Path) -> None:
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pathlib import Path; "
         "from emulator.experiment.runner import lock_out\n"
         f"with lock_out(Path({str(out)!r})):\n print('locked', flush=True); time.sleep(600)"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "locked\n"
        with pytest.raises(ConfigError, match=rf"another experiment is running on it \(PID {holder.pid}\)"):
            with runner.lock_out(out):
                pass
    finally:
        holder.kill()  # SIGKILL: no finally of its own runs
        holder.wait(timeout=30)
    with runner.lock_out(out):
        assert (out / ".lock").read_text() == f"{os.getpid()}\n"


# --- the bound on runs, and a stop while planning -------------------------------------------------
def _cli(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """`swarmemu ...` in a subprocess held to 2 GiB of address space (so an unbounded
    planning fails instead of filling the machine)."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))

    return subprocess.run([sys.executable, "-m", "emulator.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout_s, preexec_fn=limit)


def test_more_seeds_or_runs_than_the_bound_are_refused_at_once(tmp_path: Path) -> None:
    """Found with `--seeds 1-100000000`: no output, 13.4 GB after 10 min, still planning
    (and deaf to SIGTERM). Seeds are counted before a range is expanded, and cells x seeds
    before a cell is resolved."""
    exp_file = write(tmp_path, 'seeds = [1, 2]\n[grid]\n"network.loss" = [0.0, 0.3]\n')
    out = tmp_path / "out"
    t0 = time.monotonic()
    proc = _cli("experiment", str(exp_file), "--out", str(out), "--seeds", "1-100000000")
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr == ("swarmemu experiment: error: --seeds: expected 1 to 100000 seeds (an "
                           "experiment has at most 100000 runs, cells x seeds), got 100000000\n")
    assert time.monotonic() - t0 < 60 and not out.exists()
    proc = _cli("experiment", str(exp_file), "--out", str(out), "--seeds", "1-50000,50002-50002")
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr == ("swarmemu experiment: error: experiment: expected at most 100000 runs "
                           "(cells x seeds), got 100002: 2 cells (2 values of [grid] network.loss) "
                           "x 50001 seeds (--seeds)\n")
    assert not out.exists()
    # the same in the file, in-process
    with pytest.raises(ConfigError) as e:
        spec.load(write(tmp_path, 'seeds = "1-5,10-100005"\n', "f.toml"))
    assert str(e.value) == ("experiment.seeds: expected 1 to 100000 seeds (an experiment has at "
                            "most 100000 runs, cells x seeds), got 100001")
    with pytest.raises(ConfigError, match=r"got 100001$"):
        spec.parse_seeds(list(range(100_001)))
    with pytest.raises(ConfigError) as e:
        spec.load(write(tmp_path, 'seeds = "1-20000"\n[grid]\n"flocking.k2" = [0.1, 0.2, 0.3]\n'
                                  '"network.loss" = [0.0, 0.5]\n[[variants]]\nname = "a"\n'
                                  '[[variants]]\nname = "b"\n"network.delay_s" = 1.0\n', "g.toml"))
    assert str(e.value) == ("experiment: expected at most 100000 runs (cells x seeds), got 240000: "
                            "12 cells (2 [[variants]] x 3 values of [grid] flocking.k2 x 2 values of "
                            "[grid] network.loss) x 20000 seeds (experiment.seeds)")
    # at the bound: accepted (and no quadratic check for repeated seeds)
    assert len(spec.parse_seeds("1-100000")) == 100_000
    with pytest.raises(ConfigError, match=r"seeds repeated: \[7\]"):
        spec.parse_seeds("1-99999,7")


def _planning(tmp_path: Path, body: str, wait_for: str) -> tuple[int, str, float, Path]:
    """Start an experiment whose planning is long, SIGTERM it once it shows ``wait_for``;
    its exit status, its stdout, how long it took to exit after the signal, its OUT."""
    import selectors
    import signal

    exp_file = write(tmp_path, body)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "emulator.cli", "experiment", str(exp_file),
                             "--out", str(out), "--engine", "inprocess"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        seen, deadline = "", time.monotonic() + 60
        while wait_for not in seen:
            assert time.monotonic() < deadline and proc.poll() is None, (seen, proc.poll())
            if sel.select(timeout=0.5):
                seen += proc.stdout.readline()
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        rest, stderr = proc.communicate(timeout=30)
        return proc.returncode, seen + rest, time.monotonic() - t0, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_stop_while_resolving_many_cells_exits_130_at_once(tmp_path: Path) -> None:
    k2 = [round(0.01 * i, 2) for i in range(1, 1001)]
    code, stdout, took, out = _planning(
        tmp_path, f'seeds = [1, 2]\n[grid]\n"network.loss" = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, '
        f'0.6, 0.7, 0.8, 0.9]\n"flocking.k2" = {k2}\n', "cells resolved")
    assert code == 130, stdout
    assert "swarmemu experiment: planning: " in stdout and "/10000 cells resolved" in stdout
    assert "exp: stopped while planning (" in stdout and "nothing was run" in stdout
    assert took < 10 and not out.exists()


def test_a_stop_while_planning_many_runs_exits_130_at_once(tmp_path: Path) -> None:
    code, stdout, took, out = _planning(
        tmp_path, 'seeds = "1-50000"\n[grid]\n"network.loss" = [0.0, 0.5]\n', "runs planned")
    assert code == 130, stdout
    assert "/100000 runs planned" in stdout and "nothing was run" in stdout
    assert took < 10
    assert [p.name for p in out.iterdir()] == [".lock"]  # no header, no run


@pytest.mark.parametrize("grid", [
    '"world.wind_mps" = [[1, 0], [1.0, 0.0]]',
    '"network.loss" = [0.0, -0.0]',
])
def test_grid_values_the_scenario_holds_alike_are_one_value(tmp_path: Path, grid: str) -> None:
    with pytest.raises(ConfigError, match=r"\[1\] = .*: the same value as \[0\]"):
        spec.load(write(tmp_path, f"[grid]\n{grid}\n"))


def test_keys_that_must_change_together_with_the_frame_are_checked_together(
        tmp_path: Path) -> None:
    """A review: with the frame checks, [experiment.set] frame_s = 0.2 with the 5 Hz rates
    it needs was refused key by key (10 Hz does not fit 0.2 s frames), though `swarmemu run
    --set` takes the pair. Each key alone is checked for type and range, each cell whole."""
    exp = spec.load(write(tmp_path, '[experiment.set]\n"run.frame_s" = 0.2\n'
                                    '"flocking.control_hz" = 2.5\n'))
    assert exp.cells[0].scenario.run.frame_s == 0.2
    exp = spec.load(write(tmp_path, '[grid]\n"run.frame_s" = [0.05]\n'
                                    '"flocking.control_hz" = [20.0, 10.0]\n'))
    assert [c.scenario.flocking.control_hz for c in exp.cells] == [20.0, 10.0]
    with pytest.raises(ConfigError, match=r"^cell flocking.control_hz=4: flocking.control_hz: 4 Hz"):
        spec.load(write(tmp_path, '[grid]\n"flocking.control_hz" = [5.0, 4.0]\n'))


def test_keys_that_only_make_sense_together_and_random_targets(tmp_path: Path) -> None:
    """A review of the fix: [experiment.set] keys that must change together beyond the
    frame (a shorter run with its faults, fewer UAVs with theirs) were still refused key by
    key, and grid faults differing only by target = "random" were called duplicates (the
    random target was drawn with the scenario's seed; runs draw it per seed)."""
    base = tmp_path / "base6.toml"
    base.write_text((ROOT / "scenarios" / "thesis_exchange.toml").read_text()
                    .replace("n = 4", "n = 6")
                    + '\n[[faults]]\nkind = "crash"\nat_s = 200.0\ntarget = 5\n')
    assert config.load(base).swarm.n == 6 and len(config.load(base).faults) == 1

    def load(body: str) -> spec.Experiment:
        p = tmp_path / "e.toml"
        p.write_text(f'[experiment]\nscenario = "{base}"\n' + body)
        return spec.load(p)

    exp = load('[experiment.set]\n"run.duration_s" = 100.0\nfaults = []\n')
    assert exp.cells[0].scenario.run.duration_s == 100.0 and exp.cells[0].scenario.faults == ()
    exp = load('[experiment.set]\n"swarm.n" = 4\n'
               'faults = [{kind = "crash", at_s = 50.0, target = 3}]\n')
    assert exp.cells[0].scenario.swarm.n == 4
    with pytest.raises(ConfigError, match=r"faults\[0\]\.target: agent id 5 out of range"):
        load('[experiment.set]\n"swarm.n" = 4\n')  # the base's fault on agent 5: refused
    exp = load('[grid]\nfaults = [[{at_s = 160.0, kind = "crash", target = "random"}], '
               '[{at_s = 160.0, kind = "crash", target = 2}]]\n')
    assert len(exp.cells) == 2


# a circle where seed 2's (and 4's) jittered UAV 0 starts, clear of the others' (1, 3, 5, 6)
OBSTACLE = ('[experiment.set]\n"swarm.n" = 3\n"world.obstacles" = [{ circle = [-1.97, -2.52, 0.05] }]\n'
            '[grid]\n"network.loss" = [0.0, 0.3]\n')


def test_a_seed_whose_start_is_refused_is_that_runs_failure(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """A review: an obstacle clear of the base seed's starts but not of seed 2's jittered
    ones passed the file's check (cells are checked with the base seed) and then ended the
    whole experiment at planning, exit 2 before any run, the error naming neither the cell
    nor the seed. Each such run is now recorded as failed (outcome.json, error.txt, the
    row's error, naming cell and seed) and the others run, as docs/experiments.md says."""
    exp_file = write(tmp_path, 'seeds = "1-3"\n' + OBSTACLE)
    exp = spec.load(exp_file)
    out = tmp_path / "out"
    fake = _Fake(set())
    monkeypatch.setattr(executors, "make_executor", lambda *a, **k: fake)
    assert runner.run(runner.Options(exp_file, out=out, show="quiet")) == 1
    c0, c1 = (c.name for c in exp.cells)
    assert sorted(fake.tasks) == [(c0, 1), (c0, 3), (c1, 1), (c1, 3)]
    for cell in (c0, c1):
        rd = runner.run_dir(out, cell, 2)
        error = (rd / "error.txt").read_text()
        assert error.startswith(f"cell {cell} seed 2: refused at its start: world.obstacles[0]: "
                                "UAV 0 would start inside it, at (-1.97, -2.52) m"), error
        assert json.loads((rd / "outcome.json").read_text())["status"] == "failed"
        assert sorted(p.name for p in rd.iterdir()) == ["error.txt", "outcome.json"]
    rows = runner.collect_rows(exp, out)
    assert [(r.seed, r.status) for r in rows] == [(1, "ok"), (2, "failed"), (3, "ok")] * 2
    assert rows[1].error == (out / "runs" / c0 / "2" / "error.txt").read_text().strip()
    assert "4/6 runs ok, 2 failed;" in capsys.readouterr().out
    header = json.loads((out / "experiment.json").read_text())
    assert (header["sessions"][0]["to_run"], header["sessions"][0]["refused"]) == (4, 2)
    # --resume tries them again (refused again), and runs nothing else
    fake = _Fake(set())
    monkeypatch.setattr(executors, "make_executor", lambda *a, **k: fake)
    assert runner.run(runner.Options(exp_file, out=out, resume=True, show="quiet")) == 1
    assert fake.tasks == []
    summary = json.loads((out / "summary.json").read_text())["cells"]
    assert [(c["ok"], c["failed"], c["seeds_failed"]) for c in summary] == [(2, 1, [2])] * 2

    # the same where the scenario's own seed (1) is the one refused: the file's check takes
    # the first seed that resolves (2), and seed 1 is that run's failure
    on_seed1 = OBSTACLE.replace("-1.97, -2.52, 0.05", "-1.97, -1.96, 0.05")
    exp = spec.load(write(tmp_path, 'seeds = "1-3"\n' + on_seed1, name="seed1.toml"))
    assert [c.scenario.run.seed for c in exp.cells] == [2, 2]
    fake = _Fake(set())
    monkeypatch.setattr(executors, "make_executor", lambda *a, **k: fake)
    assert runner.run(runner.Options(exp.file, out=tmp_path / "out1", show="quiet")) == 1
    assert sorted(fake.tasks) == [(c.name, s) for c in exp.cells for s in (2, 3)]
    assert [r.status for r in runner.collect_rows(exp, tmp_path / "out1")] == ["failed", "ok", "ok"] * 2
    # a cell no seed resolves is the file's error, as before, naming the seeds tried
    with pytest.raises(ConfigError) as e:
        spec.load(write(tmp_path, 'seeds = "1-3"\n' + on_seed1.replace("0.05]", "3.0]"), name="all.toml"))
    assert str(e.value).startswith("cell network.loss=0: world.obstacles[0]: UAV 0 would start inside it")
    assert str(e.value).endswith("(refused with the scenario's seed 1 and with each of seeds 2-3 "
                                 "of the experiment too)")


def test_resume_moves_a_run_whose_scenario_another_cell_now_has(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A review: a grid value inserted before others renumbers the cells (c00_loss=0 ->
    c01_loss=0), and --resume re-ran every later cell though their scenarios were the same
    (6 runs to do, not 2). A finished run whose scenario.json is a cell's now is moved into
    that cell's folder; only the new cell runs. Each bootstrap CI is seeded from the cell's
    values, not its name, so a cell's CI does not change with its index."""
    exp, out = _synthetic(tmp_path)  # loss [0.0, 0.5], seeds 1-4; c01 seed 4 failed
    rows = runner.collect_rows(exp, out)
    runner.write_outputs(exp, out, rows, {"name": exp.name})
    (out / "experiment.json").write_text(json.dumps({"name": exp.name, "sessions": []}))
    before = {c["grid"]["network.loss"]: c for c in json.loads((out / "summary.json").read_text())["cells"]}
    old = {(r.cell, r.seed): (runner.run_dir(out, r.cell, r.seed) / "report.json").read_text()
           for r in rows if r.status == "ok"}
    exp.file.write_text(exp.file.read_text().replace("[0.0, 0.5]", "[0.2, 0.0, 0.5]"))
    fake = _Fake(set())
    monkeypatch.setattr(executors, "make_executor", lambda *a, **k: fake)
    assert runner.run(runner.Options(exp.file, out=out, resume=True, show="quiet")) == 0
    new = spec.load(exp.file)
    assert [c.name for c in new.cells] == ["c00_loss=0.2", "c01_loss=0", "c02_loss=0.5"]
    # the new cell's 4 runs and the failed one; the 7 finished runs moved, not re-run
    assert sorted(fake.tasks) == [("c00_loss=0.2", s) for s in (1, 2, 3, 4)] + [("c02_loss=0.5", 4)]
    # an old folder that still holds a run no cell has (c01_loss=0.5's failed seed 4, run
    # again as c02_loss=0.5's) is left as it was; the emptied one is gone
    assert sorted(p.name for p in (out / "runs").iterdir()) == sorted([c.name for c in new.cells] + ["c01_loss=0.5"])
    assert [p.name for p in (out / "runs" / "c01_loss=0.5").iterdir()] == ["4"]
    moved = runner.run_dir(out, "c01_loss=0", 3)
    assert json.loads((moved / "report.json").read_text())["order_steady_state"] == 0.3
    assert json.loads((moved / "outcome.json").read_text())["moved_from"] == "runs/c00_loss=0/3"
    assert json.loads((moved / "outcome.json").read_text())["wall_s"] == 13.0  # its own
    header = json.loads((out / "experiment.json").read_text())
    assert (header["sessions"][-1]["to_run"], header["sessions"][-1]["resumed"],
            header["sessions"][-1]["moved"]) == (5, 7, 7)
    after = {c["grid"]["network.loss"]: c for c in json.loads((out / "summary.json").read_text())["cells"]}
    # the loss=0 cell is the same runs at another index: the same distribution and CI
    assert after[0.0]["index"] == 1 and before[0.0]["index"] == 0
    assert after[0.0]["metrics"] == before[0.0]["metrics"]
    assert after[0.0]["metrics"]["order_steady_state"]["ci95"] == before[0.0]["metrics"]["order_steady_state"]["ci95"]
    table = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    assert [r["status"] for r in table] == ["ok"] * 12

    # two cells that trade scenarios (a variant's value moved to the other): each run goes
    # where its scenario now is, through runs/.moving/, none is lost
    (out / "experiment.json").write_text(json.dumps({"name": "swap", "sessions": []}))
    swap = write(tmp_path, 'seeds = "1-2"\nname = "swap"\n[[variants]]\nname = "a"\n'
                 '"network.delay_s" = 0.0\n[[variants]]\nname = "b"\n"network.delay_s" = 1.0\n',
                 name="swap.toml")
    out2 = tmp_path / "out2"
    fake = _Fake(set())
    monkeypatch.setattr(executors, "make_executor", lambda *a, **k: fake)
    assert runner.run(runner.Options(swap, out=out2, show="quiet")) == 0
    assert len(fake.tasks) == 4
    delay = {(c, s): json.loads((runner.run_dir(out2, c, s) / "scenario.json").read_text())["network"]["delay_s"]
             for c in ("c00_a", "c01_b") for s in (1, 2)}
    swap.write_text(swap.read_text().replace("0.0", "X").replace("1.0", "0.0").replace("X", "1.0"))
    fake = _Fake(set())
    monkeypatch.setattr(executors, "make_executor", lambda *a, **k: fake)
    assert runner.run(runner.Options(swap, out=out2, resume=True, show="quiet")) == 0
    assert fake.tasks == []
    assert {(c, s): json.loads((runner.run_dir(out2, c, s) / "scenario.json").read_text())["network"]["delay_s"]
            for c in ("c00_a", "c01_b") for s in (1, 2)} == {k: 1.0 - v for k, v in delay.items()}
    assert sorted(p.name for p in (out2 / "runs").iterdir()) == ["c00_a", "c01_b"]  # no .moving left
    assert json.loads((runner.run_dir(out2, "c00_a", 1) / "report.json").read_text()).get("out_dir") is None


def test_resume_refuses_another_experiments_out(tmp_path: Path) -> None:
    """A review: --resume with another experiment file on an OUT was taken silently, its
    header replaced and the old cells left beside the new. The name is the experiment's:
    refused, naming both, before anything in OUT changes."""
    exp, out = _synthetic(tmp_path)
    (out / "experiment.json").write_text(json.dumps({"name": "tiny", "file": "/x/tiny.toml"}))
    before = _snapshot(out)
    with pytest.raises(ConfigError) as e:
        runner.run(runner.Options(exp.file, out=out, resume=True, show="quiet"))
    assert str(e.value) == (
        f"--out {out}: holds the experiment 'tiny' (file /x/tiny.toml), not 'exp' (file "
        f"{exp.file}); --resume goes on with the same experiment (its name; its grid may have "
        'changed): choose another --out, or name = "tiny" in the file if it is that experiment edited')
    after = _snapshot(out)
    assert after.pop(".lock") and after == before  # (the lock is taken before OUT is read)


def test_a_one_uav_cell_says_its_order_is_trivial(tmp_path: Path) -> None:
    """A review: a grid over swarm.n with 1 put 100% success in the tables and the
    heatmap without a word (one heading: psi = 1 by definition)."""
    exp = spec.load(write(tmp_path, 'seeds = [1, 2]\n[grid]\n"swarm.n" = [1, 3]\n'
                                    '"network.loss" = [0.0, 0.5]\n'))
    out = tmp_path / "out"
    _fake_runs(exp, out)
    for cell in exp.cells[:2]:  # one heading: psi = 1
        for seed in exp.seeds:
            report = runner.run_dir(out, cell.name, seed) / "report.json"
            report.write_text(json.dumps({**json.loads(report.read_text()), "order_steady_state": 1.0}))
    rows = runner.collect_rows(exp, out)
    runner.write_outputs(exp, out, rows, {"name": exp.name})
    summary = json.loads((out / "summary.json").read_text())["cells"]
    assert [c["n_uavs"] for c in summary] == [1, 1, 3, 3]
    md = (out / "summary.md").read_text()
    assert "| c00_n=1_loss=0 | 1 | 0.0 | 2/2 | 2/2 (100%) (1 UAV) |" in md
    assert "| c02_n=3_loss=0 | 3 | 0.0 | 2/2 | 0/2 (0%) |" in md
    assert ("One UAV: c00_n=1_loss=0, c01_n=1_loss=0.5 (its order is 1 by definition, one "
            "heading, so mu >= success_mu there says nothing about flocking)") in md


# --- review A (25 Dec): what an experiment file says, it does ------------------------------------
@pytest.mark.parametrize(("body", "message"), [
    # A1: the same scenario once resolved (a fault's defaults written out; 1 and [1])
    ('[grid]\nfaults = [[{at_s=20.0, kind="crash", target=1}], '
     '[{at_s=20, kind="crash", target=[1], duration_s=0.0}]]\n',
     "cell c01_faults=crash-20-0-1-"),
    ('[[variants]]\nname = "a"\n"network.loss" = 0.1\n[[variants]]\nname = "b"\n'
     '"network.loss" = 0.1\n', "cell c01_b: the same scenario as cell c00_a once resolved"),
    # A8: a [uvdar] key in a cell without UVDAR: the same run under two labels
    ('[grid]\n"uvdar.pixel_noise_px" = [1.0, 5.0]\n',
     "cell uvdar.pixel_noise_px=1: uvdar.pixel_noise_px would do nothing: sensing.mode = "
     "'exchange' has no UVDAR"),
])
def test_cells_that_would_repeat_one_run_are_refused(tmp_path: Path, body: str,
                                                     message: str) -> None:
    with pytest.raises(ConfigError) as e:
        spec.load(write(tmp_path, body))
    assert message in str(e.value), str(e.value)


def test_distinct_cells_and_uvdar_keys_in_uvdar_cells_still_load(tmp_path: Path) -> None:
    exp = spec.load(write(tmp_path, '[grid]\n"sensing.mode" = ["uvdar"]\n'
                                    '"uvdar.pixel_noise_px" = [1.0, 5.0]\n'))
    assert len(exp.cells) == 2
    # a random target and a fixed one that the scenario's seed draws alike are not the
    # same cell when another seed draws otherwise (seed 4: agent 0); with seeds 1-3 every
    # run draws agent 2, and the two cells would be the same three runs
    grid = ('[grid]\nfaults = [[{at_s=20.0, kind="crash", target="random"}], '
            '[{at_s=20.0, kind="crash", target=2}]]\n')
    assert len(spec.load(write(tmp_path, 'seeds = "1-4"\n' + grid)).cells) == 2
    with pytest.raises(ConfigError, match=r"cell c01_faults=crash-20-0-2-.*: the same scenario"):
        spec.load(write(tmp_path, 'seeds = "1-3"\n' + grid))


def test_an_error_of_the_scenario_file_is_the_files_not_an_overrides(tmp_path: Path) -> None:
    """A3: an out-of-range value in the scenario file was blamed on the first [grid] value
    or [experiment.set] key (or "[experiment.set]" in a file without one)."""
    bad = tmp_path / "bad.toml"
    bad.write_text(Path(SCENARIO).read_text().replace("rate_hz = 2.0", "rate_hz = 2.0\nloss = 1.5"))
    for body in ('[grid]\n"network.delay_s" = [0.0, 1.0]\n', '[experiment.set]\n"swarm.n" = 3\n', ""):
        (tmp_path / "e.toml").write_text(f'[experiment]\nscenario = "{bad}"\n' + body)
        with pytest.raises(ConfigError) as e:
            spec.load(tmp_path / "e.toml")
        assert str(e.value) == (f"experiment.scenario {bad}: network.loss: 1.5 is out of range; "
                                "accepted [0.0, 1.0]"), str(e.value)


def test_files_that_cannot_be_read_are_one_line_errors(tmp_path: Path) -> None:
    """A6: an experiment file that is a folder or not UTF-8, a scenario not UTF-8."""
    with pytest.raises(ConfigError, match=r"experiment file .*: cannot read it: Is a directory"):
        spec.load(tmp_path)
    (tmp_path / "g.toml").write_bytes(b"\xff\xfe")
    with pytest.raises(ConfigError, match=r"g.toml: not valid TOML: not UTF-8 text"):
        spec.load(tmp_path / "g.toml")
    for text, kind in (("[1]", "list"), ('"x"', "str")):  # C9: TypeError, ValueError
        (tmp_path / "sc.json").write_text(text)
        (tmp_path / "e.toml").write_text(f'[experiment]\nscenario = "{tmp_path / "sc.json"}"\n')
        with pytest.raises(ConfigError, match=rf"sc.json: not a valid scenario file: expected "
                                              rf"a JSON object of sections, got a JSON {kind}"):
            spec.load(tmp_path / "e.toml")
    (tmp_path / "sc.toml").write_bytes(b"\xff\xfe")
    (tmp_path / "e.toml").write_text(f'[experiment]\nscenario = "{tmp_path / "sc.toml"}"\n')
    with pytest.raises(ConfigError, match=r"sc.toml: not a valid scenario file: not UTF-8 text"):
        spec.load(tmp_path / "e.toml")


def test_texts_that_a_folder_name_would_make_alike_are_named_apart(tmp_path: Path) -> None:
    """A7: "x y" and "xy" (and "a/b", "ab") named two cells `name=xy`."""
    exp = spec.load(write(tmp_path, '[grid]\n"run.name" = ["x y", "xy", "a/b", "ab"]\n'))
    names = [c.name for c in exp.cells]
    assert names[1] == "c01_name=xy" and names[3] == "c03_name=ab", names
    assert names[0].startswith("c00_name=xy-") and names[2].startswith("c02_name=ab-"), names
    assert len({n.split("_", 1)[1] for n in names}) == 4


def test_a_cross_key_error_is_not_said_to_depend_on_the_seed(tmp_path: Path) -> None:
    """A9: a cell every seed refuses alike said "(refused with the scenario's seed 1 and
    with each of seeds 2-10 of the experiment too)", sending the user to the seeds."""
    with pytest.raises(ConfigError) as e:
        spec.load(write(tmp_path, '[grid]\n"sensing.mode" = ["exchange", "uvdar"]\n'
                                  '"network.loss" = [0.0, 0.5]\n'))
    assert "network.loss: 0.5 would do nothing" in str(e.value)
    assert "refused with the scenario's seed" not in str(e.value), str(e.value)


def test_one_run_gives_no_ci_and_a_cell_with_no_run_names_no_seed() -> None:
    """A4: one value gave the "CI" [x, x]; A5: a cell whose runs all failed said "seeds
    without success: none"."""
    d = describe([0.593], rng_for(0, "c", "m"))
    assert (d.n, d.median, d.ci_low, d.ci_high) == (1, 0.593, None, None)
    assert describe([0.5, 0.7], rng_for(0, "c", "m")).ci_low is not None
    cell = {"cell": "c00", "variant": None, "grid": {}, "runs": 2, "ok": 0, "failed": 2, "not_run": 0,
            "seeds_failed": [1, 2], "success_mu": 0.9,
            "success": 0, "success_rate": None, "seeds_no_success": [], "fidelity": {},
            "n_uavs": 4, "metrics": {"order_steady_state": describe([], rng_for(0, "c", "m"))
                                     .to_dict()}}
    one = {**cell, "cell": "c01", "ok": 1, "failed": 1, "success": 1, "success_rate": 1.0,
           "metrics": {"order_steady_state": d.to_dict()}}
    text = tables.summary_markdown([cell, one], {"name": "e"}, ["order_steady_state"], [], False)
    rows = [line for line in text.splitlines() if line.startswith("| c0")]
    assert rows[0].endswith("| - | - |"), rows[0]  # no metric, no seed to name
    assert rows[1].endswith("| 0.593 [0.593, 0.593] (one run: no CI) | none |"), rows[1]


def test_a_resume_on_a_damaged_header_is_a_one_line_error(tmp_path: Path) -> None:
    """A2: --resume on an OUT whose experiment.json is broken or not an object was a
    traceback."""
    exp_file = write(tmp_path, 'seeds = [1]\n')
    out = tmp_path / "out"
    out.mkdir()
    for text in ("{broken", "[1]"):
        (out / "experiment.json").write_text(text)
        with pytest.raises(ConfigError, match=r"--out .*: its experiment.json is not readable"):
            runner.run(runner.Options(file=exp_file, out=out, resume=True, engine="inprocess",
                                      show="quiet"))


def test_a_scheduler_is_checked_and_only_taken_with_dask() -> None:
    """A11 (a review: a local run recorded `--scheduler` as used; `--scheduler bogus` was a
    24-frame traceback after experiment.json was written)."""
    with pytest.raises(ConfigError, match=r"--scheduler: only with --executor dask"):
        executors.make_executor("local", 2, "tcp://h:8786", False)
    with pytest.raises(ConfigError, match=r"--scheduler: 'bogus' is not a Dask scheduler address"):
        executors.make_executor("dask", 2, "bogus", False)
    assert isinstance(executors.make_executor("dask", 2, "tcp://10.0.0.5:8786", False),
                      executors.DaskExecutor)


def test_the_tables_are_replaced_whole_or_not_at_all(tmp_path: Path, monkeypatch) -> None:
    """A review: results.csv and summary.md were written in place, and a kill while they
    were written left them cut until the next --resume."""
    target = tmp_path / "results.csv"
    target.write_text("the last whole table\n")
    real = Path.write_text

    def killed_half_way(self: Path, text: str, *a: object, **k: object) -> int:
        real(self, text[: len(text) // 2])
        raise KeyboardInterrupt  # as a kill there would leave it
    monkeypatch.setattr(Path, "write_text", killed_half_way)
    with pytest.raises(KeyboardInterrupt):
        runner._write_text(target, "a,new,table\n" * 100)
    monkeypatch.undo()
    assert target.read_text() == "the last whole table\n"
    runner._write_text(target, "a,new,table\n")
    assert target.read_text() == "a,new,table\n"
