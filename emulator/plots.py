"""The thesis's figures for one run: order over time (Fig. 6/9), XY paths with headings (Fig. 7/8)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def order_plot(report: dict[str, Any], path: Path) -> None:
    series = report.get("order_series") or []
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=110)
    if series:
        t = [s[0] for s in series]
        # a missing sample (null: the log lost its frames) breaks the line, drawn as nothing
        psi = [float("nan") if s[1] is None else s[1] for s in series]
        ax.plot(t, psi, color="tab:blue", lw=1.4, label=r"order $\psi$")
        mu = report.get("order_steady_state") or 0.0
        ax.axhline(mu, color="tab:green", ls="--", lw=1,
                   label=rf"$\bar\mu$ = {mu:.3f} (last 100 s)")
        ts = report.get("settling_time_s")
        if ts is not None:
            ax.axvline(ts, color="tab:red", ls=":", lw=1, label=f"t* = {ts:.0f} s")
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("time since start of swarming (s)")
    ax.set_ylabel(r"$\psi$")
    ax.set_title(f"{report.get('scenario', '')}: {report.get('n_agents')} UAVs, "
                 f"{report.get('sensing')}, seed {report.get('seed')}")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[1]:  # none for a run stopped before swarming
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


#: UAVs named in the trajectories' legend (tab10: a colour each); more get one line of text
LEGEND_MAX = 10


def trajectories_plot(trajectories: dict[int, list[tuple[float, float, float, float]]],
                      report: dict[str, Any], path: Path, arrow_every_s: float = 20.0) -> None:
    fig = trajectories_figure(trajectories, arrow_every_s)
    fig.savefig(path)
    plt.close(fig)


def trajectories_figure(trajectories: dict[int, list[tuple[float, float, float, float]]],
                        arrow_every_s: float = 20.0) -> Any:
    """The XY paths figure (not saved): a legend naming each UAV up to LEGEND_MAX of them."""
    fig, ax = plt.subplots(figsize=(6, 6), dpi=110)
    cmap = plt.get_cmap("tab10")
    for idx, (agent, points) in enumerate(sorted(trajectories.items())):
        if not points:
            continue
        color = cmap(idx % 10)
        xs = [p[1] for p in points]
        ys = [p[2] for p in points]
        ax.plot(xs, ys, color=color, lw=1.0, label=f"UAV {agent}")
        next_t = points[0][0]
        for t, x, y, yaw in points:
            if t >= next_t:
                ax.arrow(x, y, 1.2 * math.cos(yaw), 1.2 * math.sin(yaw), color=color,
                         head_width=0.5, length_includes_head=True)
                next_t = t + arrow_every_s
        ax.plot(xs[0], ys[0], "o", color=color, ms=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("trajectories (arrows: heading every 20 s)")
    ax.grid(alpha=0.3)
    if 0 < len(trajectories) <= LEGEND_MAX:
        ax.legend(fontsize=8)
    elif trajectories:  # a legend of 100 lines in 10 colours says nothing and costs seconds
        ax.text(0.01, 0.01, f"{len(trajectories)} UAVs (colours repeat every 10; "
                "o: start)", transform=ax.transAxes, fontsize=8)
    fig.tight_layout()
    return fig
