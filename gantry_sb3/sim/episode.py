"""The one request loop: an episode of a line, served request by request up to its horizon.

Every way of running a line goes through :class:`Episode`: hand-written controllers for all
loaders (:func:`run_episode`), per-agent views with co-players, the single-agent view and the
PettingZoo environment. Loaders that have a *player* (a :class:`~gantry_sb3.sim.backend.Controller`)
are answered on the spot; :meth:`Episode.next_decision` returns the next requesting loader that
has none, whose decision comes from outside (an agent), or -1 at the horizon.
"""

from __future__ import annotations

from collections.abc import Sequence

from gantry_sb3.sim.backend import Controller, LineBackend, LineStats


class Episode:
    """One episode of ``line`` up to ``horizon`` simulated seconds. See the module docstring."""

    def __init__(
        self,
        line: LineBackend,
        horizon: float,
        players: Sequence[Controller | None] | None = None,
    ) -> None:
        self.line = line
        self.horizon = horizon
        self.players: list[Controller | None] = (
            list(players) if players is not None else [None] * line.n_loaders
        )
        if len(self.players) != line.n_loaders:
            raise ValueError(f"{len(self.players)} players for {line.n_loaders} loaders")
        self.over = True  # no episode running

    def start(self, seed: int | None = None) -> None:
        """Reset the line and every player (each distinct player once)."""
        self.line.reset(seed)
        self.reset_players()
        self.over = False

    def reset_players(self) -> None:
        seen: list[Controller] = []
        for player in self.players:
            if player is not None and all(player is not p for p in seen):
                seen.append(player)
                player.reset(self.line)

    def next_decision(self) -> int:
        """Serve the players' requests; return the next loader without a player, or -1 at the end."""
        line = self.line
        players = self.players
        horizon = self.horizon
        while True:
            loader = line.next_request(horizon)
            if loader < 0:
                self.over = True
                return -1
            player = players[loader]
            if player is None:
                return loader
            line.apply(loader, player.decide(line, loader))


def run_episode(line: LineBackend, controller: Controller, until: float) -> LineStats:
    """Run the line's current episode to ``until`` with ``controller`` deciding for every loader."""
    episode = Episode(line, until, [controller] * line.n_loaders)
    episode.reset_players()
    episode.over = False
    episode.next_decision()  # every loader has a player: returns only at the end
    return line.stats()
