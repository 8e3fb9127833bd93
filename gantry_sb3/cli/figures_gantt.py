"""Gantt charts of event traces (``gantry-sb3 plot --gantt TRACE [TRACE ...]``).

One panel per trace, the panels one above the other on a shared time axis (the learned agents
over FIFO on the same seed, say). In each panel one row per loader, its actions coloured by
kind (an invalid action, a no-op, in grey) and the time it stood blocked by a neighbour
hatched over them; one row per machine, coloured while processing, holding a finished part
that waits for pick-up, or failed (empty: blank); a last row with a tick per delivery at
Conveyor_Out. Rendered on matplotlib's Agg canvas, never pyplot.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from gantry_sb3.sim.trace import Timeline

if TYPE_CHECKING:
    from matplotlib.figure import Figure

ACTION_COLORS = {
    "drive": "#4c78a8",
    "load": "#54a24b",
    "unload": "#f58518",
    "wait": "#d8d8d8",
    "invalid": "#8c8c8c",
}
MACHINE_COLORS = {"processing": "#72b7b2", "finished": "#eeca3b", "failed": "#e45756"}
MACHINE_LABELS = {
    "processing": "machine processing",
    "finished": "finished, waiting for pick-up",
    "failed": "machine failed",
}
BAR = 0.7  # height of a bar, rows are 1 apart
EDGE = {"edgecolors": "white", "linewidth": 0.4}  # so that two drives in a row stay two bars


def _title(tl: Timeline) -> str:
    h = tl.header
    where = h.meta.get("source")
    seed = f", seed {h.seed}" if h.seed is not None else ""
    rate = tl.delivered_total * 3600.0 / tl.episode_end if tl.episode_end > 0 else 0.0
    return (
        f"{h.label}{f' on {where}' if where else ''}{seed}: {len(tl.deliveries)} parts "
        f"delivered in {tl.start:g}-{tl.end:g} s ({rate:.1f}/h over the {tl.episode_end:g} s episode)"
    )


def _panel(ax: object, tl: Timeline) -> None:
    h = tl.header
    rows: list[str] = []
    y = 0.0
    # Top to bottom: loaders, machines, deliveries (matplotlib's y grows upwards: invert later).
    for i, lt in enumerate(tl.loaders):
        rows.append(f"loader {i + 1}")
        for kind in ("drive", "load", "unload", "wait"):
            spans = [(t0, t1 - t0) for t0, t1, k, valid in lt.actions if k == kind and valid]
            if spans:
                ax.broken_barh(spans, (y - BAR / 2, BAR), facecolors=ACTION_COLORS[kind], **EDGE)
        noops = [(t0, t1 - t0) for t0, t1, _, valid in lt.actions if not valid]
        if noops:
            ax.broken_barh(noops, (y - BAR / 2, BAR), facecolors=ACTION_COLORS["invalid"], **EDGE)
        if lt.blocked:
            ax.broken_barh(
                [(t0, t1 - t0) for t0, t1 in lt.blocked],
                (y - BAR / 2, BAR),
                facecolors="none",
                edgecolors="black",
                hatch="////",
                linewidth=0.6,
            )
        y += 1
    for s, spans in tl.machines.items():
        rows.append(h.stations[s])
        for state, color in MACHINE_COLORS.items():
            bars = [(t0, t1 - t0) for t0, t1, st in spans if st == state]
            if bars:
                ax.broken_barh(bars, (y - BAR / 2, BAR), facecolors=color)
        y += 1
    rows.append("deliveries")
    if tl.deliveries:
        ax.plot(tl.deliveries, [y] * len(tl.deliveries), "|", color="black", ms=10, mew=1.5)
    ax.set_yticks(range(len(rows)), rows)
    ax.set_ylim(len(rows) - 0.5, -0.5)
    ax.set_xlim(tl.start, tl.end)
    ax.grid(True, axis="x", alpha=0.3)
    ax.set_title(_title(tl), fontsize=10, loc="left")


def plot_gantt(timelines: Sequence[Timeline], path: Path) -> Figure:
    """Write the Gantt chart of ``timelines`` (one panel each, same time axis) to ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    heights = [len(tl.loaders) + len(tl.machines) + 1 for tl in timelines]
    fig = Figure(figsize=(13.0, 1.2 + sum(0.32 * r + 0.6 for r in heights)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(timelines), 1, sharex=True, squeeze=False, height_ratios=heights)[:, 0]
    for ax, tl in zip(axes, timelines, strict=True):
        _panel(ax, tl)
    axes[-1].set_xlabel("simulated time (s)")
    handles = [Patch(facecolor=c, label=k if k != "invalid" else "invalid (no-op)")
               for k, c in ACTION_COLORS.items()]  # fmt: skip
    handles.append(Patch(facecolor="white", edgecolor="black", hatch="////", label="blocked"))
    handles += [Patch(facecolor=c, label=MACHINE_LABELS[k]) for k, c in MACHINE_COLORS.items()]
    fig.legend(handles=handles, loc="outside lower center", ncols=5, fontsize=9)
    fig.savefig(path, dpi=110)
    return fig
