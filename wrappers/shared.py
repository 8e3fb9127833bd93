"""One line shared by per-agent views, and the hand-off of turns between them.

A :class:`SharedLine` owns the simulator, the episode end and the *co-players*: whoever decides
for a loader that has no view (a FIFO or random controller, or a trained model through
:class:`ModelCoPlayer`). Views (:class:`~gantry_sb3.wrappers.agent_view.AgentView`) register for
a loader; the line then runs request by request:

* a co-player's request is answered on the spot;
* the request of the calling view's own loader ends the caller's ``reset``/``step``;
* the request of *another* view's loader hands the turn to that view: the caller records whose
  turn it is, notifies, and blocks on a ``threading.Condition`` until it is its own turn again.

So with one thread per view exactly one thread runs at a time, in the order the line's requests
dictate, and a fixed seed gives the same transitions every run. With a single view (all other
loaders co-players) no lock or condition is touched on the way.

Episodes end together: the view whose advance reaches the end time marks the episode over and
wakes the others; every pending ``step`` returns ``truncated=True``. A request that falls
exactly on the end time is not served: the episode ends on it, and that view's final transition
keeps the reward of the action completed there. Reset is a barrier: the
line is reset when every view has asked for it, then runs to the first request of a view loader
(requests at t=0 are served left to right), and each view's ``reset`` returns at its own turn.

Stopping: :meth:`SharedLine.close` makes every waiting and later ``reset``/``step`` return
promptly (``truncated=True``); :meth:`SharedLine.abort` makes them raise
:class:`SharedLineAbortedError`. :meth:`SharedLine.release` hands a finished agent's loader to a
co-player, so the remaining views go on. :func:`run_threads` wires this up for a trainer.

Each view is driven by one thread. A view's thread that ends without ``close()`` (say, after an
exception in the agent's code) would leave the others waiting forever for its turn or its
reset: a waiting view notices within :data:`STRANDED_POLL_SECONDS`, aborts the line and raises
a RuntimeError naming that view, so every thread stops with an error instead of hanging.
"""

from __future__ import annotations

import inspect
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.controllers import FifoController
from gantry_sb3.sim.line import Controller, Line
from gantry_sb3.wrappers.restrictions import ActionRules
from gantry_sb3.wrappers.rewards import RewardCalculator

from .observation import Observation, make_observation

if TYPE_CHECKING:
    from .agent_view import AgentView

T = TypeVar("T")

STRANDED_POLL_SECONDS = 0.25  # how often a waiting view checks that the others can still act


class SharedLineAbortedError(RuntimeError):
    """The shared line was aborted (another thread failed); the cause is ``__cause__``."""


class ModelCoPlayer:
    """A trained policy as co-player: builds its loader's observation and mask, asks the model.

    ``model`` is anything with SB3's ``predict(obs, deterministic=...)``; ``action_masks`` is
    passed when its ``predict`` accepts it (sb3-contrib's maskable models). ``env_config`` must
    match the one the model was trained with (observation kind, restrictions).
    """

    def __init__(
        self,
        model: Any,
        loader: int,
        env_config: EnvConfig | None = None,
        deterministic: bool = True,
    ) -> None:
        self.model = model
        self.loader = loader
        self.env_config = env_config if env_config is not None else EnvConfig()
        self.deterministic = deterministic
        try:
            params = inspect.signature(model.predict).parameters
            self._masks = "action_masks" in params
        except (TypeError, ValueError):
            self._masks = False
        self._line: Line | None = None
        self._obs: Observation | None = None
        self._rules: ActionRules | None = None

    def reset(self, line: Line) -> None:
        if line is not self._line:
            self._line = line
            self._obs = make_observation(self.env_config.observation, line, self.loader)
            self._rules = ActionRules(line, self.loader, self.env_config.restrictions)

    def decide(self, line: Line, loader: int) -> int:
        if loader != self.loader:
            raise ValueError(f"ModelCoPlayer for loader {self.loader} asked for loader {loader}")
        self.reset(line)
        assert self._obs is not None and self._rules is not None
        obs = self._obs.build()
        if self._masks:
            self._rules.update()
            action, _ = self.model.predict(
                obs, deterministic=self.deterministic, action_masks=self._rules.mask.copy()
            )
        else:
            action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return self._rules.actions.to_global[int(np.asarray(action).item())]


class SharedLine:
    """A line, its episode clock and co-players, shared by the views of some of its loaders.

    ``co_players`` maps loader -> controller for loaders without a view; every other loader
    without a view is played by one shared :class:`FifoController` (so FIFO loaders coordinate
    their jobs). ``seed`` seeds the sequence of episode seeds.
    """

    def __init__(
        self,
        line_config: LineConfig,
        env_config: EnvConfig | None = None,
        seed: int | None = None,
        co_players: Mapping[int, Controller] | None = None,
    ) -> None:
        self.env_config = env_config if env_config is not None else EnvConfig()
        self.line = Line(line_config, seed)
        self.end_time = self.env_config.episode_seconds
        self.rewards = RewardCalculator(
            self.env_config.rewards, self.line.n_steps, self.line.n_loaders
        )
        n = self.line.n_loaders
        self._fifo = FifoController()
        self._co: list[Controller | None] = [self._fifo] * n
        for i, player in (co_players or {}).items():
            self._check_loader(i)
            self._co[i] = player
        self._views: dict[int, AgentView] = {}
        self._multi = False
        self._seeds = np.random.default_rng(seed)
        self._cond = threading.Condition()
        self._turn = -1  # loader whose view runs the line; -1: none
        self._over = True  # no episode running
        self._started = False
        self._asked: set[int] = set()  # views waiting at the reset barrier
        self._generation = 0  # episodes started
        self._stopped = False  # closed or aborted
        self._error: BaseException | None = None
        self._threads: dict[int, threading.Thread] = {}  # the thread that last drove each view

    # ------------------------------------------------------------------ setup
    def view(self, loader: int) -> AgentView:
        """A new :class:`AgentView` of ``loader`` on this line."""
        from .agent_view import AgentView

        return AgentView(self, loader)

    def set_co_player(self, loader: int, player: Controller) -> None:
        self._check_loader(loader)
        if loader in self._views:
            raise ValueError(f"loader {loader} has a view; release it first")
        self._co[loader] = player

    @property
    def view_loaders(self) -> list[int]:
        return sorted(self._views)

    @property
    def closed(self) -> bool:
        return self._stopped and self._error is None

    def _check_loader(self, loader: int) -> None:
        if not 0 <= loader < self.line.n_loaders:
            raise ValueError(f"loader {loader} out of range 0..{self.line.n_loaders - 1}")

    def _register(self, loader: int, view: AgentView) -> None:
        self._check_loader(loader)
        with self._cond:
            if loader in self._views:
                raise ValueError(f"loader {loader} already has a view on this line")
            if self._started:
                raise RuntimeError("register every view before the first reset")
            self._views[loader] = view
            self._co[loader] = None
            self._multi = len(self._views) > 1

    # ------------------------------------------------------------------ stopping
    def close(self) -> None:
        """Stop: waiting and later ``reset``/``step`` calls return promptly (truncated)."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()

    def abort(self, exc: BaseException) -> None:
        """Stop with an error: waiting and later ``reset``/``step`` calls raise."""
        with self._cond:
            if self._error is None:
                self._error = exc
            self._stopped = True
            self._cond.notify_all()

    def _raise_if_aborted(self) -> None:
        if self._error is not None:
            raise SharedLineAbortedError("the shared line was aborted") from self._error

    def release(self, loader: int, co_player: Controller | None = None) -> None:
        """Hand ``loader`` from its view to a co-player (default FIFO); the others go on.

        Call it from the view's thread (its agent is done), at its turn or after the episode end.
        """
        with self._cond:
            if loader not in self._views:
                return
            del self._views[loader]
            self._multi = len(self._views) > 1
            player = co_player if co_player is not None else self._fifo
            self._co[loader] = player
            self._asked.discard(loader)
            if self._stopped:
                return
            if not self._over and self._turn == loader:
                # Its request is open: answer it, then run on to the next view's turn. (The
                # shared FIFO is not reset: that would drop the other FIFO loaders' jobs.)
                if player is not self._fifo:
                    player.reset(self.line)
                self.line.apply(loader, player.decide(self.line, loader))
                run_on = True
            else:
                run_on = self._over and bool(self._views) and self._asked == set(self._views)
                if run_on:
                    self._asked.clear()
                    self._start_episode()
        if run_on and self._views:
            self._advance(-1)

    # ------------------------------------------------------------------ turns (views only)
    def _reset_turn(self, loader: int, seed: int | None) -> bool:
        """Start (or join) a new episode; return at ``loader``'s first request.

        False if the line was closed, or the episode ended before the loader's first turn.
        """
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        if self._stopped:
            self._raise_if_aborted()
            return False
        if loader not in self._views:
            raise RuntimeError(f"the view of loader {loader} was released (closed)")
        self._started = True
        if not self._multi:
            self._start_episode()
            return self._advance(loader)
        with self._cond:
            self._threads[loader] = threading.current_thread()
            if not self._over:  # a reset mid-episode ends it for every view
                self._end_episode()
            self._asked.add(loader)
            if self._asked != set(self._views):
                gen = self._generation
                cond = self._cond
                while not self._stopped and (
                    self._generation == gen or (self._turn != loader and not self._over)
                ):
                    if not cond.wait(STRANDED_POLL_SECONDS):
                        awaited = (
                            set(self._views) - self._asked
                            if self._generation == gen
                            else {self._turn}
                        )
                        self._check_stranded(loader, awaited)
                self._raise_if_aborted()
                return not self._stopped and self._turn == loader and not self._over
            self._asked.clear()
            self._start_episode()
        return self._advance(loader)

    def _step_turn(self, loader: int, action: int) -> bool:
        """Apply ``loader``'s global action, run to its next request; False at the episode end."""
        if self._stopped:
            self._raise_if_aborted()
            return False
        if self._over:
            raise RuntimeError("the episode is over: call reset()")
        if self._multi:
            self._threads[loader] = threading.current_thread()
        self.line.apply(loader, action)
        return self._advance(loader)

    def _check_stranded(self, loader: int, awaited: set[int]) -> None:
        """Abort and raise if a view that ``loader``'s view waits for can never act: its thread
        ended without ``close()``, or it is this very thread (one thread driving two views)."""
        me = threading.current_thread()
        for j in sorted(awaited):
            t = self._threads.get(j)
            if t is None or j == loader or (t.is_alive() and t is not me):
                continue
            why = "is this same thread" if t is me else f"({t.name}) ended without close()"
            exc = RuntimeError(
                f"loader {loader}'s view would wait forever: the thread driving loader {j}'s "
                f"view {why}"
            )
            self.abort(exc)
            raise exc

    def _start_episode(self) -> None:
        self.line.reset(int(self._seeds.integers(2**63)))
        seen: list[Controller] = []
        for player in self._co:
            if player is not None and all(player is not p for p in seen):
                seen.append(player)
                player.reset(self.line)
        self.rewards.reset()
        self._generation += 1
        self._over = False

    def _end_episode(self) -> None:
        self._over = True
        self._turn = -1
        if self._multi or self._asked:
            with self._cond:
                self._cond.notify_all()

    def _advance(self, loader: int) -> bool:
        """Run the line until ``loader``'s next request (True), the episode end or a stop (False).

        ``loader`` -1 (a released view): hand the next view its turn and return.
        """
        line = self.line
        co = self._co
        end = self.end_time
        while True:
            j = line.next_request(end)
            if j == loader:
                self._turn = loader
                return True
            if j < 0:
                self._end_episode()
                return False
            player = co[j]
            if player is not None:
                line.apply(j, player.decide(line, j))
                continue
            return self._hand_over(loader, j)

    def _hand_over(self, loader: int, to: int) -> bool:
        """Give the turn to view ``to``; block until it is ``loader``'s turn again."""
        with self._cond:
            self._turn = to
            self._cond.notify_all()
            if loader < 0:
                return False
            while self._turn != loader and not self._over and not self._stopped:
                if not self._cond.wait(STRANDED_POLL_SECONDS):
                    self._check_stranded(loader, {self._turn})
            self._raise_if_aborted()
            return self._turn == loader and not self._over and not self._stopped


def run_threads(
    shared: SharedLine, targets: Sequence[Callable[[], T]], timeout: float | None = None
) -> list[T]:
    """Run each target (one per view, e.g. an agent's ``learn``) in its own thread.

    The first target that raises aborts the line, so the others stop promptly; its exception is
    re-raised here. A target that returns normally should ``close()`` its view first, handing
    its loader to a co-player (else the others would wait for it forever).
    """
    results: list[Any] = [None] * len(targets)
    errors: list[BaseException] = []

    def work(k: int) -> None:
        try:
            results[k] = targets[k]()
        except BaseException as exc:
            errors.append(exc)
            shared.abort(exc)

    threads = [
        threading.Thread(target=work, args=(k,), name=f"view-{k}", daemon=True)
        for k in range(len(targets))
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout)
    if any(t.is_alive() for t in threads):
        shared.abort(TimeoutError(f"run_threads: still running after {timeout} s"))
        for t in threads:
            t.join(5.0)
        raise TimeoutError(f"run_threads: targets still running after {timeout} s")
    if errors:
        first = next((e for e in errors if not isinstance(e, SharedLineAbortedError)), errors[0])
        raise first
    return results
