"""One place that builds line backends from config.

The layers above (views, evaluation, CLI, plots) get their line from :func:`make_line` and see
it only through the :class:`~gantry_sb3.sim.backend.LineBackend` protocol, so a second backend
(an external digital twin, say) is chosen here and nowhere else.
"""

from __future__ import annotations

from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.backend import LineBackend
from gantry_sb3.sim.line import Line


def make_line(config: LineConfig, seed: int | None = None) -> LineBackend:
    """The backend for ``config``, reset to an episode of ``seed``: today the built-in event loop."""
    return Line(config, seed)
