"""``gantry-sb3 serve``: trained models (or any controller) answer the twin's queries.

One episode at a time, in the calling thread: the line is an
:class:`~gantry_sb3.sim.external.ExternalLine` whose every loader has a player, so the request
loop (:class:`~gantry_sb3.sim.episode.Episode`) answers each query on the spot, greedy and
masked for the models (:func:`serving_controller`), exactly as in ``evaluate``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.learning.players import GlobalModelController, ModelCoPlayer, PerLoader
from gantry_sb3.sim.backend import Controller, LineStats
from gantry_sb3.sim.episode import Episode
from gantry_sb3.sim.external import ExternalLine, ExternalLink


def serving_controller(models: Sequence[Any], env_config: EnvConfig, sarl: bool) -> Controller:
    """The models as one controller, greedy with masks (the players of ``evaluate``)."""
    if sarl:
        return GlobalModelController(models[0], env_config)
    return PerLoader(
        [ModelCoPlayer(m, i, env_config, deterministic=True) for i, m in enumerate(models)]
    )


def serve_episodes(
    link: ExternalLink,
    controller: Controller,
    on_episode: Callable[[str, LineStats], None] | None = None,
) -> None:
    """Answer the twin's episodes with ``controller`` until ``link`` is closed; after each one
    (ended or dropped) ``on_episode(episode id, stats)``."""
    line = ExternalLine(link)
    episode = Episode(line, math.inf, [controller] * line.n_loaders)
    while not link.closed:
        episode.start(None)
        episode.next_decision()  # every loader has a player: returns at the episode's end
        if line.episode_id is not None and on_episode is not None:
            on_episode(line.episode_id, line.stats())
