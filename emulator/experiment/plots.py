"""Experiment figures: each metric against each grid key (median line, IQR band, one line
per value of the other keys), and for a two-key grid a heatmap of the success rate and the
median order (one per variant)."""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from emulator.experiment.spec import Experiment  # noqa: E402
from emulator.experiment.tables import MU, Row  # noqa: E402


def _label(v: Any) -> str:
    return json.dumps(v, separators=(",", ":")) if isinstance(v, (list, dict)) else str(v)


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
            xs = list(dict.fromkeys(value(c, key) for c in rows))
            others = [k for k in keys if k != key]
            groups: dict[tuple[str, ...], list[Row]] = {}
            for r in ok:
                groups.setdefault(tuple(_label(value(r, k)) for k in others), []).append(r)
            numeric = _numeric(xs)
            pos = {_label(x): (float(x) if numeric else float(i)) for i, x in enumerate(xs)}
            fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=110)
            for gi, (gkey, grs) in enumerate(groups.items()):  # in cell order
                px, med, q1, q3 = [], [], [], []
                for x in xs:
                    vals = [r.metrics.get(metric) for r in grs if _label(value(r, key)) == _label(x)]
                    vals = [float(v) for v in vals if v is not None]
                    if vals:
                        px.append(pos[_label(x)])
                        a, m, b = np.percentile(vals, [25, 50, 75])
                        med.append(m), q1.append(a), q3.append(b)
                color = plt.get_cmap("tab10")(gi % 10)
                lab = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in zip(others, gkey, strict=True))
                ax.plot(px, med, "o-", color=color, lw=1.4, ms=4, label=lab or "median")
                ax.fill_between(px, q1, q3, color=color, alpha=0.2, lw=0)
            if not numeric:
                ax.set_xticks([pos[_label(x)] for x in xs], [_label(x) for x in xs],
                              rotation=20 if len(xs) > 4 else 0)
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


def _heatmap(exp: Experiment, cells: Sequence[Mapping[str, Any]], variant: str | None,
             folder: Path) -> str:
    (kx, xs), (ky, ys) = exp.grid  # first key across, second key up
    grids = {f"success rate (mu >= {exp.success_mu:.2g})": np.full((len(ys), len(xs)), np.nan),
             "median mu": np.full((len(ys), len(xs)), np.nan)}
    resolved_x = list(dict.fromkeys(_label(c["grid"][kx]) for c in cells))
    resolved_y = list(dict.fromkeys(_label(c["grid"][ky]) for c in cells))
    for c in cells:
        i = resolved_y.index(_label(c["grid"][ky]))
        j = resolved_x.index(_label(c["grid"][kx]))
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
                    ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=7,
                            color="white" if m[i, j] < 0.6 else "black")
        ax.set_xticks(range(len(resolved_x)), resolved_x, fontsize=8)
        ax.set_yticks(range(len(resolved_y)), resolved_y, fontsize=8)
        ax.set_xlabel(kx)
        ax.set_ylabel(ky)
        ax.set_title(title, fontsize=10)
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(f"{exp.name}" + (f" [{variant}]" if variant else "")
                 + f": {len(exp.seeds)} seeds per cell", fontsize=10)
    fig.tight_layout()
    name = "heatmap" + (f"_{_safe(variant)}" if variant else "") + ".png"
    fig.savefig(folder / name)
    plt.close(fig)
    return name
