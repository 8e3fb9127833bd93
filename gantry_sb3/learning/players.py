"""Players for loaders without a view: trained models and a masked random policy.

Each is a :class:`~gantry_sb3.sim.backend.Controller` (``reset(line)``, ``decide(line, loader)``)
built on the env layer's decision interface (:mod:`gantry_sb3.wrappers.decision`), so a model
sees exactly what its view showed it in training: the same observation, the same masks. They
serve as co-players of a :class:`~gantry_sb3.wrappers.SharedLine` (the alternating trainer) and
as the controllers of a validation (:mod:`gantry_sb3.learning.evaluation`).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.sim.backend import Controller, LineBackend
from gantry_sb3.wrappers.decision import GlobalDecision, LoaderDecision


def accepts_masks(model: Any) -> bool:
    """Whether ``model.predict`` takes ``action_masks`` (MaskedDQN, sb3-contrib's maskable models)."""
    try:
        return "action_masks" in inspect.signature(model.predict).parameters
    except (TypeError, ValueError):
        return False


class ModelCoPlayer:
    """A trained per-agent policy playing one loader: its observation and mask, then the model.

    ``model`` is anything with SB3's ``predict(obs, deterministic=...)``; ``action_masks`` is
    passed when its ``predict`` accepts it. ``env_config`` must match the one the model was
    trained with (observation kind, restrictions). :attr:`decision` is the loader's decision
    interface on the line last played.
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
        self._masks = accepts_masks(model)
        self._line: LineBackend | None = None
        self.decision: LoaderDecision | None = None

    def reset(self, line: LineBackend) -> None:
        if line is not self._line:
            self._line = line
            self.decision = LoaderDecision(line, self.loader, self.env_config)

    def decide(self, line: LineBackend, loader: int) -> int:
        if loader != self.loader:
            raise ValueError(f"ModelCoPlayer for loader {self.loader} asked for loader {loader}")
        self.reset(line)
        decision = self.decision
        assert decision is not None
        if self._masks:
            obs = decision.observe()
            action, _ = self.model.predict(
                obs, deterministic=self.deterministic, action_masks=decision.action_mask()
            )
        else:  # the masks are not needed: skip refreshing them
            obs = decision.observation.build()
            action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return decision.actions.to_global[int(np.asarray(action).item())]


class RuleUntilLearning:
    """A co-player that plays the guide rule until its model has begun to learn, then the model.

    In the alternating mode a model learns only in its turns, so before its first turn its
    network is untrained and its greedy actions are arbitrary: the learner of the first turn
    would learn against loaders that deliver nothing. The rule is what a rule-guided model
    starts from (its warm-up takes the rule's actions), so it stands in until then. ``rule``
    should be the advisor the learner's view is advised by, so that the rule's job reservations
    coordinate both loaders as when the rule plays them all.
    """

    def __init__(self, player: Controller, rule: Controller, learning: Callable[[], bool]) -> None:
        self.player = player
        self.rule = rule
        self.learning = learning

    def reset(self, line: LineBackend) -> None:
        self.player.reset(line)

    def decide(self, line: LineBackend, loader: int) -> int:
        if self.learning():
            return self.player.decide(line, loader)
        return self.rule.decide(line, loader)


class GlobalModelController:
    """A single-agent (global view) model deciding for every loader, greedy and masked.

    Shows the model what :class:`~gantry_sb3.wrappers.GlobalView` showed it (the same
    :class:`~gantry_sb3.wrappers.decision.GlobalDecision`), on any line, so it runs on the same
    seeds as the other controllers.
    """

    def __init__(self, model: Any, env_config: EnvConfig) -> None:
        self.model = model
        self.env_config = env_config
        self._line: LineBackend | None = None
        self.decision: GlobalDecision | None = None

    def reset(self, line: LineBackend) -> None:
        if line is not self._line:
            self._line = line
            self.decision = GlobalDecision(line, self.env_config)

    def decide(self, line: LineBackend, loader: int) -> int:
        self.reset(line)
        decision = self.decision
        assert decision is not None
        obs = decision.observe(loader)
        action, _ = self.model.predict(obs, deterministic=True, action_masks=decision.action_mask())
        return int(np.asarray(action).item())


class MaskedRandom:
    """Uniformly random among the actions a loader's restrictions allow (a learner's floor)."""

    def __init__(self, env_config: EnvConfig, seed: int = 0) -> None:
        self.env_config = env_config
        self._rng = np.random.default_rng(seed)
        self._line: LineBackend | None = None
        self._decisions: list[LoaderDecision] = []

    def reset(self, line: LineBackend) -> None:
        if line is not self._line:
            self._line = line
            self._decisions = [
                LoaderDecision(line, i, self.env_config) for i in range(line.n_loaders)
            ]

    def decide(self, line: LineBackend, loader: int) -> int:
        self.reset(line)
        decision = self._decisions[loader]
        decision.update()
        allowed = np.flatnonzero(decision.rules.mask)
        return decision.actions.to_global[int(allowed[self._rng.integers(len(allowed))])]


class PerLoader:
    """One controller per loader, as a single line controller."""

    def __init__(self, players: Sequence[Controller]) -> None:
        self.players = list(players)

    def reset(self, line: LineBackend) -> None:
        for p in self.players:
            p.reset(line)

    def decide(self, line: LineBackend, loader: int) -> int:
        return self.players[loader].decide(line, loader)
