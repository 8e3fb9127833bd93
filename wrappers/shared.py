"""One line shared by per-agent views: the line, its episodes, their seeds and the co-players.

A :class:`SharedLine` owns the simulator (built by :func:`~gantry_sb3.sim.factory.make_line`),
the episode (:class:`~gantry_sb3.sim.episode.Episode`, the one request loop), the sequence of
episode seeds and the *co-players*: whoever decides for a loader that has no view (a FIFO or
random controller, or a trained model through :class:`~gantry_sb3.learning.players.ModelCoPlayer`).
Views (:class:`~gantry_sb3.wrappers.agent_view.AgentView`) register for a loader; the line then
runs request by request:

* a co-player's request is answered on the spot (the episode's players);
* the request of the calling view's own loader ends the caller's ``reset``/``step``;
* the request of *another* view's loader hands the turn to that view
  (:class:`~gantry_sb3.wrappers.turns.Turns`, which also holds the reset barrier and stopping).

So with one thread per view exactly one thread runs at a time, in the order the line's requests
dictate, and a fixed seed gives the same transitions every run.

Episodes end together: the view whose advance reaches the end time has every view build its
final transition, in loader order, then marks the episode over and wakes the others; every
pending ``step`` returns ``truncated=True``. (Built in one order, the final transitions do not
depend on which woken thread runs first: the rule hints and the team share read shared state.)
A request that falls exactly on the end time is not served: the episode ends on it, and that
view's final transition keeps the reward of the action completed there. Reset is a barrier:
the line is reset when every view has asked for it, then runs to the first request of a view
loader (requests at t=0 are served left to right), and each view's ``reset`` returns at its own
turn. Seeds passed to the views' resets apply as the episode starts, in loader order.

Stopping: :meth:`SharedLine.close` makes every waiting and later ``reset``/``step`` return
promptly (``truncated=True``); :meth:`SharedLine.abort` makes them raise
:class:`~gantry_sb3.wrappers.turns.SharedLineAbortedError`. :meth:`SharedLine.release` hands a
finished agent's loader to a co-player, so the remaining views go on.
:func:`~gantry_sb3.wrappers.turns.run_threads` runs one thread per view.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.backend import Controller, LineBackend
from gantry_sb3.sim.controllers import FifoController
from gantry_sb3.sim.episode import Episode
from gantry_sb3.sim.factory import make_line
from gantry_sb3.wrappers.rewards import RewardCalculator
from gantry_sb3.wrappers.turns import Turns


class SharedLine:
    """A line, its episode clock and co-players, shared by the views of some of its loaders.

    ``co_players`` maps loader -> controller for loaders without a view; every other loader
    without a view is played by one shared :class:`FifoController` (so FIFO loaders coordinate
    their jobs). ``seed`` seeds the sequence of episode seeds. ``backend`` replaces the line
    :func:`~gantry_sb3.sim.factory.make_line` would build (an external simulator's).
    """

    def __init__(
        self,
        line_config: LineConfig,
        env_config: EnvConfig | None = None,
        seed: int | None = None,
        co_players: Mapping[int, Controller] | None = None,
        backend: LineBackend | None = None,
    ) -> None:
        self.env_config = env_config if env_config is not None else EnvConfig()
        # ``backend``: a line built elsewhere (an external simulator's), instead of make_line's.
        self.line = line = backend if backend is not None else make_line(line_config, seed)
        self.end_time = self.env_config.episode_seconds
        self.rewards = RewardCalculator(self.env_config.rewards, line.n_steps, line.n_loaders, line)
        self._fifo = FifoController()
        # A view's loader has no player: the episode returns its requests.
        self.episode = Episode(line, self.end_time, [self._fifo] * line.n_loaders)
        for i, player in (co_players or {}).items():
            self._check_loader(i)
            self.episode.players[i] = player
        self._seeds = np.random.default_rng(seed)
        self._reset_seeds: dict[int, int] = {}  # seeds passed to the views' coming resets
        self._at_end: dict[int, Callable[[], None]] = {}  # per view: builds its final transition
        self.turns = Turns()

    # ------------------------------------------------------------------ setup
    def set_co_player(self, loader: int, player: Controller) -> None:
        self._check_loader(loader)
        if loader in self.turns.views:
            raise ValueError(f"loader {loader} has a view; release it first")
        self.episode.players[loader] = player

    @property
    def view_loaders(self) -> list[int]:
        return sorted(self.turns.views)

    def _check_loader(self, loader: int) -> None:
        if not 0 <= loader < self.line.n_loaders:
            raise ValueError(f"loader {loader} out of range 0..{self.line.n_loaders - 1}")

    def register(self, loader: int, at_end: Callable[[], None] | None = None) -> None:
        """A view of ``loader`` joins (before the first reset); its requests go to that view.

        ``at_end()`` is called when an episode ends, for every view in loader order, in the
        thread that ran the line to the end and before any waiting view wakes: the view builds
        its final transition there (see :meth:`_advance`).
        """
        self._check_loader(loader)
        self.turns.register(loader)
        self.episode.players[loader] = None
        if at_end is not None:
            self._at_end[loader] = at_end

    # ------------------------------------------------------------------ stopping
    @property
    def closed(self) -> bool:
        return self.turns.closed

    @property
    def stopped(self) -> bool:
        """Closed or aborted."""
        return self.turns.stopped

    def close(self) -> None:
        """Stop: waiting and later ``reset``/``step`` calls return promptly (truncated)."""
        self.turns.close()

    def abort(self, exc: BaseException) -> None:
        """Stop with an error: waiting and later ``reset``/``step`` calls raise."""
        self.turns.abort(exc)

    def raise_if_aborted(self) -> None:
        self.turns.raise_if_aborted()

    def release(self, loader: int, co_player: Controller | None = None) -> None:
        """Hand ``loader`` from its view to a co-player (default FIFO); the others go on.

        Call it from the view's thread (its agent is done), at its turn or after the episode end.
        """
        if loader not in self.turns.views:
            return
        self._at_end.pop(loader, None)
        player = co_player if co_player is not None else self._fifo
        players = self.episode.players
        # A player already serving other loaders keeps its state (resetting the shared FIFO
        # would drop their jobs); any other starts afresh on this episode.
        fresh = all(p is not player for p in players)
        players[loader] = player
        line = self.line

        def answer() -> None:  # its request is open
            if fresh:
                player.reset(line)
            line.apply(loader, player.decide(line, loader))

        if self.turns.release(loader, answer, self._start_episode) and self.turns.views:
            self._advance(-1)  # on to the next view's turn

    # ------------------------------------------------------------------ turns (views only)
    def reset_turn(self, loader: int, seed: int | None) -> bool:
        """Start (or join) a new episode; return at ``loader``'s first request.

        False if the line was closed, or the episode ended before the loader's first turn.
        ``seed`` re-seeds the line's sequence of episode seeds as this episode starts (several
        views' seeds for one episode apply in loader order: the highest loader's holds).
        """
        turns = self.turns
        if turns.stopped:
            turns.raise_if_aborted()
            return False
        if loader not in turns.views:
            raise RuntimeError(f"the view of loader {loader} was released (closed)")
        if seed is not None:
            self._reset_seeds[loader] = seed
        if not turns.over and turns.multi:  # a reset amid the episode ends it for every view
            self._build_final_transitions(but=loader)
        return turns.reset(loader, self._start_episode, self._advance)

    def step_turn(self, loader: int, action: int) -> bool:
        """Apply ``loader``'s global action, run to its next request; False at the episode end."""
        turns = self.turns
        if turns.stopped:
            turns.raise_if_aborted()
            return False
        if turns.over:
            raise RuntimeError("the episode is over: call reset()")
        turns.stepping(loader)
        self.line.apply(loader, action)
        return self._advance(loader)

    def _build_final_transitions(self, but: int = -1) -> None:
        """Have every view (but ``but``'s) build its final transition now, in loader order,
        before the waiting views wake. Built by each woken thread, the shared rule advisors
        (hints) and the team share met the views in whatever order the threads ran, so one seed
        could give different final transitions, and different learning, from run to run."""
        for i in sorted(self.turns.views):
            at_end = self._at_end.get(i)
            if at_end is not None and i != but:
                at_end()

    def _start_episode(self) -> None:
        if self._reset_seeds:
            # Applied as the episode starts, as if the views had reset in loader order (the
            # highest loader's seed last): their threads reach the barrier in any order, and a
            # seed applied on arrival made the episode seeds depend on which thread came last.
            self._seeds = np.random.default_rng(self._reset_seeds[max(self._reset_seeds)])
            self._reset_seeds.clear()
        self.episode.start(int(self._seeds.integers(2**63)))
        self.rewards.reset()

    def _advance(self, loader: int) -> bool:
        """Run the line until ``loader``'s next request (True), the episode end or a stop (False).

        ``loader`` -1 (a released view): hand the next view its turn and return.
        """
        j = self.episode.next_decision()
        if j < 0:
            self._build_final_transitions()
            self.turns.end()
            return False
        if j == loader:
            self.turns.turn = loader
            return True
        return self.turns.hand_over(loader, j)
