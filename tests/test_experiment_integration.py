"""`swarmemu experiment` with real swarms: every run a real `swarmemu run` (its own router
on loopback, its MCAP read back into report.json); a real Dask scheduler and workers."""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, processes_with, swarmemu_cmd, wait_gone

from emulator.launcher import free_port

# whole experiments: generous, for a loaded machine (the resume test took 190 s at load 30)
pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]

# 2 cells x 2 seeds of 3 UAVs, 2 s hover + 20 s swarming, lockstep
TINY = f"""
[experiment]
scenario = "{ROOT / 'scenarios' / 'thesis_exchange.toml'}"
seeds = "1-2"
metrics = ["order_steady_state", "settling_time_s", "groups_final", "min_distance_m", "delivery_ratio"]
[experiment.set]
"swarm.n" = 3
"run.duration_s" = 20.0
"run.hover_s" = 2.0
[grid]
"network.loss" = [0.0, 0.5]
"""
METRIC_COLS = ["cell", "network.loss", "seed", "order_steady_state", "settling_time_s",
               "groups_final", "min_distance_m", "delivery_ratio", "status"]


def experiment(out: Path, exp_file: Path, *extra: str, timeout_s: float = 300.0
               ) -> subprocess.CompletedProcess[str]:
    try:
        return subprocess.run(swarmemu_cmd("experiment", str(exp_file), "--out", str(out), *extra),
                              cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    finally:
        assert wait_gone(str(out), 30.0) == []


def metric_columns(out: Path) -> list[dict[str, str]]:
    rows = csv.DictReader(io.StringIO((out / "results.csv").read_text()))
    return [{k: r[k] for k in METRIC_COLS} for r in rows]


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny experiment run once, start to end, 2 runs at a time."""
    d = tmp_path_factory.mktemp("straight")
    (d / "tiny.toml").write_text(TINY)
    proc = experiment(d / "out", d / "tiny.toml", "--jobs", "2")
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-2000:]
    return d / "out"


def test_every_cell_and_seed_runs_once_and_the_tables_are_written(straight: Path) -> None:
    rows = metric_columns(straight)
    assert [(r["cell"], r["seed"], r["status"]) for r in rows] == [
        ("c00_loss=0", "1", "ok"), ("c00_loss=0", "2", "ok"),
        ("c01_loss=0.5", "1", "ok"), ("c01_loss=0.5", "2", "ok")]
    for r in rows:  # each row is that run's own report
        report = json.loads((straight / "runs" / r["cell"] / r["seed"] / "report.json").read_text())
        assert report["seed"] == int(r["seed"]) and report["n_agents"] == 3
        assert report["completed"] is True and report["sim_duration_s"] == pytest.approx(22.0)
        assert float(r["order_steady_state"]) == report["order_steady_state"]
        assert (straight / "runs" / r["cell"] / r["seed"] / "run.mcap").stat().st_size > 100_000
    # the radio's loss is what the cell asked for
    assert float(rows[0]["delivery_ratio"]) == 1.0
    assert 0.4 < float(rows[2]["delivery_ratio"]) < 0.6
    header = json.loads((straight / "experiment.json").read_text())
    assert header["seeds"] == [1, 2] and header["n_runs"] == 4
    assert [c["grid"] for c in header["cells"]] == [{"network.loss": 0.0}, {"network.loss": 0.5}]
    assert header["cells"][1]["scenario"]["network"]["loss"] == 0.5
    assert header["started"] and header["finished"] and header["interrupted"] is False
    assert header["status"] == {"ok": 4, "failed": 0, "interrupted": 0, "pending": 0}
    summary = json.loads((straight / "summary.json").read_text())["cells"]
    assert [c["ok"] for c in summary] == [2, 2]
    assert "| c00_loss=0 | 0.0 | 2/2 |" in (straight / "summary.md").read_text()
    assert (straight / "plots" / "order_steady_state_vs_network.loss.png").stat().st_size > 5000


def test_interrupted_experiment_resumes_to_the_same_results(straight: Path, tmp_path: Path) -> None:
    """Ctrl-C after the first run: the swarm in flight (the second cell's seed 1: runs go
    seed-major) stops cleanly, nothing is left running; --resume keeps the finished run and
    gives the straight run's results.csv."""
    exp_file = tmp_path / "tiny.toml"
    exp_file.write_text(TINY)
    out = tmp_path / "out"
    proc = subprocess.Popen(swarmemu_cmd("experiment", str(exp_file), "--out", str(out), "--jobs", "1"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = out / "runs" / "c00_loss=0" / "1"
    try:
        deadline = time.monotonic() + 120
        while not (first / "outcome.json").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
            time.sleep(0.2)
        # the second run's swarm is up: launcher, router, recorder, netem, world, 3 agents
        while len(processes_with(str(out))) < 7:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr[-3000:]
    assert wait_gone(str(out), 20.0) == []
    header = json.loads((out / "experiment.json").read_text())
    assert header["interrupted"] is True
    assert header["status"]["ok"] == 1 and header["status"]["failed"] == 0
    assert "go on with --resume" in stdout
    # results.csv says of each run what its outcome.json says (a run the stop came before
    # was `pending` in the table and `interrupted` in its outcome)
    with (out / "results.csv").open() as f:
        table = {(r["cell"], r["seed"]): r["status"] for r in csv.DictReader(f)}
    outcomes = {(rd.parent.name, rd.name): json.loads((rd / "outcome.json").read_text())["status"]
                for rd in (out / "runs").glob("*/*") if (rd / "outcome.json").exists()}
    assert len(table) == 4 and set(outcomes) <= set(table)
    assert all(table[k] == v for k, v in outcomes.items()), (table, outcomes)
    assert list(table.values()).count("ok") == 1 and "interrupted" in table.values()
    done_mtime = (first / "report.json").stat().st_mtime_ns

    again = experiment(out, exp_file, "--jobs", "2")  # without --resume: refused
    assert again.returncode == 2 and "pass --resume" in again.stderr

    resumed = experiment(out, exp_file, "--jobs", "2", "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert (first / "report.json").stat().st_mtime_ns == done_mtime  # skipped, not re-run
    header = json.loads((out / "experiment.json").read_text())
    assert [s["to_run"] for s in header["sessions"]] == [4, 3]
    assert header["sessions"][1]["resumed"] == 1 and header["interrupted"] is False
    # lockstep: the same experiment gives the same metric columns, interrupted or not
    assert metric_columns(out) == metric_columns(straight)


def test_a_failed_run_is_recorded_and_the_rest_go_on(tmp_path: Path) -> None:
    """The first cell's run outlasts experiment.run_timeout_s (a realtime run of 60 s
    under a 20 s limit): it is stopped, recorded as failed with its error; the next cell
    still runs. (A grid spacing outside (d_des, D_p], this test's first failure, is
    refused at load now, with the whole experiment: tests/test_config.py.)"""
    exp_file = tmp_path / "fail.toml"
    exp_file.write_text(TINY.replace('seeds = "1-2"', 'seeds = [3]\nrun_timeout_s = 20')
                        .replace('"network.loss" = [0.0, 0.5]',
                                 '"run.clock" = ["realtime", "lockstep"]')
                        .replace('"run.duration_s" = 20.0', '"run.duration_s" = 60.0'))
    out = tmp_path / "out"
    proc = experiment(out, exp_file, "--jobs", "1")
    assert proc.returncode == 1, proc.stderr[-3000:]
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    assert [(r["run.clock"], r["status"]) for r in rows] == [("realtime", "failed"),
                                                              ("lockstep", "ok")]
    assert rows[0]["error"] == "timed out after 20 s (experiment.run_timeout_s)"
    assert rows[0]["order_steady_state"] == ""
    assert "timed out" in (out / "runs" / rows[0]["cell"] / "3" / "error.txt").read_text()
    assert float(rows[1]["order_steady_state"]) > 0
    summary = json.loads((out / "summary.json").read_text())["cells"]
    assert [(c["failed"], c["ok"]) for c in summary] == [(1, 0), (0, 1)]
    assert "1 failed" in proc.stdout


def test_dask_executor_gives_the_same_results(straight: Path, tmp_path: Path) -> None:
    """A real scheduler and two single-thread workers on loopback (one run each at a
    time); each run's files come back from its worker into OUT. The workers have a
    SWARMEMU_SET of their own, which their runs do not apply (a review: their runs flew
    it over the cell's scenario)."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    py = sys.executable
    procs = [subprocess.Popen([py, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen(
                [py, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                 "--no-dashboard", "--host", "127.0.0.1", "--no-nanny"], cwd=tmp_path,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                # this checkout's code on the workers (their cwd is not it), their runs too
                env={**os.environ, "SWARMEMU_SET": "swarm.n=5", "PYTHONPATH": str(ROOT)}))
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
        exp_file = tmp_path / "tiny.toml"
        exp_file.write_text(TINY.replace('seeds = "1-2"', "seeds = [1]"))
        out = tmp_path / "out"
        proc = experiment(out, exp_file, "--executor", "dask", "--scheduler", address)
        assert proc.returncode == 0, proc.stderr[-3000:]
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    assert metric_columns(out) == [r for r in metric_columns(straight) if r["seed"] == "1"]
    for cell, seed in (("c00_loss=0", 1), ("c01_loss=0.5", 1)):
        rd = out / "runs" / cell / str(seed)
        report = json.loads((rd / "report.json").read_text())
        assert report["completed"] is True and report["n_agents"] == 3
        assert (rd / "run.mcap").stat().st_size > 100_000 and (rd / "logs" / "world.log").exists()
        # the run's folder in OUT, not the worker's temporary one (a review)
        assert report["out_dir"] == str(rd)
        worker = json.loads((rd / "outcome.json").read_text())["worker"]
        assert "/swarmemu-task-" in worker and not Path(worker.split(":", 1)[1]).exists()
    assert json.loads((out / "experiment.json").read_text())["sessions"][0]["executor"] == "dask"


def test_runs_without_their_own_figures_give_the_same_results(straight: Path,
                                                              tmp_path: Path) -> None:
    """--no-run-figures: each run writes report.json and run.mcap but no order.png or
    trajectories.png (no matplotlib in it); the results are those of runs that drew them,
    whichever engine ran them (in-process here: lockstep gives the same runs); and a run's
    figures are drawn later from its log by `swarmemu report`."""
    (tmp_path / "tiny.toml").write_text(TINY)
    out = tmp_path / "out"
    proc = experiment(out, tmp_path / "tiny.toml", "--jobs", "2", "--engine", "inprocess",
                      "--no-run-figures")
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-2000:]
    assert metric_columns(out) == metric_columns(straight)
    for cell in ("c00_loss=0", "c01_loss=0.5"):
        for seed in ("1", "2"):
            run = out / "runs" / cell / seed
            assert (run / "report.json").is_file() and (run / "run.mcap").stat().st_size > 100_000
            assert not list(run.glob("*.png"))
            drew = straight / "runs" / cell / seed
            assert {p.name for p in drew.glob("*.png")} == {"order.png", "trajectories.png"}
            want = json.loads((drew / "report.json").read_text())["truth_digest"]
            assert json.loads((run / "report.json").read_text())["truth_digest"] == want
    header = json.loads((out / "experiment.json").read_text())
    assert header["sessions"][-1]["run_figures"] is False
    assert (out / "plots" / "order_steady_state_vs_network.loss.png").stat().st_size > 5000
    # drawn later, from the log
    run = out / "runs" / "c00_loss=0" / "1"
    later = subprocess.run(swarmemu_cmd("report", str(run / "run.mcap"), "--out",
                                        str(tmp_path / "later")),
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert later.returncode == 0, later.stderr[-2000:]
    assert (tmp_path / "later" / "order.png").stat().st_size > 5000
    assert (tmp_path / "later" / "trajectories.png").stat().st_size > 5000


def test_a_list_valued_grid_key_finishes_and_resumes(tmp_path: Path) -> None:
    """`[grid] "network.partitions" = [...]`: both runs completed, then the plots raised
    (a list is not hashable): no summary.md, no plot, "finished" null, and --resume met the
    same. Now the experiment ends with its tables and plots, and --resume finds it done."""
    exp_file = tmp_path / "partitions.toml"
    exp_file.write_text(f"""
[experiment]
scenario = "{ROOT / 'scenarios' / 'thesis_exchange.toml'}"
seeds = [1]
[experiment.set]
"run.duration_s" = 5
"run.hover_s" = 2
[grid]
"network.partitions" = [[[0, 1], [2, 3]], [[0, 1, 2], [3]]]
""")
    out = tmp_path / "out"
    proc = experiment(out, exp_file, "--engine", "inprocess", "--jobs", "1", "--quiet")
    assert proc.returncode == 0, proc.stderr[-3000:]
    # --quiet: no progress, the one final line its help promises (it printed nothing)
    assert proc.stdout.splitlines() == [
        f"swarmemu experiment: {exp_file.stem}: 2/2 runs ok, 0 failed; {out / 'summary.md'}"]
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "c00_partitions=0-1+2-3", "c01_partitions=0-1-2+3"]
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    assert [(r["network.partitions"], r["status"]) for r in rows] == [
        ("[[0,1],[2,3]]", "ok"), ("[[0,1,2],[3]]", "ok")]
    header = json.loads((out / "experiment.json").read_text())
    assert header["finished"] and header["status"]["ok"] == 2
    assert "| c01_partitions=0-1-2+3 | [[0,1,2],[3]] | 1/1 |" in (out / "summary.md").read_text()
    assert (out / "plots" / "order_steady_state_vs_network.partitions.png").stat().st_size > 5000
    again = experiment(out, exp_file, "--engine", "inprocess", "--resume")
    assert again.returncode == 0, again.stderr[-3000:]
    header = json.loads((out / "experiment.json").read_text())
    assert [(s["to_run"], s["resumed"]) for s in header["sessions"]] == [(2, 0), (0, 2)]
    assert header["finished"] and header["status"]["ok"] == 2


def test_a_second_experiment_on_a_running_ones_out_is_refused(tmp_path: Path) -> None:
    """Two experiments on one OUT (the second with --resume) each deleted the other's run
    folders and both crashed with no tables. Now OUT is locked for the whole experiment:
    the second is refused at once, with or without --resume, and the first ends as if alone."""
    exp_file = tmp_path / "tiny.toml"
    exp_file.write_text(TINY)
    out = tmp_path / "out"
    first = subprocess.Popen(swarmemu_cmd("experiment", str(exp_file), "--out", str(out), "--jobs", "1",
                                          "--engine", "inprocess", "--seeds", "1-1"),
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "runs").is_dir():  # planned, header written, the first run started
            assert first.poll() is None and time.monotonic() < deadline, first.communicate()[1][-2000:]
            time.sleep(0.1)
        for extra in (["--resume"], []):
            t0 = time.monotonic()
            second = subprocess.run(swarmemu_cmd("experiment", str(exp_file), "--out", str(out),
                                                 "--engine", "inprocess", *extra),
                                    cwd=ROOT, capture_output=True, text=True, timeout=120)
            assert second.returncode == 2, second.stderr[-3000:]
            assert second.stderr == (f"swarmemu experiment: error: --out {out}: another experiment "
                                     f"is running on it (PID {first.pid}); wait for it to end, or "
                                     "choose another --out\n")
            assert second.stdout == "" and time.monotonic() - t0 < 60
            assert first.poll() is None  # refused while the first still runs
        stdout, stderr = first.communicate(timeout=600)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, stderr[-3000:]
    assert wait_gone(str(out), 30.0) == []
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    assert [(r["cell"], r["seed"], r["status"]) for r in rows] == [
        ("c00_loss=0", "1", "ok"), ("c01_loss=0.5", "1", "ok")]
    header = json.loads((out / "experiment.json").read_text())
    assert len(header["sessions"]) == 1 and header["status"]["ok"] == 2
    assert "2/2 runs ok, 0 failed" in stdout


def test_a_random_fault_target_in_the_grid_is_each_runs_own_in_results(tmp_path: Path) -> None:
    """A review: with `[grid] faults = [[{..., target = "random"}]]` every row of
    results.csv, the cell's name and summary.md showed the base seed's draw (agent 2),
    while seed 4's run froze agent 0. Now the cell shows "random" and each row the target
    its run drew (its scenario.json)."""
    exp_file = tmp_path / "random.toml"
    exp_file.write_text(f"""
[experiment]
scenario = "{ROOT / 'scenarios' / 'thesis_exchange.toml'}"
seeds = [1, 4, 5]
[experiment.set]
"run.duration_s" = 4
"run.hover_s" = 2
[grid]
faults = [[], [{{at_s = 3.0, kind = "freeze", target = "random", duration_s = 1.0}}]]
""")
    out = tmp_path / "out"
    proc = experiment(out, exp_file, "--engine", "inprocess", "--jobs", "1", "--quiet")
    assert proc.returncode == 0, proc.stderr[-3000:]
    cells = sorted(p.name for p in (out / "runs").iterdir())
    assert cells[0] == "c00_faults=none" and cells[1].startswith("c01_faults=freeze-3-1-random-")
    rows = [r for r in csv.DictReader(io.StringIO((out / "results.csv").read_text()))
            if r["cell"] == cells[1]]
    drawn = {}
    for r in rows:
        ran = json.loads((out / "runs" / cells[1] / r["seed"] / "scenario.json").read_text())
        assert json.loads(r["faults"]) == ran["faults"], r["seed"]
        drawn[r["seed"]] = ran["faults"][0]["target"]
    assert len(drawn) == 3 and len({tuple(t) for t in drawn.values()}) > 1, drawn
    summary = json.loads((out / "summary.json").read_text())["cells"][1]
    assert summary["grid"]["faults"][0]["target"] == "random"


def test_a_grid_value_inserted_first_runs_only_its_own_cell_on_resume(straight: Path,
                                                                        tmp_path: Path) -> None:
    """A review: a grid value put before the others renumbered every cell, and --resume ran
    all 6 runs again (the 4 finished ones had the same scenarios under their old folders).
    Now the 4 are moved to their new cells, only the new cell's 2 run, and the old cells'
    rows and summaries (bootstrap CIs included) are the straight experiment's."""
    import shutil

    out = tmp_path / "out"
    shutil.copytree(straight, out)
    exp_file = tmp_path / "tiny.toml"  # the same experiment (name), edited
    exp_file.write_text(TINY.replace('[0.0, 0.5]', '[0.25, 0.0, 0.5]'))
    proc = experiment(out, exp_file, "--resume", "--jobs", "2", "--engine", "inprocess")
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-2000:]
    assert ("tiny (4 resumed, 4 moved from another cell's folder): 2 runs to do"
            in proc.stdout), proc.stdout
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "c00_loss=0.25", "c01_loss=0", "c02_loss=0.5"]
    header = json.loads((out / "experiment.json").read_text())
    assert (header["sessions"][-1]["to_run"], header["sessions"][-1]["moved"]) == (2, 4)
    moved = out / "runs" / "c01_loss=0" / "2"
    assert json.loads((moved / "outcome.json").read_text())["moved_from"] == "runs/c00_loss=0/2"
    assert json.loads((moved / "report.json").read_text())["out_dir"] == str(moved)

    def by_loss(folder: Path) -> dict[str, list[dict[str, str]]]:
        rows: dict[str, list[dict[str, str]]] = {}
        for r in metric_columns(folder):
            rows.setdefault(r.pop("network.loss"), []).append({k: v for k, v in r.items() if k != "cell"})
        return rows

    before, after = by_loss(straight), by_loss(out)
    assert set(after) == {"0.25", "0.0", "0.5"}
    assert {k: after[k] for k in before} == before
    summ = {json.dumps(c["grid"]): c["metrics"] for c in
            json.loads((straight / "summary.json").read_text())["cells"]}
    summ2 = {json.dumps(c["grid"]): c["metrics"] for c in
             json.loads((out / "summary.json").read_text())["cells"]}
    assert {k: summ2[k] for k in summ} == summ


def test_a_seed_refused_at_its_start_fails_alone(tmp_path: Path) -> None:
    """A review: an obstacle clear of the scenario's own seed's starts but not of seed 2's
    ended the whole experiment before any run (exit 2, the error naming no cell or seed).
    That seed's runs are recorded failed, naming cell and seed; seeds 1 and 3 run."""
    exp_file = tmp_path / "obst.toml"
    exp_file.write_text(TINY.replace('seeds = "1-2"', 'seeds = "1-3"')
                        .replace('"run.duration_s" = 20.0', '"run.duration_s" = 6.0\n'
                                 '"world.obstacles" = [{ circle = [-1.97, -2.52, 0.05] }]'))
    out = tmp_path / "out"
    proc = experiment(out, exp_file, "--jobs", "2", "--engine", "inprocess")
    assert proc.returncode == 1, proc.stderr[-3000:]
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    assert [(r["seed"], r["status"]) for r in rows] == [("1", "ok"), ("2", "failed"), ("3", "ok")] * 2
    for r in rows[1::3]:
        assert r["error"].startswith(f"cell {r['cell']} seed 2: refused at its start: "
                                     "world.obstacles[0]: UAV 0 would start inside it"), r["error"]
        assert (out / "runs" / r["cell"] / "2" / "error.txt").read_text().strip() == r["error"]
    assert all(r["fidelity"] == "ok" and float(r["order_steady_state"]) > 0 for r in rows[::3] + rows[2::3])
    assert "4/6 runs ok, 2 failed;" in proc.stdout
