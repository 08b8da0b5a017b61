"""Pure rendering: a :class:`~dashboard.snapshot.Snapshot` in, rich renderables out.

Nothing here owns a Console or a Live display, does I/O or keeps state: every
function (and every renderable's ``__rich_console__``) depends only on its
arguments and on the space rich offers it, so a frozen snapshot always renders the
same screen (the tests rely on that). ``dashboard/app.py`` owns the Live display.

Map conventions: top view, world ENU, north (+y) up, east (+x) right. A terminal
cell is about twice as tall as it is wide, so one row spans two columns' worth of
metres and distances look right.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

from rich import box
from rich.console import Console, ConsoleOptions, RenderableType, RenderResult
from rich.layout import Layout
from rich.panel import Panel
from rich.segment import Segment
from rich.style import Style
from rich.text import Text

from dashboard.snapshot import AgentView, Snapshot
from emulator.scene import Obstacle

HEADING_GLYPHS = "→↗↑↖←↙↓↘"
"""Glyph per 45-degree sector of the heading, counter-clockwise from east (+x)."""

DEAD_GLYPH = "✕"
OBSTACLE_GLYPH = "░"
LINK_GLYPH = "·"
SPARK_BLOCKS = " ▁▂▃▄▅▆▇█"

PALETTE = ("bright_cyan", "bright_magenta", "bright_yellow", "bright_green", "bright_blue",
           "cyan", "magenta", "yellow", "green", "blue", "orange1", "spring_green2",
           "medium_purple1", "gold1", "turquoise2", "orchid")
"""Colour per agent id (cycled); the table's id column uses the same colour. No reds:
red means dead, lost or faulted."""

CELL_ASPECT = 2.0
"""Height of a terminal cell over its width."""

MIN_SPAN_M = 10.0
"""The map never zooms in further than this many metres across."""

EVENT_STYLES = {"lost": "bold red", "collision": "bold red", "fault": "yellow", "netem": "cyan",
                "invalid": "magenta", "join": "green", "info": "dim"}

KEYS_HINT = "q quit · l links"


def heading_glyph(yaw_rad: float) -> str:
    """Arrow for a heading (rad, counter-clockwise from +x): 0 -> '→', pi/2 -> '↑'."""
    sector = round(yaw_rad / (math.pi / 4)) % 8
    return HEADING_GLYPHS[sector]


def agent_colour(agent_id: int) -> str:
    return PALETTE[agent_id % len(PALETTE)]


def _fmt(v: float | None, spec: str, missing: str = "—") -> str:
    return missing if v is None else format(v, spec)


def _deg(yaw_rad: float) -> float:
    return math.degrees(yaw_rad) % 360.0


# -- header ------------------------------------------------------------------------------


def header(s: Snapshot) -> Panel:
    """Run id, clock mode, sim time / duration, RTF, agents alive / expected, sensing,
    and whether the run keeps its timing promises (fidelity)."""
    t = Text(no_wrap=True, overflow="ellipsis")
    if s.run is None:
        t.append("waiting for a run to publish swarm/*/clock …", style="bold yellow")
    else:
        t.append(f"run {s.run}", style="bold")
        t.append(f" · {s.mode or '?'}")
        dur = f" / {s.duration_s:.1f}" if s.duration_s > 0 else ""
        t.append(f" · t {s.t_s:.1f}{dur} s")
        t.append(f" · RTF {s.rtf:.2f}×")
        if s.overruns:
            t.append(f" ({s.overruns} overruns)", style="yellow")
        alive_style = "bold green" if s.alive >= s.expected and s.expected > 0 else "bold red"
        t.append(" · agents ")
        t.append(f"{s.alive}/{s.expected} alive", style=alive_style)
        t.append(f" · sensing {s.sensing or '?'}")
        t.append(f" · phase {s.phase or '?'}")
        if s.invalid_total:
            t.append(f" · invalid {s.invalid_total}", style="magenta")
        incomplete = s.finished and s.completed is False  # stopped before its end
        if s.fidelity_reasons is not None:  # timing promises kept? (docs/dashboard.md)
            if s.fidelity_reasons:
                t.append(" · DEGRADED " + ", ".join(s.fidelity_reasons), style="bold red")
            elif incomplete:  # the report's verdict: `incomplete`, never `ok` (a review)
                t.append(" · timing incomplete", style="yellow")
            else:
                t.append(" · timing ok", style="green")
        if incomplete:
            t.append(" · INCOMPLETE (stopped before its end)", style="bold red")
        elif s.finished:
            t.append(" · FINISHED", style="bold cyan")
    return Panel(t, title="swarmemu", title_align="left", subtitle=KEYS_HINT,
                 subtitle_align="right", box=box.ROUNDED, padding=(0, 1))


# -- swarm map ---------------------------------------------------------------------------


def _nice_length(max_m: float) -> float:
    """Largest 1/2/5 x 10^k not above ``max_m`` (the scale bar's length)."""
    if max_m <= 0:
        return 0.0
    k = math.floor(math.log10(max_m))
    for m in (5, 2, 1):
        if m * 10**k <= max_m:
            return float(m * 10**k)
    return float(10**k)


class MapProjection:
    """World metres -> map cells for a grid of ``cols`` x ``rows`` cells, fitted to points.

    The fitted box is the points' bounding box grown by 10% (at least
    :data:`MIN_SPAN_M` across), scaled uniformly with the cell aspect so that every
    point lands inside the grid."""

    def __init__(self, xy: Sequence[tuple[float, float]], cols: int, rows: int) -> None:
        self.cols, self.rows = max(cols, 1), max(rows, 1)
        if xy:
            xs, ys = [p[0] for p in xy], [p[1] for p in xy]
            x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
        else:
            x0 = x1 = y0 = y1 = 0.0
        self.cx, self.cy = (x0 + x1) / 2, (y0 + y1) / 2
        span_x = max((x1 - x0) * 1.1, MIN_SPAN_M)
        span_y = max((y1 - y0) * 1.1, MIN_SPAN_M / CELL_ASPECT)
        # metres per column; a row covers CELL_ASPECT times as much
        self.m_per_col = max(span_x / max(self.cols - 1, 1),
                             span_y / (CELL_ASPECT * max(self.rows - 1, 1)))

    @property
    def m_per_row(self) -> float:
        return self.m_per_col * CELL_ASPECT

    def cell(self, x_m: float, y_m: float) -> tuple[int, int]:
        """(col, row) of a world point; row 0 is the northmost."""
        col = round((x_m - self.cx) / self.m_per_col + (self.cols - 1) / 2)
        row = round((self.cy - y_m) / self.m_per_row + (self.rows - 1) / 2)
        return col, row

    def inside(self, col: int, row: int) -> bool:
        return 0 <= col < self.cols and 0 <= row < self.rows

    def world(self, col: int, row: int) -> tuple[float, float]:
        """Centre of a cell in world metres."""
        return (self.cx + (col - (self.cols - 1) / 2) * self.m_per_col,
                self.cy - (row - (self.rows - 1) / 2) * self.m_per_row)


def obstacle_cells(o: Obstacle, proj: MapProjection) -> set[tuple[int, int]]:
    """The map cells (col, row) an obstacle touches: those whose centre it covers (a row
    at a time: where the row's centre line crosses its outline) and those its outline
    passes through (a wall thinner than a cell). Rows x edges, not cells x edges: a
    500-point polygon on a large map cost a second a frame tested cell by cell (a review)."""
    cells: set[tuple[int, int]] = set()
    x0, y0, x1, y1 = o.bounds()
    _, r_top = proj.cell(x0, y1)
    _, r_bottom = proj.cell(x0, y0)
    edges = o.edges()
    for r in range(max(r_top, 0), min(r_bottom, proj.rows - 1) + 1):
        _, y = proj.world(0, r)
        if o.is_circle:
            (cx, cy), rad = o.points[0], o.radius_m
            if abs(y - cy) > rad:
                continue
            half = math.sqrt(rad * rad - (y - cy) ** 2)
            spans = [(cx - half, cx + half)]
        else:  # even-odd: the row's crossings of the outline, in pairs
            xs = sorted(xa + (y - ya) * (xb - xa) / (yb - ya)
                        for (xa, ya), (xb, yb) in edges if (ya > y) != (yb > y))
            spans = list(zip(xs[::2], xs[1::2], strict=False))
        for lo, hi in spans:
            c_lo = math.ceil((lo - proj.cx) / proj.m_per_col + (proj.cols - 1) / 2 - 1e-9)
            c_hi = math.floor((hi - proj.cx) / proj.m_per_col + (proj.cols - 1) / 2 + 1e-9)
            cells.update((c, r) for c in range(max(c_lo, 0), min(c_hi, proj.cols - 1) + 1))
    if o.is_circle:
        (cx, cy), rad = o.points[0], o.radius_m
        n = max(8, math.ceil(2 * math.pi * rad / (proj.m_per_col / 2)))
        outline = [((cx + rad * math.cos(2 * math.pi * i / n), cy + rad * math.sin(2 * math.pi * i / n)),
                    (cx + rad * math.cos(2 * math.pi * (i + 1) / n),
                     cy + rad * math.sin(2 * math.pi * (i + 1) / n))) for i in range(n)]
    else:
        outline = edges
    step = proj.m_per_col / 2
    for (xa, ya), (xb, yb) in outline:
        n = max(1, math.ceil(math.hypot(xb - xa, yb - ya) / step))
        for i in range(n + 1):
            c, r = proj.cell(xa + (xb - xa) * i / n, ya + (yb - ya) * i / n)
            if proj.inside(c, r):
                cells.add((c, r))
    return cells


def _line(c0: int, r0: int, c1: int, r1: int) -> Iterator[tuple[int, int]]:
    """Cells of a Bresenham line, endpoints excluded."""
    dc, dr = abs(c1 - c0), -abs(r1 - r0)
    sc, sr = (1 if c0 < c1 else -1), (1 if r0 < r1 else -1)
    err, c, r = dc + dr, c0, r0
    while (c, r) != (c1, r1):
        e2 = 2 * err
        if e2 >= dr:
            err += dr
            c += sc
        if e2 <= dc:
            err += dc
            r += sr
        if (c, r) != (c1, r1):
            yield c, r


class SwarmMap:
    """Character-grid top view of the swarm, sized to the space it is given.

    One heading arrow per UAV in its own colour (a red ✕ for a dead one at its last
    known position), dotted neighbour links when ``show_links``, obstacles shaded,
    and a scale bar in metres on the last row."""

    def __init__(self, snapshot: Snapshot, show_links: bool = True) -> None:
        self.snapshot = snapshot
        self.show_links = show_links

    def layout_grid(self, cols: int, rows: int) -> tuple[list[list[tuple[str, Style | None]]],
                                                         MapProjection, int]:
        """(grid of (char, style), projection, UAVs hidden under another) for ``rows`` map rows."""
        s = self.snapshot
        placed = [a for a in s.agents if a.x_m is not None and a.y_m is not None]
        proj = MapProjection([(a.x_m, a.y_m) for a in placed], cols, rows)  # type: ignore[misc]
        grid: list[list[tuple[str, Style | None]]] = [[(" ", None)] * cols for _ in range(rows)]
        if s.obstacles:
            shade = Style(color="grey50")
            for o in s.obstacles:
                for c, r in obstacle_cells(o, proj):
                    grid[r][c] = (OBSTACLE_GLYPH, shade)
        cells = {a.id: proj.cell(a.x_m, a.y_m) for a in placed}  # type: ignore[arg-type]
        if self.show_links:
            link_style = Style(color="grey62", dim=True)
            for i, j in s.links:
                if i in cells and j in cells:
                    for c, r in _line(*cells[i], *cells[j]):
                        if proj.inside(c, r) and grid[r][c][0] == " ":
                            grid[r][c] = (LINK_GLYPH, link_style)
        hidden = 0
        taken: set[tuple[int, int]] = set()
        # dead first so a live UAV on the same cell wins
        for a in sorted(placed, key=lambda a: (a.alive, a.id)):
            c, r = cells[a.id]
            if not proj.inside(c, r):  # cannot happen by construction; never crash on it
                continue
            if (c, r) in taken:
                hidden += 1
            taken.add((c, r))
            if a.alive:
                style = Style(color=agent_colour(a.id), bold=True, dim=a.stale)
                grid[r][c] = (heading_glyph(a.yaw_rad or 0.0), style)
            else:
                grid[r][c] = (DEAD_GLYPH, Style(color="red", bold=True))
        return grid, proj, hidden

    def scale_bar(self, proj: MapProjection, cols: int, hidden: int) -> Text:
        length_m = _nice_length(proj.m_per_col * max(cols // 4, 2))
        n = max(round(length_m / proj.m_per_col), 2)
        bar = Text("├" + "─" * (n - 2) + "┤", style="bold")
        bar.append(f" {length_m:g} m", style="bold")
        bar.append(f"   1 col = {proj.m_per_col:.2g} m · N↑", style="dim")
        if hidden:
            bar.append(f" · {hidden} overlapping", style="dim")
        return bar

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        cols = options.max_width
        rows = options.height or options.max_height or 20
        s = self.snapshot
        if not any(a.x_m is not None for a in s.agents):
            msg = "no agents" if not s.agents else "no positions yet (waiting for truth)"
            pad = max(rows - 1, 0) // 2
            yield from (Segment.line() for _ in range(pad))
            yield Text(msg, style="dim", justify="center")
            return
        map_rows = max(rows - 1, 1)
        grid, proj, hidden = self.layout_grid(cols, map_rows)
        for row in grid:
            # one segment per run of equal style: far fewer segments for rich to process
            run_chars: list[str] = []
            run_style = row[0][1] if row else None
            for ch, style in row:
                if style != run_style:
                    yield Segment("".join(run_chars), run_style)
                    run_chars, run_style = [], style
                run_chars.append(ch)
            yield Segment("".join(run_chars), run_style)
            yield Segment.line()
        yield self.scale_bar(proj, cols, hidden)

    def title(self) -> str:
        s = self.snapshot
        n = sum(1 for a in s.agents if a.x_m is not None)
        if not self.show_links:
            links = "links off"
        elif s.links_source == "none":
            links = "no link data"
        else:
            d_p = f" ≤ {s.d_p_m:g} m" if s.d_p_m is not None else ""
            src = {"uvdar": "UVDAR", "radio": "radio" + d_p,
                   "range": "D_p" + d_p}.get(s.links_source, s.links_source)
            links = f"{len(s.links)} links: {src}"
        return f"map · {n} UAVs · {links}"


# -- agent table -------------------------------------------------------------------------


def _problem_rank(a: AgentView) -> int:
    if not a.alive:
        return 0
    if a.faults:
        return 1
    if a.stale:
        return 2
    return 3


AGENT_COLUMNS: tuple[tuple[str, int, str], ...] = (
    ("id", 3, "<"), ("state", 9, "<"), ("x m", 6, ">"), ("y m", 6, ">"), ("z m", 4, ">"),
    ("hdg°", 4, ">"), ("v m/s", 5, ">"), ("nbr", 3, ">"), ("age s", 5, ">"), ("faults", 0, "<"))
"""(header, width, alignment) of the agent table's columns; faults (0) takes what is left."""


def _cell(text: str, width: int, align: str) -> str:
    if len(text) > width:
        text = text[:max(width - 1, 0)] + "…" if width > 0 else ""
    return format(text, f"{align}{width}")


def _agent_cells(a: AgentView) -> list[tuple[str, str]]:
    """(text, style) per column."""
    if not a.alive:
        state = ("LOST", "bold red")
    elif a.stale:
        state = (a.state or "?", "yellow")
    else:
        state = (a.state or "—", "")
    faults = list(a.faults)
    if a.stale and a.ref_age_s is not None:
        faults.insert(0, f"silent {a.ref_age_s:.1f} s")
    # how many first: a cell cut to its width keeps the count (a review: " +2" after the
    # first fault's whole text was the first thing cut)
    fault_text = ((f"+{len(faults) - 1} " if len(faults) > 1 else "") + faults[0]
                  if faults else "")
    slow_input = a.input_age_s is not None and a.input_age_s > 1.0
    return [(str(a.id), f"bold {agent_colour(a.id)}"), state,
            (_fmt(a.x_m, ".1f"), ""), (_fmt(a.y_m, ".1f"), ""), (_fmt(a.z_m, ".1f"), ""),
            (_fmt(None if a.yaw_rad is None else _deg(a.yaw_rad), ".0f"), ""),
            (_fmt(a.speed_mps, ".2f"), ""), (_fmt(a.neighbours, "d"), ""),
            (_fmt(a.input_age_s, ".1f"), "yellow" if slow_input else ""),
            (fault_text, "red")]


class AgentTable:
    """One row per agent, as many as fit; then a '… N more' line. Agents with problems
    (dead, faulted, silent) come first so truncation never hides them; the rest by id.

    Drawn as fixed-width text lines rather than a rich Table: at 5 Hz with 100 agents
    a Table's measuring and wrapping cost most of the dashboard's CPU."""

    def __init__(self, snapshot: Snapshot) -> None:
        self.snapshot = snapshot

    @staticmethod
    def rows_that_fit(height: int, n_agents: int) -> int:
        """Agent rows shown in ``height`` lines (header and rule take 2, '… more' 1)."""
        room = max(height - 2, 1)
        return n_agents if n_agents <= room else max(room - 1, 1)

    @staticmethod
    def _line(cells: Sequence[tuple[str, str]], width: int) -> Text:
        fixed = sum(w for _, w, _ in AGENT_COLUMNS) + len(AGENT_COLUMNS) - 1
        line = Text(no_wrap=True, overflow="crop", end="")
        for n, ((text, style), (_, w, align)) in enumerate(zip(cells, AGENT_COLUMNS,
                                                                strict=True)):
            if n:
                line.append(" ")
            line.append(_cell(text, w or max(width - fixed, 0), align), style=style)
        return line

    def lines(self, width: int, max_rows: int) -> list[Text]:
        header_cells = [(name, "bold") for name, _, _ in AGENT_COLUMNS]
        out = [self._line(header_cells, width), Text("─" * width, style="dim", end="")]
        agents = sorted(self.snapshot.agents, key=lambda a: (_problem_rank(a), a.id))
        shown = agents[:max_rows]
        out.extend(self._line(_agent_cells(a), width) for a in shown)
        rest = agents[len(shown):]
        if rest:
            alive = sum(1 for a in rest if a.alive)
            out.append(Text(f"… {len(rest)} more ({alive} alive, {len(rest) - alive} lost)",
                            style="dim", no_wrap=True, end=""))
        return out

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        agents = self.snapshot.agents
        if not agents:
            yield Text("no agents", style="dim", justify="center")
            return
        height = options.height or options.max_height or 25
        for line in self.lines(options.max_width, self.rows_that_fit(height, len(agents))):
            yield line
            yield Segment.line()


# -- order -------------------------------------------------------------------------------


class OrderChart:
    """psi over time as a block sparkline (0..1, newest on the right), then psi, mu and t*."""

    def __init__(self, snapshot: Snapshot) -> None:
        self.snapshot = snapshot

    def summary(self) -> Text:
        s = self.snapshot
        t = Text(no_wrap=True, overflow="ellipsis")
        if s.psi_now is None and not s.psi_series:
            t.append("psi —", style="bold")
            t.append(f"  (not swarming yet; phase {s.phase or '?'})", style="dim")
            return t
        psi = s.psi_now if s.psi_now is not None else s.psi_series[-1]
        t.append(f"psi {_fmt(psi, '.2f')}", style="bold")  # (None: frames missed)
        t.append(f"  mu {_fmt(s.mu, '.2f')}  t* {_fmt(s.t_star_s, '.0f')} s")
        return t

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        height = options.height or options.max_height or 6
        width = options.max_width
        chart_rows = max(height - 1, 1)
        label_w = 4
        series = self.snapshot.psi_series[-max(width - label_w, 1):]
        # a missing sample (None: its frames never came) is a blank column
        levels = [0.0 if v is None else max(0.0, min(1.0, v)) * chart_rows * 8
                  for v in series]
        for r in range(chart_rows):
            base = (chart_rows - 1 - r) * 8  # eighths below this row
            label = "1.0 " if r == 0 else ("0.0 " if r == chart_rows - 1 else "    ")
            line = Text(label, style="dim")
            line.append("".join(SPARK_BLOCKS[int(min(max(lv - base, 0), 8))] for lv in levels),
                        style="green")
            yield line
        yield self.summary()


# -- network -----------------------------------------------------------------------------


def network_panel_body(s: Snapshot, max_links: int = 5) -> RenderableType:
    n = s.network
    if n is None:
        return Text("no netem stats yet", style="dim")
    lines = Text()
    lines.append(f"sent {n.sent:,}  delivered {n.delivered:,} ")
    ratio = n.delivery_ratio
    lines.append(f"({100 * ratio:.1f}%)\n",
                 style="green" if ratio >= 0.9 else ("yellow" if ratio >= 0.5 else "red"))
    lines.append(f"lost {n.lost:,}")
    if n.lost_by_cause:
        lines.append(": " + ", ".join(f"{c} {k:,}" for c, k in n.lost_by_cause[:4]))
    lines.append("\n")
    lines.append(f"dup {n.duplicated:,}  corrupt {n.corrupted:,}\n")
    lines.append(f"latency {_fmt(None if n.latency_s is None else n.latency_s * 1e3, '.1f')} ms")
    if n.latency_p95_s is not None:
        lines.append(f" (p95 {n.latency_p95_s * 1e3:.1f} ms)")
    lines.append("\n")
    if n.worst_links:
        lines.append(f"worst links (of {n.links}):\n", style="bold")
        for link in n.worst_links[:max_links]:
            lines.append(f" {link.src:>3}->{link.dst:<3} {100 * link.delivery_ratio:5.1f}% "
                         f"of {link.sent:,}"
                         + (f"  {link.latency_s * 1e3:.1f} ms" if link.latency_s is not None
                            else "") + "\n")
    lines.rstrip()
    lines.no_wrap = True
    lines.overflow = "ellipsis"
    return lines


# -- events ------------------------------------------------------------------------------


def events_panel_body(s: Snapshot, max_lines: int = 50) -> RenderableType:
    if not s.events:
        return Text("no events yet", style="dim")
    out = Text(no_wrap=True, overflow="ellipsis")
    for e in s.events[:max_lines]:
        out.append(f"{e.t_s:6.1f}s ", style="dim")
        out.append(f"{e.kind:<9}", style=EVENT_STYLES.get(e.kind, ""))
        if e.id >= 0:
            out.append(f" #{e.id}", style=f"bold {agent_colour(e.id)}")
        out.append(f" {e.text}\n")
    out.rstrip()
    return out


# -- the whole screen --------------------------------------------------------------------


def render(snapshot: Snapshot, size: tuple[int, int] = (120, 40),
           show_links: bool = True) -> Layout:
    """The full dashboard for a terminal of ``size`` = (columns, rows)."""
    width, height = size
    s = snapshot
    root = Layout(name="root")
    bottom_h = 12 if height >= 34 else (9 if height >= 24 else 0)
    parts = [Layout(header(s), name="header", size=3), Layout(name="middle")]
    if bottom_h:
        parts.append(Layout(name="bottom", size=bottom_h))
    root.split_column(*parts)
    swarm_map = SwarmMap(s, show_links)
    map_panel = Panel(swarm_map, title=swarm_map.title(), title_align="left", padding=(0, 0))
    n_agents = len(s.agents)
    agents_panel = Panel(AgentTable(s), title=f"agents ({n_agents})", title_align="left",
                         padding=(0, 0))
    if width >= 100:
        table_w = max(58, min(72, width - 44)) if width < 150 else width // 2
        root["middle"].split_row(Layout(map_panel, name="map"),
                                 Layout(agents_panel, name="agents", size=table_w))
    else:
        root["middle"].split_column(Layout(map_panel, name="map"),
                                    Layout(agents_panel, name="agents"))
    if bottom_h:
        # attached while the UAVs swarmed: psi, mu and t* are of what it saw, not the report's
        since = (f" (since t {s.order_since_s:.1f} s)" if s.order_since_s is not None else "")
        order = Panel(OrderChart(s), title=f"order{since}", title_align="left")
        network = Panel(network_panel_body(s, max_links=max(bottom_h - 7, 1)),
                        title="network", title_align="left")
        events = Panel(events_panel_body(s), title="events (newest first)", title_align="left")
        if width >= 100:
            root["bottom"].split_row(Layout(order, name="order", size=max(30, width // 4)),
                                     Layout(network, name="network", size=max(38, width // 3)),
                                     Layout(events, name="events"))
        else:
            root["bottom"].split_row(Layout(order, name="order"), Layout(events, name="events"))
    return root

