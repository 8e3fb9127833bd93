"""``gantry-sb3 replay``: an event trace as a self-contained HTML page that animates the line.

The page (template ``replay.html`` beside this module) holds the trace's intervals as JSON and
draws them in SVG with a few lines of JavaScript: the track and its stations, the loaders
moving and carrying, each machine's state, a clock and a parts counter, with play and pause,
a speed choice and a time slider. It loads nothing from the network.
"""

from __future__ import annotations

import html
import json
import math
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from gantry_sb3.cli.options import fail

if TYPE_CHECKING:
    from gantry_sb3.sim.trace import Timeline

SPEED = 10.0  # simulated seconds per second of playback, at the start


def _t(x: float) -> float:
    return round(x, 3)  # a millisecond is finer than any frame


def replay_data(tl: Timeline, speed: float = SPEED) -> dict[str, Any]:
    """What the page draws, in compact arrays sorted by time (see the template's script)."""
    from gantry_sb3.sim.trace import KINDS, STATES

    h = tl.header
    kind_index = {k: i for i, k in enumerate(KINDS)}
    state_index = {s: i for i, s in enumerate(STATES)}
    where = h.meta.get("source")
    rate = tl.delivered_total * 3600.0 / tl.episode_end if tl.episode_end > 0 else 0.0
    return {
        "title": f"{h.label}{f' on {where}' if where else ''}",
        "info": (
            f"seed {h.seed}, {tl.episode_end:g} simulated seconds, {tl.delivered_total} parts "
            f"delivered ({rate:.1f}/h); {h.n_loaders} loader(s), {len(h.machines)} machines"
        ),
        "end": tl.episode_end,
        "speed": speed,
        "kinds": list(KINDS),
        "states": list(STATES),
        "stations": [
            {"name": name, "x": x, "step": step}
            for name, x, step in zip(h.stations, h.position, h.station_step, strict=True)
        ],
        "areas": [list(a) for a in h.areas],
        "loaders": [
            {
                "start": start,
                "moves": [[_t(d), _t(a), f, to] for d, a, f, to in lt.moves],
                "grip": [[_t(t), part] for t, part in lt.gripper],
                "acts": [[_t(t0), _t(t1), kind_index[k], valid] for t0, t1, k, valid in lt.actions],
                "blocks": [[_t(t0), _t(t1)] for t0, t1 in lt.blocked],
            }
            for start, lt in zip(h.start_stations, tl.loaders, strict=True)
        ],
        "machines": {
            str(s): [[_t(t0), _t(t1), state_index[st]] for t0, t1, st in spans]
            for s, spans in tl.machines.items()
        },
        "queue": [[_t(t), n] for t, n in tl.queue],
        "deliveries": [_t(t) for t in tl.deliveries],
    }


def render_replay(tl: Timeline, speed: float = SPEED) -> str:
    """The whole page as text."""
    template = resources.files("gantry_sb3.cli").joinpath("replay.html").read_text("utf-8")
    data = replay_data(tl, speed)
    # Inside <script>, "</" could end the element: JSON allows "<\/" for it.
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    return template.replace(
        "__TITLE__", html.escape(f"gantry-sb3 replay: {data['title']}")
    ).replace("__DATA__", payload)


def replay_command(
    trace: Annotated[
        Path, typer.Argument(help="a trace file (simulate/evaluate --trace)", show_default=False)
    ],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="the HTML file (default: the trace's name with .html)"),
    ] = None,
    speed: Annotated[
        float, typer.Option(help="simulated seconds per second of playback at the start")
    ] = SPEED,
) -> None:
    """Write a self-contained HTML page that replays a trace: the line, loaders, machines, clock."""
    from gantry_sb3.learning.rundir import atomic_write_text
    from gantry_sb3.sim.trace import TraceError, read_timeline

    if not (math.isfinite(speed) and speed > 0):
        fail(f"--speed must be a positive finite number, got {speed}")
    if out is None:
        out = trace.with_name(trace.name.removesuffix(".jsonl") + ".html")
    if out.is_dir():
        fail(f"-o {out} is a directory: name the HTML file")
    if out.resolve() == trace.resolve():
        fail(f"-o {out} is the trace itself: name another file")
    if not out.parent.is_dir():
        fail(f"cannot write {out}: no directory {out.parent}")
    try:
        page = render_replay(read_timeline(trace), speed)
    except TraceError as exc:
        fail(str(exc))
    try:
        atomic_write_text(out, page)  # a failed write leaves no half page
    except OSError as exc:
        fail(f"cannot write {out}: {exc.strerror or exc}")
    typer.echo(f"wrote {out}")
