"""Dashboard: snapshot building, pure rendering on a fixed-size console, the Zenoh feed,
and the live screen in a real pseudo-terminal (stdlib pty, rendered by pyte)."""

from __future__ import annotations

import io
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rich.console import Console

from conftest import stop_group

from dashboard.app import Feed, MessageBuffer, status_line
from dashboard.render import (
    DEAD_GLYPH,
    HEADING_GLYPHS,
    AgentTable,
    MapProjection,
    SwarmMap,
    heading_glyph,
    render,
)
from dashboard.snapshot import EVENTS_KEPT, Obstacle, Snapshot, SnapshotBuilder
from emulator.metrics import settling_time, steady_state
from emulator.protocol import Clock, Event, NetemStats, Ref, Summary, Truth, Uvdar

ROOT = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT = 120, 40


# -- helpers -----------------------------------------------------------------------------


def clock(t: float, n: int, alive: int | None = None, k: int | None = None) -> Clock:
    return Clock(k=round(t * 10) if k is None else k, t=t, mode="lockstep", frame_s=0.1,
                 wall_s=t / 4, rtf=4.0, overruns=0, expected=n,
                 alive=n if alive is None else alive, duration_s=250.0)


def grid_xy(n: int, spacing_m: float = 6.0) -> list[tuple[float, float]]:
    side = math.ceil(math.sqrt(n))
    return [(spacing_m * (i % side), spacing_m * (i // side)) for i in range(n)]


def truth(t: float, xy: list[tuple[float, float]], yaw: list[float], *, phase: str = "swarming",
          alive: tuple[int, ...] | None = None, speed_mps: float = 0.3) -> Truth:
    n = len(xy)
    ids = tuple(range(n))
    return Truth(k=round(t * 10), t=t, ids=ids, x=tuple(p[0] for p in xy),
                 y=tuple(p[1] for p in xy), z=(2.5,) * n, yaw=tuple(yaw),
                 vx=tuple(speed_mps * math.cos(h) for h in yaw),
                 vy=tuple(speed_mps * math.sin(h) for h in yaw), phase=phase,
                 alive=ids if alive is None else alive)


def ref(t: float, i: int, *, state: str = "swarming", neighbours: int = 3,
        input_age_s: float = 0.2, invalid: int = 0) -> Ref:
    return Ref(k=round(t * 10), t=t, id=i, x=0.0, y=0.0, z=2.5, yaw=0.0, state=state,
               neighbours=neighbours, input_age_s=input_age_s, invalid=invalid)


def flock(n: int, *, yaw_rad: float = 0.5, t_end_s: float = 30.0, spacing_m: float = 6.0,
          **builder_args: object) -> SnapshotBuilder:
    """A builder fed an ordered flock: n UAVs on a grid, all with the same heading."""
    b = SnapshotBuilder("r1", **builder_args)  # type: ignore[arg-type]
    xy = grid_xy(n, spacing_m)
    for k in range(round(t_end_s * 10) + 1):
        t = k / 10
        b.ingest(clock(t, n))
        b.ingest(truth(t, xy, [yaw_rad] * n))
        for i in range(n):
            b.ingest(ref(t, i))
    return b


def screen(s: Snapshot, show_links: bool = True) -> str:
    console = Console(record=True, width=WIDTH, height=HEIGHT, color_system=None,
                      file=io.StringIO())
    console.print(render(s, (WIDTH, HEIGHT), show_links))
    return console.export_text()


def agent_rows(text: str) -> dict[int, str]:
    """Agent-table rows: id -> the row's text (the table is the right-hand panel)."""
    rows = {}
    for line in text.splitlines():
        m = re.search(r"││(\d+) +(\S+)", line)
        if m:
            rows[int(m.group(1))] = m.group(2)
    return rows


def glyphs(text: str) -> int:
    """Heading arrows drawn (the scale bar's north mark 'N↑' is not a UAV)."""
    return sum(text.count(g) for g in HEADING_GLYPHS) - text.count("N↑")


# -- rendering: the four screens of the issue --------------------------------------------


def test_ordered_flock_screen() -> None:
    s = flock(4).snapshot()
    text = screen(s)
    assert agent_rows(text) == {0: "swarming", 1: "swarming", 2: "swarming", 3: "swarming"}
    assert "agents (4)" in text
    assert "psi 1.00" in text and "mu 1.00" in text and "t* 0 s" in text
    assert "run r1 · lockstep · t 30.0 / 250.0 s · RTF 4.00× · agents 4/4 alive" in text
    # heading 0.5 rad (29 deg) -> north-east arrow, one per UAV, in the map only
    assert text.count("↗") == 4 and glyphs(text) == 4
    assert "  29 " in text  # heading column in degrees
    assert s.psi_now == pytest.approx(1.0) and len(s.psi_series) == 31


def test_virtual_heading_psi_is_over_the_directions_of_travel() -> None:
    """With ``order_of_motion`` (flocking.virtual_heading) the dashboard's psi is the
    report's: over where the UAVs move, not their held yaws."""
    xy = grid_xy(2)
    held = [0.0, math.pi]  # bodies facing apart
    for of_motion, expected in ((False, 0.0), (True, 1.0)):
        b = SnapshotBuilder("r1", order_of_motion=of_motion)
        for k in range(21):
            t = k / 10
            f = truth(t, xy, held)
            b.ingest(clock(t, 2))
            b.ingest(Truth(k=f.k, t=t, ids=f.ids, x=f.x, y=f.y, z=f.z, yaw=f.yaw,
                           vx=(0.3, 0.3), vy=(0.1, 0.1), phase="swarming", alive=f.ids))
        s = b.snapshot()
        assert s.psi_now == pytest.approx(expected, abs=1e-12)
        assert s.psi_series == pytest.approx([expected] * 3, abs=1e-12)


def test_dead_agent_marked_in_table_map_and_events() -> None:
    b = flock(4)
    b.ingest_liveliness(2, alive=False)
    text = screen(b.snapshot())
    rows = agent_rows(text)
    assert rows[2] == "LOST" and [rows[i] for i in (0, 1, 3)] == ["swarming"] * 3
    assert "lost      #2 liveliness token gone" in text
    assert "agents 3/4 alive" in text
    assert text.count(DEAD_GLYPH) == 1 and glyphs(text) == 3
    # problem agents first, so truncation can never hide the dead one
    first_row = next(line for line in text.splitlines() if re.search(r"││\d+ ", line))
    assert re.search(r"││2 +LOST", first_row)


def test_empty_swarm_screen() -> None:
    text = screen(SnapshotBuilder("r1").snapshot())
    assert text.count("no agents") == 2  # map and table
    assert "agents (0)" in text and "no events yet" in text and "no netem stats yet" in text
    assert "psi —" in text
    waiting = screen(SnapshotBuilder(None).snapshot())
    assert "waiting for a run to publish swarm/*/clock" in waiting


def test_hundred_agents_table_truncates_and_map_holds_all() -> None:
    s = flock(100, t_end_s=3.0).snapshot()
    text = screen(s, show_links=False)
    rows = agent_rows(text)
    m = re.search(r"… (\d+) more \((\d+) alive, 0 lost\)", text)
    assert m is not None
    assert len(rows) + int(m.group(1)) == 100 and int(m.group(2)) == int(m.group(1))
    assert sorted(rows) == list(range(len(rows))) and len(rows) >= 15
    assert "agents (100)" in text and "map · 100 UAVs · links off" in text
    # a 10 x 10 grid 6 m apart: every UAV gets its own cell inside the map
    assert glyphs(text) == 100
    assert re.search(r"├─+┤ \d+ m", text)


def test_all_uavs_stay_inside_a_small_map() -> None:
    # 100 UAVs on a 54 m grid in a 30 x 10 map: overlap is allowed, clipping is not
    s = flock(100, t_end_s=0.0).snapshot()
    grid, proj, hidden = SwarmMap(s, show_links=False).layout_grid(30, 10)
    drawn = sum(1 for row in grid for ch, _ in row if ch in HEADING_GLYPHS)
    assert drawn + hidden == 100 and drawn > 0
    assert all(proj.inside(*proj.cell(a.x_m, a.y_m)) for a in s.agents)  # type: ignore[arg-type]


@given(st.lists(st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)), min_size=1,
                max_size=50),
       st.integers(2, 200), st.integers(2, 60))
def test_projection_keeps_every_point_inside(xy: list[tuple[float, float]], cols: int,
                                             rows: int) -> None:
    proj = MapProjection(xy, cols, rows)
    assert all(proj.inside(*proj.cell(x, y)) for x, y in xy)


def test_links_drawn_only_when_shown() -> None:
    s = flock(4, d_p_m=10.8).snapshot()  # 2 x 2 grid, 6 m apart: all 6 pairs within D_p
    assert s.links_source == "range" and len(s.links) == 6
    with_links, without = screen(s, True), screen(s, False)
    assert "6 links: D_p ≤ 10.8 m" in with_links and "links off" in without
    assert with_links.count("·") > without.count("·") + 20


def test_obstacles_and_scale_bar() -> None:
    s = flock(4, obstacles=[Obstacle.from_config({"circle": [3.0, 3.0, 1.0]})]).snapshot()
    text = screen(s)
    assert "░" in text
    m = re.search(r"├(─+)┤ (\d+) m {3}1 col = ([\d.]+) m", text)
    assert m is not None
    bar_cols = len(m.group(1)) + 2
    assert bar_cols * float(m.group(3)) == pytest.approx(float(m.group(2)), rel=0.15)


def test_a_wall_thinner_than_a_map_cell_is_drawn() -> None:
    """A polygon obstacle 0.1 m thick, far thinner than a map column: the pad by which
    the map shades a cell an obstacle touches did not apply to polygons, and the wall was
    not drawn at all; a circle of the same width was."""
    wall = Obstacle.from_config({"polygon": [[-2.0, 3.0], [8.0, 3.0], [8.0, 3.1], [-2.0, 3.1]]})
    assert wall.contains(0.0, 3.05) and not wall.contains(0.0, 3.3)
    assert wall.contains(0.0, 3.3, pad_m=0.25) and not wall.contains(0.0, 3.4, pad_m=0.25)
    assert wall.contains(8.2, 3.05, pad_m=0.25) and not wall.contains(8.3, 3.05, pad_m=0.25)
    s = flock(4, obstacles=[wall]).snapshot()
    text = screen(s)
    rows = [line for line in text.splitlines() if "░" in line]
    assert len(rows) in (1, 2), text  # the 0.1 m wall: a row of cells, or two it straddles
    assert max(line.count("░") for line in rows) >= 10, text


def test_the_cells_an_obstacle_touches_are_found_row_by_row() -> None:
    """Review D4: shading tested every cell of an obstacle's box at three points against
    every edge: a 500-point polygon on a large map cost 1-2 s of CPU a frame. Found by
    rows now; the same cells a per-cell test gives: every cell whose centre the obstacle
    covers, none farther than a cell from it."""
    from dashboard.render import MapProjection, obstacle_cells

    star = [[(40 if i % 2 == 0 else 25) * math.cos(2 * math.pi * i / 500),
             (40 if i % 2 == 0 else 25) * math.sin(2 * math.pi * i / 500)] for i in range(500)]
    for raw in ({"polygon": star}, {"circle": [3.0, -2.0, 7.5]},
                {"polygon": [[0, 0], [20, 0], [20, 0.05], [0, 0.05]]}):
        o = Obstacle.from_config(raw)
        proj = MapProjection([(-45.0, -45.0), (45.0, 45.0)], 160, 45)
        cells = obstacle_cells(o, proj)
        inside = {(c, r) for r in range(45) for c in range(160) if o.contains(*proj.world(c, r))}
        assert inside <= cells, len(inside - cells)
        reach = proj.m_per_row  # a cell's centre is at most half a row, half a column away
        assert all(o.contains(*proj.world(c, r), pad_m=reach) for c, r in cells)
        assert cells, raw  # (the 5 cm wall too: its outline's cells)


@pytest.mark.parametrize(("yaw", "glyph"), [
    (0.0, "→"), (math.pi / 4, "↗"), (math.pi / 2, "↑"), (3 * math.pi / 4, "↖"),
    (math.pi, "←"), (-3 * math.pi / 4, "↙"), (-math.pi / 2, "↓"), (-math.pi / 4, "↘"),
    (2 * math.pi + 0.1, "→"), (0.39, "→"), (0.40, "↗"),
])
def test_heading_glyph(yaw: float, glyph: str) -> None:
    assert heading_glyph(yaw) == glyph


def test_agent_table_rows_fit() -> None:
    assert AgentTable.rows_that_fit(height=23, n_agents=4) == 4
    assert AgentTable.rows_that_fit(height=23, n_agents=21) == 21
    assert AgentTable.rows_that_fit(height=23, n_agents=22) == 20  # 20 rows + '… 2 more'


def test_small_terminals_render() -> None:
    s = flock(10).snapshot()
    for width, height in ((80, 24), (60, 15), (200, 60)):
        console = Console(record=True, width=width, height=height, color_system=None,
                          file=io.StringIO())
        console.print(render(s, (width, height), True))
        lines = console.export_text().splitlines()
        assert len(lines) == height and "run r1" in lines[1]


# -- the snapshot builder ----------------------------------------------------------------


def test_psi_series_mu_and_settling_time() -> None:
    b = SnapshotBuilder("r1")
    xy = grid_xy(4)
    b.ingest(truth(0.0, xy, [0.0] * 4, phase="hover"))
    assert b.snapshot().psi_series == () and b.snapshot().psi_now is None
    disordered = [0.0, math.pi / 2, math.pi, -math.pi / 2]  # psi 0
    for k in range(10, 251):  # swarming from t=1.0 s to t=25.0 s, aligned from t=11 s
        t = k / 10
        b.ingest(truth(t, xy, disordered if t < 11.0 else [0.3] * 4))
    s = b.snapshot()
    assert len(s.psi_series) == 25  # samples at 0, 1, ..., 24 s after the start
    assert s.psi_series[:10] == pytest.approx([0.0] * 10, abs=1e-12)
    assert s.psi_series[10:] == pytest.approx([1.0] * 15)
    assert s.mu == pytest.approx(steady_state(list(s.psi_series)))
    assert s.mu == pytest.approx(15 / 25)
    assert s.t_star_s == settling_time(list(s.psi_series), s.mu) == 10.0


def test_late_truth_frame_is_ignored() -> None:
    b = SnapshotBuilder("r1")
    b.ingest(truth(5.0, [(1.0, 2.0)], [0.0]))
    b.ingest(truth(4.0, [(9.0, 9.0)], [0.0]))
    assert b.snapshot().agents[0].x_m == 1.0


def test_truth_alive_marks_dead_once_and_world_event_is_not_duplicated() -> None:
    b = SnapshotBuilder("r1")
    xy = grid_xy(3)
    b.ingest(truth(1.0, xy, [0.0] * 3))
    b.ingest(truth(1.1, xy, [0.0] * 3, alive=(0, 2)))
    b.ingest(truth(1.2, xy, [0.0] * 3, alive=(0, 2)))
    b.ingest_liveliness(1, alive=False)
    s = b.snapshot()
    assert [a.alive for a in s.agents] == [True, False, True]
    assert [(e.kind, e.id, e.local) for e in s.events] == [("lost", 1, True)]
    # a world 'lost' event first: the dashboard adds none of its own
    b2 = SnapshotBuilder("r1")
    b2.ingest(Event(t=2.0, kind="lost", id=0, text="frozen (barrier timeout)"))
    b2.ingest_liveliness(0, alive=False)
    assert [(e.kind, e.text) for e in b2.snapshot().events] == [
        ("lost", "frozen (barrier timeout)")]
    b2.ingest_liveliness(0, alive=True)  # restarted
    assert b2.snapshot().agents[0].alive


def _end_of_run(b: SnapshotBuilder, n: int, t: float = 30.1,
                lost: tuple[int, ...] = ()) -> None:
    """The world's last frame (phase stopped, the world asks no answer) and its summary."""
    b.ingest(clock(t, n, alive=n - len(lost)))
    b.ingest(truth(t, grid_xy(n), [0.5] * n, phase="stopped",
                   alive=tuple(i for i in range(n) if i not in lost)))
    b.ingest(Summary(t=t, wall_s=t / 4, frames=round(t * 10) + 1, lost=lost,
                     lost_why=("crash fault",) * len(lost), invalid=0, contacts=0,
                     completed=True))


def test_agents_the_summary_calls_lost_are_lost_even_unseen_dying() -> None:
    """A dashboard attached late never saw agent 3's death (nor agent 3): the summary's
    ``lost`` list still marks it, with the world's reason; the others stay alive."""
    b = SnapshotBuilder("r1")
    for k in range(11):  # attached after agent 3 was dropped: the truth lists 0..2
        t = 20.0 + k / 10
        b.ingest(clock(t, 3))
        b.ingest(truth(t, grid_xy(3), [0.5] * 3))
        for i in range(3):
            b.ingest(ref(t, i))
    assert [a.id for a in b.snapshot().agents if not a.alive] == []
    b.ingest(Summary(t=21.0, wall_s=5.0, frames=211, lost=(3,), lost_why=("frozen",),
                     invalid=0, contacts=0, completed=True))
    s = b.snapshot()
    assert {a.id: a.alive for a in s.agents} == {0: True, 1: True, 2: True, 3: False}
    lost_events = [e for e in s.events if e.kind == "lost"]
    assert [(e.id, e.text, e.local) for e in lost_events] == [(3, "frozen", True)]


def test_a_uav_the_truth_no_longer_lists_is_drawn_dead_where_it_was_last() -> None:
    """A crashed or killed UAV leaves the world's truth: its red cross stays at the last
    position a frame every reader takes (a psi sample) gave, not nowhere."""
    b = SnapshotBuilder("r1")
    xy = [(0.0, 0.0), (6.0, 0.0), (0.0, 6.0)]
    for k in range(31):
        t = k / 10
        b.ingest(clock(t, 3))
        xy[1] = (6.0 + 0.1 * k, 0.0)  # UAV 1 moves along x
        b.ingest(truth(t, xy, [0.0] * 3))
    for k in range(31, 41):  # UAV 1 is gone from the truth and from the barrier
        t = k / 10
        b.ingest(clock(t, 3, alive=2))
        f = truth(t, [xy[0], xy[2]], [0.0, 0.0], alive=(0, 1))
        b.ingest(Truth(k=f.k, t=t, ids=(0, 2), x=f.x, y=f.y, z=f.z, yaw=f.yaw, vx=f.vx,
                       vy=f.vy, phase="swarming", alive=(0, 2)))
    b.ingest_liveliness(1, alive=False)
    s = b.snapshot()
    dead = {a.id: a for a in s.agents if not a.alive}
    assert list(dead) == [1]
    assert (dead[1].x_m, dead[1].y_m) == pytest.approx((9.0, 0.0))  # the sample at t = 3 s
    text = screen(s)
    assert text.count(DEAD_GLYPH) == 1 and glyphs(text) == 2


def test_a_view_attached_while_the_uavs_swarm_says_its_order_is_partial() -> None:
    """Attached at t = 20 s of swarming, the view's psi series, mu and t* are of what it
    saw, not the report's: the screen and the status line say since when."""
    late = SnapshotBuilder("r1")
    for k in range(200, 231):
        t = k / 10
        late.ingest(clock(t, 4))
        late.ingest(truth(t, grid_xy(4), [0.5] * 4))
    s = late.snapshot()
    assert s.order_since_s == 20.0 and s.mu == pytest.approx(1.0)
    assert "(since t 20.0 s)" in screen(s)
    assert "order_since=20.0s" in status_line(s)
    whole = flock(4, t_end_s=3.0).snapshot()  # from the run's first frame
    assert whole.order_since_s is None and "order_since" not in status_line(whole)
    hover_first = SnapshotBuilder("r1")
    for k in range(50, 71):  # attached during hover: it sees swarming start
        t = k / 10
        hover_first.ingest(clock(t, 4))
        hover_first.ingest(truth(t, grid_xy(4), [0.5] * 4,
                                 phase="hover" if t < 6.0 else "swarming"))
    assert hover_first.snapshot().order_since_s is None


def test_joins_show_even_when_the_worlds_came_before_the_view() -> None:
    """The dashboard `swarmemu run` starts may subscribe after the world told the joins:
    an agent's token appearing is a join of the dashboard's own until the world's comes
    (which replaces it); a restarted agent's token coming back is no second join."""
    b = SnapshotBuilder("r1")
    b.ingest(clock(0.0, 2))
    b.ingest_liveliness(0, alive=True)
    b.ingest_liveliness(1, alive=True)
    joins = [(e.id, e.local) for e in b.snapshot().events if e.kind == "join"]
    assert sorted(joins) == [(0, True), (1, True)]
    b.ingest(Event(t=0.0, kind="join", id=0, text="agent 0 joined"))
    joins = [(e.id, e.local) for e in b.snapshot().events if e.kind == "join"]
    assert sorted(joins) == [(0, False), (1, True)]
    b.ingest_liveliness(1, alive=False)  # restarted
    b.ingest_liveliness(1, alive=True)
    assert sorted((e.id, e.local) for e in b.snapshot().events if e.kind == "join") == [
        (0, False), (1, True)]


def test_agents_leaving_after_the_summary_are_not_lost() -> None:
    # a normal run: the agents' processes exit once the summary is in, their tokens go
    b = flock(4)
    _end_of_run(b, 4)
    for i in range(4):
        b.ingest_liveliness(i, alive=False)
    s = b.snapshot()
    assert s.finished and s.dead == () and s.alive == 4
    assert [a.alive for a in s.agents] == [True] * 4
    assert not any(e.kind == "lost" for e in s.events)
    assert status_line(s) == ("run r1 lockstep t=30.1/250.0s rtf=4.00 agents=4/4 "
                              "phase=stopped mu=1.00 t*=0s invalid=0 finished")


def test_agents_leaving_in_the_last_frame_before_the_summary_are_not_lost() -> None:
    # the world's last frame is in (phase stopped): it asks nobody for an answer any more
    b = flock(3)
    b.ingest(truth(30.1, grid_xy(3), [0.5] * 3, phase="stopped"))
    b.ingest_liveliness(1, alive=False)
    s = b.snapshot()
    assert not s.finished and s.dead == () and s.events == ()


def test_tokens_taken_before_the_summary_of_the_same_poll_are_not_lost() -> None:
    # the live feed takes liveliness changes (ordered) before the summary (newest per key)
    # of one poll, and a token can overtake the summary: the summary has the last word
    b = flock(4)
    b.ingest(clock(30.0, 4))
    for i in (2, 0):
        b.ingest_liveliness(i, alive=False)
    assert [a.id for a in b.snapshot().dead] == [0, 2]  # what it knew then
    _end_of_run(b, 4)
    s = b.snapshot()
    assert s.dead == () and s.alive == 4
    assert not any(e.kind == "lost" for e in s.events)


def test_a_death_mid_run_stays_lost_at_the_end() -> None:
    # agent 1 killed mid-run: its token goes, the world reports it lost and drops it from
    # the barrier; the others leave after the summary, which lists 1 as lost
    b = flock(4, t_end_s=10.0)
    b.ingest(Event(t=10.0, kind="lost", id=1, text="agent 1 lost (crash fault 0)"))
    b.ingest_liveliness(1, alive=False)
    xy = grid_xy(4)
    b.ingest(clock(10.1, 4, alive=3))
    b.ingest(truth(10.1, xy, [0.5] * 4, alive=(0, 2, 3)))
    _end_of_run(b, 4, t=20.0, lost=(1,))
    for i in (0, 2, 3):
        b.ingest_liveliness(i, alive=False)
    s = b.snapshot()
    assert [a.id for a in s.dead] == [1] and s.alive == 3
    assert [(e.kind, e.id, e.local) for e in s.events if e.kind == "lost"] == [
        ("lost", 1, False)]
    assert "agents=3/4 lost=1 phase=stopped" in status_line(s)
    # its token went before the world's event came (the launcher kills a crashed agent
    # as the world announces the fault): the world's event replaces the dashboard's own
    b3 = flock(4, t_end_s=10.0)
    b3.ingest_liveliness(1, alive=False)
    b3.ingest(Event(t=10.0, kind="lost", id=1, text="agent 1 lost (crash fault 0)"))
    _end_of_run(b3, 4, t=20.0, lost=(1,))
    s3 = b3.snapshot()
    assert [a.id for a in s3.dead] == [1]
    assert [(e.kind, e.id, e.local) for e in s3.events] == [("lost", 1, False)]
    # the truth that no longer lists it as alive taken before the world's fault and lost
    # events (the live feed's subscribers are threads of their own): the same
    b4 = flock(4, t_end_s=10.0)
    b4.ingest(truth(10.1, grid_xy(4), [0.5] * 4, alive=(0, 2, 3)))
    assert [(e.id, e.text) for e in b4.snapshot().events] == [
        (1, "no longer alive in the world's truth")]
    b4.ingest(Event(t=10.1, kind="fault", id=1, text="fault 0: crash"))
    b4.ingest(Event(t=10.1, kind="lost", id=1, text="agent 1 lost (crash fault 0)"))
    assert [(e.kind, e.id, e.local) for e in b4.snapshot().events if e.kind == "lost"] == [
        ("lost", 1, False)]
    # known only from its token (the world's event not heard, e.g. attached late):
    # the summary lists it lost, so it stays lost with the dashboard's own event
    b2 = flock(4, t_end_s=10.0)
    b2.ingest_liveliness(3, alive=False)
    _end_of_run(b2, 4, t=20.0, lost=(3,))
    for i in (0, 1, 2):
        b2.ingest_liveliness(i, alive=False)
    s2 = b2.snapshot()
    assert [a.id for a in s2.dead] == [3]
    assert [(e.kind, e.id, e.text) for e in s2.events if e.kind == "lost"] == [
        ("lost", 3, "liveliness token gone")]


def test_events_newest_first_and_bounded() -> None:
    b = SnapshotBuilder("r1")
    for i in range(EVENTS_KEPT + 50):
        b.ingest(Event(t=float(i), kind="info", id=-1, text=f"e{i}"))
    events = b.snapshot().events
    assert len(events) == EVENTS_KEPT
    assert events[0].text == f"e{EVENTS_KEPT + 49}" and events[-1].text == "e50"


def test_faults_set_and_cleared_by_events() -> None:
    b = flock(2, t_end_s=1.0)
    b.ingest(Event(t=1.0, kind="fault", id=1, text="gnss bias 2 m"))
    b.ingest(Event(t=1.0, kind="fault", id=1, text="uvdar blackout"))
    assert b.snapshot().agents[1].faults == ("gnss bias 2 m", "uvdar blackout")
    assert "+1 gnss bias 2 m" in screen(b.snapshot())  # how many more, and the first
    # a long first text is cut, the count is not (a review: it was cut first)
    long = flock(2, t_end_s=1.0)
    long.ingest(Event(t=1.0, kind="fault", id=1, text="fault 9: gnss on agent 1 for 10 s "
                      "(noise_m=0.5 bias_m=[2.0, 0.0] drift_mps=[0.0, 0.0]) " * 3))
    long.ingest(Event(t=1.0, kind="fault", id=1, text="wind on agent 1"))
    assert any("+1 fault 9: gn" in line and line.rstrip().endswith("…│")
               for line in screen(long.snapshot()).splitlines())
    b.ingest(Event(t=5.0, kind="fault", id=1, text="end of uvdar blackout"))
    assert b.snapshot().agents[1].faults == ()


def test_overlapping_faults_end_one_by_one() -> None:
    """A review: the end of one fault (gnss 6-10 s) cleared the agent's others (wind
    7-17 s): the faults column said none while the wind blew. Events with a fault id end
    that fault only."""
    def fault(t: float, fid: int, phase: str, kind: str) -> Event:
        text = f"fault {fid}: {kind} on agent 1" if phase == "start" else f"end of fault {fid} ({kind})"
        return Event(t=t, kind="fault", id=1, text=text,
                     data={"fault": fid, "phase": phase, "kind": kind, "targets": [1]})

    b = flock(2, t_end_s=1.0)
    b.ingest(fault(6.0, 0, "start", "gnss"))
    b.ingest(fault(7.0, 1, "start", "wind"))
    assert b.snapshot().agents[1].faults == ("fault 0: gnss on agent 1", "fault 1: wind on agent 1")
    b.ingest(fault(10.0, 0, "end", "gnss"))
    assert b.snapshot().agents[1].faults == ("fault 1: wind on agent 1",)
    b.ingest(fault(17.0, 1, "end", "wind"))
    assert b.snapshot().agents[1].faults == ()


def test_a_partition_is_shown_on_every_agents_row_while_it_lasts() -> None:
    """A review: a partition's events name no agent (id -1), so no row ever showed it.
    It is listed on every row (after the agent's own faults) from its start to its end,
    and it does not make an agent that leaves the barrier look held by a fault."""
    text = "fault 3: partition on swarm for 4 s (groups=[[0, 1], [2, 3]])"
    data = {"fault": 3, "kind": "partition", "targets": [0, 1, 2, 3], "params": {}}
    b = flock(4, t_end_s=1.0)
    b.ingest(Event(t=12.5, kind="fault", id=0, text="fault 2: radio on agent 0 for 3 s",
                   data={"fault": 2, "phase": "start", "kind": "radio", "targets": [0]}))
    b.ingest(Event(t=12.5, kind="fault", id=-1, text=text, data={**data, "phase": "start"}))
    rows = {a.id: a.faults for a in b.snapshot().agents}
    assert rows == {0: ("fault 2: radio on agent 0 for 3 s", text), 1: (text,), 2: (text,),
                    3: (text,)}
    assert "+1 fault 2: rad" in screen(b.snapshot()) and "fault 3: partit" in screen(b.snapshot())
    # agent 3 drops out of the world's barrier during the partition: it is dead, not held
    zeros = (0.0,) * 4
    b.ingest(Truth(k=130, t=13.0, ids=(0, 1, 2, 3), x=zeros, y=zeros, z=zeros, yaw=zeros,
                   vx=zeros, vy=zeros, phase="swarming", alive=(0, 1, 2)))
    assert [a.alive for a in b.snapshot().agents] == [True, True, True, False]
    b.ingest(Event(t=16.5, kind="fault", id=-1, text="end of fault 3 (partition)",
                   data={**data, "phase": "end"}))
    rows = {a.id: a.faults for a in b.snapshot().agents}
    assert rows == {0: ("fault 2: radio on agent 0 for 3 s",), 1: (), 2: (), 3: ()}


def test_stale_agent_and_input_age() -> None:
    b = flock(2, t_end_s=1.0)
    b.ingest(ref(1.0, 0, input_age_s=0.5))
    b.ingest(ref(4.0, 1))
    b.ingest(clock(4.0, 2))
    s = b.snapshot()
    assert s.agents[0].ref_age_s == pytest.approx(3.0) and s.agents[0].stale
    assert s.agents[0].input_age_s == pytest.approx(3.5)  # as reported, plus its ref's age
    assert not s.agents[1].stale
    assert "silent 3.0 s" in screen(s)


def test_uvdar_links_and_inferred_sensing() -> None:
    b = flock(3, t_end_s=1.0)
    det = {"x": 5.0, "y": 0.0, "z": 0.0, "cov": (0.1,) * 9}
    b.ingest(Uvdar(k=10, t=1.0, id=0, detections=({"id": 1, **det}, {"id": 2, **det})))
    b.ingest(Uvdar(k=10, t=1.0, id=2, detections=({"id": 0, **det},)))
    b.ingest(Uvdar(k=5, t=0.5, id=1, detections=({"id": 0, **det},)))
    b.ingest(clock(1.6, 3))  # now 1's detections are 1.1 s old: no longer links
    s = b.snapshot()
    assert s.sensing == "uvdar" and s.sensing_inferred
    assert s.links_source == "uvdar" and s.links == ((0, 1), (0, 2), (2, 0))
    assert flock(3, t_end_s=0.0, sensing="exchange").snapshot().sensing_inferred is False


def test_range_links_within_d_p() -> None:
    b = SnapshotBuilder("r1", d_p_m=10.8)
    b.ingest(truth(1.0, [(0.0, 0.0), (5.0, 0.0), (20.0, 0.0)], [0.0] * 3))
    assert b.snapshot().links == ((0, 1),)
    assert SnapshotBuilder("r1").snapshot().links_source == "none"


def test_network_totals_and_worst_links() -> None:
    b = flock(2, t_end_s=0.0)
    b.ingest(NetemStats(t=3.0, totals={"sent": 200, "delivered": 150, "lost_range": 30,
                                       "lost_random": 20, "duplicated": 1, "corrupted": 2,
                                       "latency": {"mean_s": 0.0125}},
                        links={"0->1": {"sent": 100, "delivered": 90, "lost_random": 10},
                               "1->0": {"sent": 100, "delivered": 60, "lost_range": 40},
                               "junk": {"sent": 1}, "2->0": {"sent": 0}}))
    n = b.snapshot().network
    assert n is not None
    assert (n.sent, n.delivered, n.lost, n.duplicated, n.corrupted) == (200, 150, 50, 1, 2)
    assert n.lost_by_cause == (("range", 30), ("random", 20)) and n.latency_s == 0.0125
    assert [(k.src, k.dst) for k in n.worst_links] == [(1, 0), (0, 1)]
    text = screen(b.snapshot())
    assert "delivered 150 (75.0%)" in text and "lost 50: range 30, random 20" in text
    assert "1->0    60.0% of 100" in text and "latency 12.5 ms" in text


def test_invalid_counts_summed() -> None:
    b = flock(2, t_end_s=0.0)
    b.ingest(ref(0.0, 0, invalid=3))
    b.count_invalid(2)
    s = b.snapshot()
    assert (s.invalid_agents, s.invalid_dashboard, s.invalid_total) == (3, 2, 5)
    assert "invalid 5" in screen(s)


def test_status_line() -> None:
    b = flock(4)
    b.ingest_liveliness(3, alive=False)
    line = status_line(b.snapshot())
    assert line == ("run r1 lockstep t=30.0/250.0s rtf=4.00 agents=3/4 lost=3 "
                    "phase=swarming psi=1.00 mu=1.00 t*=0s invalid=0")
    assert status_line(SnapshotBuilder(None).snapshot()).startswith("dashboard: waiting")
    assert status_line(SnapshotBuilder("r2").snapshot()) == (  # was "agents=0/0 phase=?"
        "run r2: nothing heard yet (waiting for its world's clock and truth)")
    refused = SnapshotBuilder("r3")
    refused.invalid_dashboard = 7  # e.g. another secret than the run's: every one dropped
    assert status_line(refused.snapshot()).startswith(
        "run r3: nothing valid heard yet; 7 messages dropped")


def test_message_buffer_newest_wins_and_bounded() -> None:
    buf = MessageBuffer(ordered_kept=3)
    buf.put_latest("a", 1)
    buf.put_latest("a", 2)
    buf.put_latest("b", 3)
    for i in range(5):
        buf.put_ordered(f"e{i}")
    assert buf.drain() == (["e2", "e3", "e4"], {"a": 2, "b": 3})
    assert buf.overflowed == 2 and buf.drain() == ([], {})


class _StubSession:
    """Enough of a zenoh.Session for a Feed: subscribers that are never called."""

    class _Sub:
        def undeclare(self) -> None:
            pass

    def declare_subscriber(self, key: str, callback: object, **_: object) -> _Sub:
        return self._Sub()

    def liveliness(self) -> _StubSession:
        return self

    def get(self, key: str, *_: object, **__: object) -> list[object]:
        return []  # no world to answer the standing-events query


class _Sample:
    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr = key
        self.payload = self

        def to_bytes() -> bytes:
            return data

        self.to_bytes = to_bytes


def test_feed_decodes_only_what_it_needs_and_matches_the_report_series() -> None:
    """A burst of truth frames between two refreshes (a fast lockstep run): the feed
    decodes the newest plus the frames psi samples need, and its series is exactly
    emulator.metrics.RunMetrics' (what the report says)."""
    from emulator.keys import Keys
    from emulator.metrics import RunMetrics, TruthFrame

    feed = Feed(_StubSession(), "r1")  # type: ignore[arg-type]
    keys = Keys("r1")
    xy = grid_xy(4)
    metrics = RunMetrics(link_range_m=10.8, collision_distance_m=0.5)
    for k in range(0, 200):
        t = k / 10
        yaw = [0.05 * k * i for i in range(4)]
        msg = truth(t, xy, yaw, phase="hover" if t < 3.05 else "swarming")
        metrics.add(TruthFrame(msg.k, msg.t, msg.ids, msg.x, msg.y, msg.z, msg.yaw, msg.vx,
                               msg.vy, msg.phase))
        feed._on_sample(_Sample(keys.truth, msg.encode()))
        if k == 150:
            feed._on_sample(_Sample(keys.agent(2, "ref"), b"garbage"))
        if k % 50 == 49:
            s = feed.poll()
    s = feed.poll()
    assert list(s.psi_series) == [p for _, p in metrics.order_series]
    assert len(s.psi_series) == 17 and s.t_s == pytest.approx(19.9)
    assert s.invalid_dashboard == 1
    assert 17 < s.messages < 40  # far fewer decodes than the 200 frames received


# -- the dashboard and the report agree ---------------------------------------------------

_ANGLES = [0.0, math.pi / 2, math.pi, 1.0, -2.0]


def _report_order(frames: list[Truth], duration_s: float | None) -> dict:
    from emulator.metrics import RunMetrics, TruthFrame

    m = RunMetrics(link_range_m=10.8, collision_distance_m=0.5, duration_s=duration_s)
    for f in frames:
        m.add(TruthFrame(f.k, f.t, f.ids, f.x, f.y, f.z, f.yaw, f.vx, f.vy, f.phase))
    r = m.result()
    return {"psi": [p for _, p in m.order_series], "t": [t for t, _ in m.order_series],
            "mu": r["order_steady_state"], "t_star": r["settling_time_s"]}


def _assert_agree(s: Snapshot, report: dict) -> None:
    assert list(s.psi_series) == report["psi"]
    if report["psi"]:
        assert s.mu == report["mu"]
        assert s.t_star_s == report["t_star"]
    else:
        assert s.mu is None and s.t_star_s is None


def test_order_series_holds_the_previous_frame_across_a_gap() -> None:
    # the case: frames at 0, 0.5 and 3.2 s; samples at 1, 2 and 3 s fall in the gap
    # and hold the frame at 0.5 s (psi 0.707), not the later one at 3.2 s (psi 1)
    xy = grid_xy(2)
    frames = [truth(0.0, xy, [0.0, 0.0]), truth(0.5, xy, [0.0, math.pi / 2]),
              truth(3.2, xy, [1.0, 1.0])]
    b = SnapshotBuilder("r1")
    for f in frames:
        b.ingest(f)
    s = b.snapshot()
    assert s.psi_series == pytest.approx([1.0, math.sqrt(0.5), math.sqrt(0.5), math.sqrt(0.5)])
    _assert_agree(s, _report_order(frames, None))


_frame_steps = st.lists(
    st.tuples(st.integers(min_value=-3, max_value=30),  # frames to the next one (< 0: late)
              st.sampled_from(["hover", "swarming", "swarming", "stopped"]),
              st.lists(st.sampled_from(_ANGLES), min_size=3, max_size=3),
              st.booleans()),  # a dashboard refresh after this frame
    min_size=1, max_size=60)


def _frames(steps: list) -> list[Truth]:
    xy, k, out = grid_xy(3), 0, []
    for dk, phase, yaw, _ in steps:
        k = max(0, k + dk)
        out.append(truth(k / 10, xy, yaw, phase=phase))
    return out


@settings(max_examples=100, deadline=None)
@given(steps=_frame_steps, duration_s=st.sampled_from([None, 2.0, 5.0]))
def test_dashboard_and_report_agree_on_any_frame_sequence(steps: list,
                                                          duration_s: float | None) -> None:
    """psi series, mu and t* of the snapshot builder equal the report's (RunMetrics) for
    any truth frames: gaps, repeated and late frames, phases in any order."""
    frames = _frames(steps)
    b = SnapshotBuilder("r1", duration_s=duration_s)
    for f in frames:
        b.ingest(f)
    _assert_agree(b.snapshot(), _report_order(frames, duration_s))


@settings(max_examples=100, deadline=None)
@given(steps=_frame_steps, duration_s=st.sampled_from([None, 2.0, 5.0]))
def test_feed_that_skips_frames_agrees_with_the_report(steps: list,
                                                       duration_s: float | None) -> None:
    """The same through the Feed, which decodes only the frames the series needs between
    refreshes (refreshes at random frames)."""
    from emulator.keys import Keys

    frames = _frames(steps)
    feed = Feed(_StubSession(), "r1", duration_s=duration_s)  # type: ignore[arg-type]
    key = Keys("r1").truth
    for f, (_, _, _, refresh) in zip(frames, steps, strict=True):
        feed._on_sample(_Sample(key, f.encode()))
        if refresh:
            feed.poll()
    _assert_agree(feed.poll(), _report_order(frames, duration_s))


# -- against a real Zenoh router ---------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class FakeSwarm:
    """A router plus a world-like publisher of clock/truth/ref at 10 Hz (4 UAVs) and one
    liveliness token per agent. Stands in for `swarmemu run` in these tests."""

    def __init__(self, run: str, n: int = 4) -> None:
        import zenoh

        from emulator.bus import open_client, router_config
        from emulator.keys import Keys

        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = zenoh.open(router_config(self.endpoint))
        self.client = open_client(self.endpoint)
        self.keys = Keys(run)
        self.n = n
        self.frames = 0
        self.tokens = {i: self.client.liveliness().declare_token(self.keys.alive("agent", i))
                       for i in range(n)}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        xy = grid_xy(self.n)
        while not self._stop.is_set():
            t = self.frames / 10
            c = self.client
            c.put(self.keys.clock, clock(t, self.n, alive=len(self.tokens), k=self.frames).encode())
            c.put(self.keys.truth, truth(t, xy, [0.2] * self.n, phase="swarming").encode())
            for i in range(self.n):
                c.put(self.keys.agent(i, "ref"), ref(t, i).encode())
            self.frames += 1
            self._stop.wait(0.1)

    def kill_agent(self, i: int) -> None:
        self.tokens.pop(i).undeclare()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for tok in self.tokens.values():
            tok.undeclare()
        self.client.close()
        self.router.close()


@pytest.fixture
def fake_swarm() -> Iterator[FakeSwarm]:
    swarm = FakeSwarm(f"t{uuid.uuid4().hex[:8]}")
    try:
        yield swarm
    finally:
        swarm.close()


def poll_until(feed: Feed, cond, timeout_s: float = 10.0) -> Snapshot:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while True:
        s = feed.poll()
        if cond(s) or time.monotonic() > deadline:
            return s
        time.sleep(0.05)


@pytest.mark.integration
def test_feed_discovers_run_and_sees_agents_die(fake_swarm: FakeSwarm) -> None:
    from emulator.bus import open_client

    with open_client(fake_swarm.endpoint) as session, Feed(session, None) as feed:
        s = poll_until(feed, lambda s: len(s.agents) == 4 and len(s.psi_series) >= 2)
        assert s.run == fake_swarm.keys.run and s.mode == "lockstep"
        assert [a.state for a in s.agents] == ["swarming"] * 4
        assert s.psi_now == pytest.approx(1.0)
        session.put(fake_swarm.keys.truth, b"\xc1 not msgpack")
        fake_swarm.kill_agent(1)
        s = poll_until(feed, lambda s: s.dead and s.invalid_dashboard)
        assert [a.id for a in s.dead] == [1] and s.invalid_dashboard == 1
        assert any(e.kind == "lost" and e.id == 1 for e in s.events)


@pytest.mark.integration
def test_feed_ignores_other_runs(fake_swarm: FakeSwarm) -> None:
    from emulator.bus import open_client

    with open_client(fake_swarm.endpoint) as session, Feed(session, "someone_else") as feed:
        time.sleep(0.6)
        s = feed.poll()
        assert s.run == "someone_else" and s.agents == () and s.messages == 0


@pytest.mark.integration
def test_feed_with_the_runs_secret_drops_forged_messages(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    """The dashboard `swarmemu run` starts holds the run's secret: a forged truth from the
    far future and a forged event (well formed, unsigned) are dropped and counted, not
    shown (the forged truth used to freeze the header at t 9999 for the rest of the run)."""
    import zenoh

    from emulator import bus
    from emulator.bus import open_client, router_config
    from emulator.keys import Keys

    signer = bus.RunSigner("the run's own secret")
    monkeypatch.setattr(bus, "_SIGNER", signer)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(f"t{uuid.uuid4().hex[:8]}")
    with zenoh.open(router_config(endpoint)), open_client(endpoint) as world, \
            open_client(endpoint) as outsider, open_client(endpoint) as session, \
            Feed(session, keys.run) as feed:
        time.sleep(0.3)

        def signed(key: str, payload: bytes) -> None:
            world.put(key, payload, attachment=signer.mac(key, payload))

        xy = grid_xy(2)
        for k in range(30):
            t = k / 10
            signed(keys.clock, clock(t, 2, k=k).encode())
            signed(keys.truth, truth(t, xy, [0.2, 0.2]).encode())
            if k == 10:
                outsider.put(keys.truth, truth(9999.0, xy, [0.0, 3.0]).encode())
                outsider.put(keys.events, Event(t=1.0, kind="collision", id=0,
                                                text="FORGED collision 0-1").encode())
            time.sleep(0.02)
        s = poll_until(feed, lambda s: s.t_s >= 2.9, timeout_s=10.0)
    assert 2.9 <= s.t_s < 100.0, s.t_s  # the real frames, not the forged one
    assert s.invalid_dashboard == 2
    assert not any("FORGED" in e.text for e in s.events)
    assert s.psi_now == pytest.approx(1.0)


# -- end to end in a real pseudo-terminal -------------------------------------------------


class PtyScreen:
    """A real pseudo-terminal (the stdlib's pty) running a command, rendered by pyte,
    a VT100 emulator: what a person would see in a 120x40 terminal."""

    def __init__(self, cmd: list[str], env: dict[str, str], cols: int = 120, rows: int = 40,
                 cwd: Path = ROOT) -> None:
        import fcntl
        import pty
        import struct
        import termios
        import threading

        import pyte

        self.screen = pyte.Screen(cols, rows)
        self.stream = pyte.ByteStream(self.screen)
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
        self.master = master
        self.proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, env=env,
                                     cwd=cwd, start_new_session=True)
        os.close(slave)
        self.lock = threading.Lock()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:
                return
            if not data:
                return
            with self.lock:
                self.stream.feed(data)

    def text(self) -> str:
        with self.lock:
            return "\n".join(line.rstrip() for line in self.screen.display)

    def send(self, keys: str) -> None:
        os.write(self.master, keys.encode())

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        try:
            os.close(self.master)
        except OSError:
            pass


def wait_screen(term: PtyScreen, pattern: str, timeout_s: float = 20.0) -> str:
    deadline = time.monotonic() + timeout_s
    text = ""
    while time.monotonic() < deadline:
        text = term.text()
        if re.search(pattern, text):
            return text
        time.sleep(0.2)
    raise AssertionError(f"{pattern!r} never appeared on the screen:\n{text}")


@pytest.mark.integration
def test_dashboard_in_a_terminal(fake_swarm: FakeSwarm, tmp_path: Path) -> None:
    """Attach the real dashboard process in a pseudo-terminal, read the screen twice,
    toggle links, quit with q."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TERM": "xterm-256color"}
    term = PtyScreen([sys.executable, "-m", "dashboard", "--connect", fake_swarm.endpoint,
                      "--run", fake_swarm.keys.run], env)
    try:
        first = wait_screen(term, r"psi \d\.\d\d")
        assert len(agent_rows(first)) == 4
        t1 = float(re.search(r" t ([\d.]+) / 250\.0 s", first).group(1))  # type: ignore[union-attr]
        time.sleep(1.5)
        second = wait_screen(term, r"psi \d\.\d\d")
        t2 = float(re.search(r" t ([\d.]+) / 250\.0 s", second).group(1))  # type: ignore[union-attr]
        assert t2 > t1
        term.send("l")
        wait_screen(term, r"links off")
        frames = fake_swarm.frames
        term.send("q")
        assert term.proc.wait(timeout=15) == 0
        time.sleep(0.5)
        assert fake_swarm.frames > frames  # the swarm keeps running
    finally:
        term.close()


@pytest.mark.integration
def test_status_lines_when_not_a_terminal(fake_swarm: FakeSwarm) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-m", "dashboard", "--connect", fake_swarm.endpoint,
                          "--max-wall", "2.5"], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines and re.search(rf"^run {fake_swarm.keys.run} lockstep t=[\d.]+/250\.0s "
                               r"rtf=4\.00 agents=4/4 phase=swarming psi=1\.00", lines[-1])


def test_no_router_is_a_clear_error() -> None:
    from dashboard.app import main

    console = Console(file=io.StringIO(), width=200)
    assert main(f"tcp/127.0.0.1:{free_port()}", "r1", console=console) == 1
    assert "cannot reach a Zenoh router" in console.file.getvalue()  # type: ignore[attr-defined]


@pytest.mark.integration
def test_dashboard_attached_to_a_real_run(tmp_path: Path) -> None:
    """The issue's end-to-end check: a real 4-UAV realtime `swarmemu run`, the dashboard
    attached in a pseudo-terminal: four agent rows, a psi value, sim time advancing
    between two captures; `q` exits with status 0 and the swarm keeps running."""
    import zenoh

    from emulator.bus import open_client, router_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = f"dash{uuid.uuid4().hex[:8]}"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TERM": "xterm-256color"}
    with zenoh.open(router_config(endpoint)):
        run = subprocess.Popen(
            [sys.executable, "-m", "emulator", "run", str(ROOT / "scenarios/thesis_exchange.toml"),
             "--set", "swarm.n=4", "--clock", "realtime", "--set", "run.hover_s=2",
             "--duration", "120", "--no-dashboard", "--connect", endpoint, "--run-id", run_id,
             "--out", str(tmp_path / "out")],
            cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True)
        term = PtyScreen([sys.executable, "-m", "dashboard", "--connect", endpoint,
                          "--run", run_id], env)
        try:
            first = wait_screen(term, r"psi \d\.\d\d", timeout_s=60)
            rows = agent_rows(wait_screen(term, r"││3 +"))
            assert sorted(rows) == [0, 1, 2, 3]
            t1 = float(re.search(r" t ([\d.]+) / [\d.]+ s", first).group(1))  # type: ignore[union-attr]
            time.sleep(2.0)
            second = wait_screen(term, r"psi \d\.\d\d")
            t2 = float(re.search(r" t ([\d.]+) / [\d.]+ s", second).group(1))  # type: ignore[union-attr]
            assert t2 > t1 + 1.0
            assert "agents 4/4 alive" in second
            term.send("q")
            assert term.proc.wait(timeout=15) == 0
            # the swarm keeps running: its clock still advances after the dashboard left
            with open_client(endpoint) as session, Feed(session, run_id) as feed:
                s1 = poll_until(feed, lambda s: s.t_s > 0)
                s2 = poll_until(feed, lambda s: s.t_s > s1.t_s + 1.0)
                assert s2.t_s > s1.t_s + 1.0 and s2.alive == 4
            assert run.poll() is None
        finally:
            term.close()
            stop_group(run)  # the launcher stops its swarm on Ctrl-C


STANDING_FAULTS = """
[[faults]]
kind = "crash"
at_s = 2.0
target = 3
[[faults]]
kind = "freeze"
at_s = 3.0
duration_s = 100.0
target = 1
[[faults]]
kind = "freeze"
at_s = 3.5
duration_s = 1.0
target = 2
"""


@pytest.mark.integration
def test_a_view_attached_mid_run_shows_the_faults_and_losses_from_before(tmp_path: Path) -> None:
    """A review: a dashboard attached after a fault started showed no fault on its UAV,
    and a UAV lost before it attached got a "lost" of the dashboard's own, stamped at the
    attach. A real realtime run (a crash of agent 3 at 2 s, a freeze of agent 1 from 3 s
    to past the end, one of agent 2 from 3.5 to 4.5 s), the view attached at 6 s: agent 1
    shows its freeze, agent 2 none (ended), agent 3 the world's `lost` of 2.0 s."""
    import zenoh

    from emulator.bus import open_client, router_config
    from emulator.keys import Keys
    from emulator.protocol import Clock as ClockMsg

    scenario = tmp_path / "faults.toml"
    scenario.write_text((ROOT / "scenarios/thesis_exchange.toml").read_text() + STANDING_FAULTS)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = f"stand{uuid.uuid4().hex[:8]}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with zenoh.open(router_config(endpoint)):
        run = subprocess.Popen(
            [sys.executable, "-m", "emulator", "run", str(scenario), "--set", "swarm.n=4",
             "--clock", "realtime", "--set", "run.hover_s=2", "--duration", "60",
             "--no-dashboard", "--connect", endpoint, "--run-id", run_id,
             "--out", str(tmp_path / "out")],
            cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True)
        try:
            with open_client(endpoint) as session:
                now: list[float] = []
                sub = session.declare_subscriber(
                    Keys(run_id).clock, lambda s: now.append(ClockMsg.decode(s.payload.to_bytes()).t))
                deadline = time.monotonic() + 90
                while (not now or now[-1] < 6.0) and time.monotonic() < deadline:
                    time.sleep(0.1)
                sub.undeclare()
                assert now and now[-1] >= 6.0, "the run did not reach 6 s"
                with Feed(session, run_id) as feed:
                    s = poll_until(feed, lambda s: len(s.agents) >= 4 and any(
                        a.faults for a in s.agents) and any(
                        e.kind == "lost" and not e.local for e in s.events), timeout_s=15)
            by_id = {a.id: a for a in s.agents}
            assert any("freeze" in f for f in by_id[1].faults), by_id[1]
            assert by_id[2].faults == (), by_id[2]
            lost = [e for e in s.events if e.kind == "lost" and e.id == 3]
            assert [(e.t_s, e.local) for e in lost] == [(2.0, False)], lost
            starts = [e for e in s.events if e.kind == "fault" and e.id == 1]
            assert [e.t_s for e in starts] == [3.0], starts
            assert not by_id[3].alive and by_id[1].alive
            times = [e.t_s for e in s.events]
            assert times == sorted(times, reverse=True), times  # newest first
        finally:
            stop_group(run)  # the launcher stops its swarm on Ctrl-C


def test_a_standing_event_heard_live_too_or_ended_since_is_not_taken_twice() -> None:
    b = SnapshotBuilder("r1", d_p_m=10.8)
    b.ingest(truth(5.0, grid_xy(3), [0.0] * 3))
    start = Event(t=3.0, kind="fault", id=1, text="freeze 1 s",
                  data={"fault": 0, "phase": "start", "kind": "freeze"})
    end = Event(t=4.0, kind="fault", id=1, text="end of freeze",
                data={"fault": 0, "phase": "end", "kind": "freeze"})
    b.ingest(start)
    b.ingest_standing(start)  # heard live and in the world's answer
    assert [e.t_s for e in b.snapshot().events] == [3.0]
    other = SnapshotBuilder("r1", d_p_m=10.8)
    other.ingest(end)
    other.ingest_standing(start)  # answered before the end, taken after it
    assert other.snapshot().events[0].t_s == 4.0 and len(other.snapshot().events) == 1
    assert all(a.faults == () for a in other.snapshot().agents)
    late = SnapshotBuilder("r1", d_p_m=10.8)
    late.ingest(Event(t=6.0, kind="join", id=2, text="agent 2 joined"))
    late.ingest_standing(start)
    assert [e.t_s for e in late.snapshot().events] == [6.0, 3.0]
    assert {a.id: a.faults for a in late.snapshot().agents}[1] == ("freeze 1 s",)


def test_events_stay_newest_first_whatever_order_they_come_in() -> None:
    """A fresh-clone run: a view attached mid-run had the world's standing answer (a fault
    at 3 s, a loss at 2 s) before the agents' tokens, whose joins it stamps 0 s (no clock
    yet), and listed those joins above the fault. Every event is listed at its own time,
    before those of the same time; a full list drops the oldest."""
    b = SnapshotBuilder("r1", d_p_m=10.8, max_events=4)
    b.ingest_standing(Event(t=2.0, kind="lost", id=3, text="agent 3 lost (crash)"))
    b.ingest_standing(Event(t=3.0, kind="fault", id=1, text="freeze 100 s",
                            data={"fault": 1, "phase": "start", "kind": "freeze"}))
    for i in range(2):
        b.ingest_liveliness(i, True)  # no clock nor truth yet: stamped 0 s
    assert [(e.t_s, e.kind) for e in b.snapshot().events] == [
        (3.0, "fault"), (2.0, "lost"), (0.0, "join"), (0.0, "join")]
    assert [e.id for e in b.snapshot().events][2:] == [1, 0]  # the later heard first
    b.ingest_liveliness(2, True)  # older than all four kept: not listed
    b.ingest(Event(t=2.5, kind="fault", id=2, text="a fault", data={}))
    assert [e.t_s for e in b.snapshot().events] == [3.0, 2.5, 2.0, 0.0]
    assert any("a fault" in f for f in {a.id: a for a in b.snapshot().agents}[2].faults)


def test_radio_links_from_netem_deliveries() -> None:
    b = SnapshotBuilder("r1", d_p_m=10.8)
    b.ingest(truth(1.0, [(0.0, 0.0), (5.0, 0.0), (20.0, 0.0)], [0.0] * 3))

    def stats(t: float, delivered: dict[str, int]) -> NetemStats:
        return NetemStats(t=t, totals={}, links={k: {"sent": 10, "delivered": v}
                                                 for k, v in delivered.items()})

    b.ingest(stats(1.0, {"0->1": 2, "1->0": 2, "0->2": 2, "2->1": 2}))
    assert b.snapshot().links_source == "range"  # one stats message: nothing to compare yet
    b.ingest(stats(2.0, {"0->1": 4, "1->0": 2, "0->2": 4, "2->1": 2}))
    s = b.snapshot()
    # 1 heard 0 (delivered 2 -> 4); 0 did not hear 1; 2 heard 0, but 20 m > D_p
    assert s.links_source == "radio" and s.links == ((1, 0),)
    assert "1 links: radio ≤ 10.8 m" in screen(s)


def test_a_large_swarms_links_come_in_shares_and_are_put_together() -> None:
    """netem's messages carry a share of a large swarm's links each (docs/netem.md): the
    worst links are every link's latest entry, and who heard whom compares each link's
    last two reports, whichever messages carried them."""
    b = SnapshotBuilder("r1", d_p_m=10.8)
    b.ingest(truth(1.0, [(0.0, 0.0), (5.0, 0.0), (0.0, 5.0)], [0.0] * 3))

    def stats(t: float, links: dict[str, int]) -> NetemStats:
        return NetemStats(t=t, totals={"sent": 10 * t, "delivered": 10 * t},
                          links={k: {"sent": 10, "delivered": v} for k, v in links.items()},
                          links_omitted=True)

    b.ingest(stats(1.0, {"0->1": 2, "1->0": 2}))
    b.ingest(stats(2.0, {"0->2": 5}))
    s = b.snapshot()
    assert s.network is not None and s.network.links == 3  # the two shares together
    b.ingest(stats(3.0, {"0->1": 2, "1->0": 4}))  # 0 -> 1 nothing new; 1 -> 0 delivered
    s = b.snapshot()
    assert s.links_source == "radio" and s.links == ((0, 1), (2, 0)), s.links  # 2 heard 0
    assert [(k.src, k.dst, k.delivered) for k in s.network.worst_links] == \
        [(0, 1, 2), (1, 0, 4), (0, 2, 5)]
    b.ingest(stats(4.0, {"0->2": 5}))  # 0 -> 2 delivered nothing since its last report
    assert b.snapshot().links == ((0, 1),)


def test_a_large_swarms_links_come_from_its_last_messages_that_have_them() -> None:
    """netem leaves a large swarm's links out of most statistics messages (docs/netem.md):
    the totals are the latest message's, the worst links and who-heard-whom come from the
    last two messages that have links."""
    b = SnapshotBuilder("r1", d_p_m=10.8)
    b.ingest(truth(1.0, [(0.0, 0.0), (5.0, 0.0)], [0.0] * 2))

    def stats(t: float, sent: int, links: dict[str, int] | None) -> NetemStats:
        return NetemStats(t=t, totals={"sent": sent, "delivered": sent},
                          links={k: {"sent": 10 * t, "delivered": v}
                                 for k, v in (links or {}).items()},
                          links_omitted=links is None)

    b.ingest(stats(1.0, 10, {"0->1": 2, "1->0": 2}))
    b.ingest(stats(2.0, 20, None))
    s = b.snapshot()
    assert s.links_source == "range"  # one message with links: nothing to compare yet
    assert s.network is not None and s.network.sent == 20 and s.network.links == 2
    b.ingest(stats(3.0, 30, {"0->1": 2, "1->0": 9}))
    b.ingest(stats(4.0, 40, None))
    s = b.snapshot()
    # 0 heard 1 between t = 1 and t = 3 (2 -> 9); 1 did not hear 0
    assert s.links_source == "radio" and s.links == ((0, 1),)
    assert s.network is not None and s.network.sent == 40
    assert [(k.src, k.dst, k.delivered) for k in s.network.worst_links] == [(0, 1, 2), (1, 0, 9)]


def test_the_timing_line_leaves_out_the_steps_a_fault_skipped_on_purpose() -> None:
    """A review: after a 4 s freeze of agent 4 the header said `DEGRADED steps 0 late,
    20 skipped` for the rest of the run, while the report's verdict (which leaves a
    silenced agent's steps out) said ok. Now the header judges as the report does."""
    import dataclasses

    b = flock(5, t_end_s=2.0)
    b.ingest(Event(t=2.0, kind="fault", id=4, text="freeze of agent 4 for 4 s",
                   data={"fault": 0, "phase": "start", "kind": "freeze", "targets": [4],
                         "t": 2.0, "params": {}}))
    b.ingest(clock(6.1, 5))
    b.ingest(dataclasses.replace(ref(6.1, 4), skipped_steps=20))
    assert b.snapshot().fidelity_reasons == ()
    b.ingest(dataclasses.replace(ref(6.1, 1), late_steps=3))  # a step no fault asked for
    assert b.snapshot().fidelity_reasons == ("steps 3 late, 0 skipped",)


def test_a_uav_a_fault_silences_is_not_called_lost_and_a_guess_goes_when_it_is_back() -> None:
    """A review: a UAV a fault silenced (a freeze taken in lockstep, a gnss dropout) was
    shown LOST with a "no longer alive in the world's truth" event when the truth without
    it came before the fault's event; a restarted one kept its "liveliness token gone";
    both events stayed after the UAV was back, though the report lost nobody."""
    n = 4
    b = flock(n, t_end_s=2.0)
    xy = grid_xy(n)
    b.ingest(truth(2.1, xy, [0.5] * n, alive=(0, 1, 2)))  # 3 silent, the event not yet in
    assert not b.snapshot().agents[3].alive
    b.ingest(Event(t=2.1, kind="fault", id=3, text="fault 0: freeze on agent 3 for 1 s",
                   data={"fault": 0, "phase": "start", "kind": "freeze", "targets": [3],
                         "t": 2.1, "params": {}}))
    s = b.snapshot()
    assert s.agents[3].alive and not [e for e in s.events if e.kind == "lost"]
    b.ingest(truth(2.2, xy, [0.5] * n, alive=(0, 1, 2)))
    assert b.snapshot().agents[3].alive  # silent by its fault, not lost
    b.ingest_liveliness(2, False)  # a restart: the token goes ...
    assert [e.id for e in b.snapshot().events if e.kind == "lost"] == [2]
    b.ingest_liveliness(2, True)  # ... and comes back: the guess goes with it
    assert not [e for e in b.snapshot().events if e.kind == "lost"]
    b.ingest(Event(t=2.3, kind="lost", id=1, text="agent 1 lost (liveliness lost)"))
    b.ingest_liveliness(1, True)
    assert [e.id for e in b.snapshot().events if e.kind == "lost"] == [1]  # the world's stays
    # a restart's token going after its fault's event is the fault's doing: no lost at all
    b.ingest(Event(t=2.4, kind="fault", id=0, text="fault 1: restart of agent 0",
                   data={"fault": 1, "phase": "start", "kind": "restart", "targets": [0],
                         "t": 2.4, "params": {}}))
    b.ingest_liveliness(0, False)
    assert b.snapshot().agents[0].alive
    assert [e.id for e in b.snapshot().events if e.kind == "lost"] == [1]


def test_a_lie_on_an_agents_key_does_not_replace_its_own_newest_message() -> None:
    """A review: the feed kept the newest message per key before any check, so a ref
    saying agent 2 on agent 1's key replaced agent 1's own ref, and was dropped only at
    the refresh: agent 1 looked silent. Now the lie is dropped as it comes."""
    from emulator.keys import Keys

    feed = Feed(_StubSession(), "r1")  # type: ignore[arg-type]
    keys = Keys("r1")
    feed._on_sample(_Sample(keys.truth, truth(5.0, grid_xy(4), [0.0] * 4).encode()))
    feed._on_sample(_Sample(keys.agent(1, "ref"), ref(5.0, 1, neighbours=2).encode()))
    feed._on_sample(_Sample(keys.agent(1, "ref"), ref(5.0, 2, neighbours=0).encode()))
    s = feed.poll()
    assert s.agents[1].neighbours == 2 and s.invalid_dashboard == 1
    assert Keys.agent_id("swarm/agent/agent/1/ref") == 1  # a run id may be "agent" too
    assert Keys.agent_id("swarm/agent/alive/agent/3") == 3
    assert Keys.agent_id("swarm/agent/truth") is None


def test_a_run_stopped_before_its_end_is_never_timing_ok_finished() -> None:
    """A review: a realtime run stopped at 9.9 of 23 s (the report's verdict
    `incomplete`) showed "timing ok · FINISHED"; the summary's `completed` was not read."""
    b = flock(4, t_end_s=9.9)
    b.ingest(Summary(t=9.9, wall_s=9.9, frames=100, lost=(), lost_why=(), invalid=0,
                     contacts=0, completed=False))
    s = b.snapshot()
    assert s.finished and s.completed is False and s.fidelity_reasons == ()

    def head(snap: Snapshot) -> str:
        from dashboard.render import header

        console = Console(record=True, width=400, color_system=None, file=io.StringIO())
        console.print(header(snap))
        return console.export_text()

    text = head(s)
    assert "timing incomplete" in text and "INCOMPLETE (stopped before its end)" in text
    assert "timing ok" not in text and "FINISHED" not in text
    done = flock(4, t_end_s=9.9)
    _end_of_run(done, 4, t=10.0)
    text = head(done.snapshot())
    assert "timing ok" in text and "FINISHED" in text and "INCOMPLETE" not in text
