"""Experiment figures: each metric against each grid key (median line, IQR band, one line
per value of the other keys), and for a two-key grid a heatmap of the success rate and the
median order (one per variant).

A key whose values are all numbers is a numeric axis; any other (text, true/false, a list
such as a partition, a fault table) is categorical: one tick per distinct value, in cell
order, labelled by its compact text (:func:`~emulator.experiment.spec.value_text`).
"""

from __future__ import annotations

import re
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from emulator.experiment.spec import Experiment, value_key, value_text  # noqa: E402
from emulator.experiment.tables import MU, Row  # noqa: E402

_label = value_text
LABEL_WIDTH = 24  # a longer tick label wraps onto more lines ...
LABEL_MAX = 72  # ... and past this it is cut (the tables hold every value in full)


def distinct(values: Sequence[Any]) -> list[Any]:
    """The distinct values in first-seen order (lists and tables are not hashable)."""
    seen: dict[str, Any] = {}
    for v in values:
        seen.setdefault(value_key(v), v)
    return list(seen.values())


def _wrap(text: str) -> str:
    """Lines of at most LABEL_WIDTH characters, broken after a comma where one is."""
    lines = [""]
    for piece in re.split(r"(?<=,)", _short(text, LABEL_MAX)):
        for chunk in textwrap.wrap(piece, LABEL_WIDTH, break_long_words=True) or [piece]:
            if lines[-1] and len(lines[-1]) + len(chunk) > LABEL_WIDTH:
                lines.append("")
            lines[-1] += chunk
    return "\n".join(lines)


def tick_label(v: Any) -> str:
    """A category's tick: its compact text, wrapped past 24 characters (after a comma
    where it can), cut past 72."""
    return _wrap(value_text(v))


def axis(values: Sequence[Any]) -> tuple[bool, list[float], list[str]]:
    """Where each distinct value sits on a plot's axis: (numeric?, positions, tick labels).
    Numbers at their value; anything else a category at 0, 1, 2, ... in first-seen order."""
    xs = distinct(values)
    numeric = _numeric(xs)
    return numeric, [float(x) if numeric else float(i) for i, x in enumerate(xs)], \
        [tick_label(x) for x in xs]


def _short(text: str, width: int = 40) -> str:
    return text if len(text) <= width else text[:width - 3] + "..."


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text)


def write_all(exp: Experiment, rows: Sequence[Row], summary: Sequence[Mapping[str, Any]],
              folder: Path) -> list[str]:
    """Write every figure; returns their file names (for summary.md)."""
    folder.mkdir(parents=True, exist_ok=True)
    names: list[str] = []
    ok = [r for r in rows if r.status == "ok"]
    # the variant acts as one more (categorical) key
    keys: list[str] = list(exp.grid_keys) + (["variant"] if exp.variants else [])
    if not ok or not keys:
        return names

    def value(r: Row, key: str) -> Any:
        return r.variant if key == "variant" else dict(r.grid)[key]

    for metric in exp.metrics:
        for key in keys:
            xs = distinct([value(c, key) for c in rows])
            others = [k for k in keys if k != key]
            groups: dict[tuple[str, ...], list[Row]] = {}
            for r in ok:
                groups.setdefault(tuple(_label(value(r, k)) for k in others), []).append(r)
            numeric, positions, ticks = axis(xs)
            pos = {value_key(x): p for x, p in zip(xs, positions, strict=True)}
            fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=110)
            for gi, (gkey, grs) in enumerate(groups.items()):  # in cell order
                px, med, q1, q3 = [], [], [], []
                for x in xs:
                    vals = [r.metrics.get(metric) for r in grs
                            if value_key(value(r, key)) == value_key(x)]
                    vals = [float(v) for v in vals if v is not None]
                    if vals:
                        px.append(pos[value_key(x)])
                        a, m, b = np.percentile(vals, [25, 50, 75])
                        med.append(m), q1.append(a), q3.append(b)
                color = plt.get_cmap("tab10")(gi % 10)
                lab = ", ".join(f"{k.split('.')[-1]}={_short(v)}"
                                for k, v in zip(others, gkey, strict=True))
                ax.plot(px, med, "o-", color=color, lw=1.4, ms=4, label=lab or "median")
                ax.fill_between(px, q1, q3, color=color, alpha=0.2, lw=0)
            if not numeric:
                ax.set_xticks(positions, ticks, rotation=20 if len(xs) > 4 else 0,
                              fontsize=8 if any("\n" in t for t in ticks) else None)
            ax.set_xlabel(key)
            ax.set_ylabel(metric)
            ax.set_title(f"{exp.name}: {metric} vs {key} (median, IQR band)", fontsize=9)
            ax.grid(alpha=0.3)
            if len(groups) > 1 or others:
                ax.legend(fontsize=7, loc="best")
            fig.tight_layout()
            name = f"{_safe(metric)}_vs_{_safe(key)}.png"
            fig.savefig(folder / name)
            plt.close(fig)
            names.append(name)
    if len(exp.grid_keys) == 2:
        for variant in ([v for v, _ in exp.variants] or [None]):
            names.append(_heatmap(exp, [c for c in summary if c["variant"] == variant], variant, folder))
    return names


def heatmap_title(exp: Experiment, cells: Sequence[Mapping[str, Any]], variant: str | None) -> str:
    """What the squares are over: the runs that completed (``ok``) in each cell, out of
    the seeds asked (a review: "6 seeds per cell" over cells of 1 and 2 runs)."""
    n = len(exp.seeds)
    oks = [int(c["ok"]) for c in cells] or [0]
    lo, hi = min(oks), max(oks)
    seeds = f"{n} seed{'s' if n != 1 else ''} per cell"
    if lo == hi == n:
        what = seeds
    else:
        what = (f"{lo}" if lo == hi else f"{lo}-{hi}") + f" of {seeds} completed"
        what += " (n in each square)" if lo != hi else ""
    return f"{exp.name}" + (f" [{variant}]" if variant else "") + f": {what}"


def _heatmap(exp: Experiment, cells: Sequence[Mapping[str, Any]], variant: str | None,
             folder: Path) -> str:
    (kx, xs), (ky, ys) = exp.grid  # first key across, second key up
    grids = {f"success rate (mu >= {exp.success_mu:.2g})": np.full((len(ys), len(xs)), np.nan),
             "median mu": np.full((len(ys), len(xs)), np.nan)}
    resolved_x = list(dict.fromkeys(_label(c["grid"][kx]) for c in cells))
    resolved_y = list(dict.fromkeys(_label(c["grid"][ky]) for c in cells))
    n_ok = np.zeros((len(ys), len(xs)), dtype=int)
    one_uav = np.zeros((len(ys), len(xs)), dtype=bool)  # order 1 by definition: said so
    for c in cells:
        i = resolved_y.index(_label(c["grid"][ky]))
        j = resolved_x.index(_label(c["grid"][kx]))
        n_ok[i, j] = c["ok"]
        one_uav[i, j] = c.get("n_uavs") == 1
        rate = c["success_rate"]
        med = c["metrics"][MU]["median"]
        g = list(grids.values())
        g[0][i, j] = np.nan if rate is None else rate
        g[1][i, j] = np.nan if med is None else med
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), dpi=110)
    for ax, (title, m) in zip(axes, grids.items(), strict=True):
        im = ax.imshow(m, origin="lower", vmin=0, vmax=1, cmap="viridis", aspect="auto")
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                if np.isfinite(m[i, j]):
                    n = f"\nn={n_ok[i, j]}" if len({int(c["ok"]) for c in cells}) > 1 else ""
                    n += "\n1 UAV" if one_uav[i, j] else ""
                    ax.text(j, i, f"{m[i, j]:.2f}{n}", ha="center", va="center", fontsize=7,
                            color="white" if m[i, j] < 0.6 else "black")
        ax.set_xticks(range(len(resolved_x)), [_wrap(t) for t in resolved_x], fontsize=8)
        ax.set_yticks(range(len(resolved_y)), [_wrap(t) for t in resolved_y], fontsize=8)
        ax.set_xlabel(kx)
        ax.set_ylabel(ky)
        ax.set_title(title, fontsize=10)
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(heatmap_title(exp, cells, variant), fontsize=10)
    fig.tight_layout()
    name = "heatmap" + (f"_{_safe(variant)}" if variant else "") + ".png"
    fig.savefig(folder / name)
    plt.close(fig)
    return name
