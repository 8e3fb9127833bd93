"""Validation of trained agents: greedy, masked, over many long episodes.

Every loader is played by its agent's model through a
:class:`~gantry_sb3.learning.players.ModelCoPlayer` (greedy, masks applied), a single-agent model
through a :class:`~gantry_sb3.learning.players.GlobalModelController`, on the run's own line
unless another is given. Episodes use seeds
``seed, seed+1, ...``, so controllers compared on the same seeds see the same arrivals,
processing times and failures.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.files import ConfigError
from gantry_sb3.config.line import LineConfig
from gantry_sb3.learning.players import GlobalModelController, ModelCoPlayer, PerLoader
from gantry_sb3.learning.players import MaskedRandom as MaskedRandom  # the CLI's baseline
from gantry_sb3.sim.backend import Controller, LineStats
from gantry_sb3.sim.episode import run_episode
from gantry_sb3.sim.factory import make_line
from gantry_sb3.sim.stats import Summary, summarize
from gantry_sb3.wrappers.decision import GlobalDecision, LoaderDecision

# Which algorithm saved a zip, from the module of its policy class.
_POLICY_MODULES = {
    "gantry_sb3.learning.dqn": "dqn",
    "gantry_sb3.dqn": "dqn",  # zips saved before the learning/ layout
    "stable_baselines3.dqn.policies": "sb3-dqn",
    "sb3_contrib.common.maskable.policies": "maskable-ppo",
}


@dataclass(frozen=True)
class Evaluation:
    throughput_per_hour: Summary
    actions_per_hour: list[float]
    invalid_per_hour: list[float]
    blocked_fraction: list[float]
    destroyed_per_hour: float
    episodes: list[LineStats]

    def as_dict(self) -> dict[str, Any]:
        return {
            "throughput_per_hour": self.throughput_per_hour.as_dict(),
            "actions_per_hour": self.actions_per_hour,
            "invalid_per_hour": self.invalid_per_hour,
            "blocked_fraction": self.blocked_fraction,
            "destroyed_per_hour": self.destroyed_per_hour,
        }


def episodes_to_play(line_config: LineConfig, episodes: int) -> int:
    """How many of ``episodes`` a deterministic controller must play: one on a line that draws
    nothing from its seed (``LineConfig.seeded`` false), where every episode is the first."""
    return episodes if line_config.seeded else min(episodes, 1)


def run_episodes(
    line_config: LineConfig,
    controller: Controller,
    episodes: int,
    hours: float,
    seed: int,
    deterministic: bool = False,
) -> Evaluation:
    """Play ``episodes`` on seeds ``seed, seed+1, ...``.

    :param deterministic: the controller decides alike in alike states (greedy models, the
        rules), so on an unseeded line the first episode is played once and counted for all
    """
    line = make_line(line_config, seed)
    played = episodes_to_play(line_config, episodes) if deterministic else episodes
    results = []
    for ep in range(played):
        line.reset(seed + ep)
        results.append(run_episode(line, controller, until=hours * 3600.0))
    results += results[-1:] * (episodes - played)
    n = line.n_loaders
    total_h = sum(r.sim_time for r in results) / 3600.0
    return Evaluation(
        throughput_per_hour=summarize([r.throughput_per_hour for r in results]),
        actions_per_hour=[
            sum(sum(r.actions[i].values()) for r in results) / total_h for i in range(n)
        ],
        invalid_per_hour=[sum(r.invalid[i] for r in results) / total_h for i in range(n)],
        blocked_fraction=[
            sum(r.blocked_time[i] for r in results) / (total_h * 3600.0) for i in range(n)
        ],
        destroyed_per_hour=sum(r.destroyed for r in results) / total_h,
        episodes=results,
    )


def better_rule(
    line_config: LineConfig, episodes: int, hours: float, seed: int, jobs: int = 1
) -> str:
    """The name of the guide rule (``fifo``, ``heuristic``) of higher mean throughput on these
    episodes; FIFO on a tie. ``jobs`` > 1: the rules play in forked workers where possible."""
    from gantry_sb3.learning.forked import can_fork, fork_map
    from gantry_sb3.wrappers.advice import GUIDE_RULES

    def mean(name: str) -> float:
        rule = GUIDE_RULES[name]()
        ev = run_episodes(line_config, rule, episodes, hours, seed, deterministic=True)
        return ev.throughput_per_hour.mean

    names = list(GUIDE_RULES)
    means = fork_map(mean, names, jobs) if jobs > 1 and can_fork() else [mean(n) for n in names]
    scores = dict(zip(names, means, strict=True))
    return max(scores, key=lambda name: scores[name])  # the first, fifo, on a tie


def evaluate_models(
    models: Sequence[Any],
    line_config: LineConfig,
    env_config: EnvConfig,
    *,
    episodes: int = 100,
    hours: float = 2.0,
    seed: int = 0,
) -> Evaluation:
    """Greedy, masked play of one model per loader."""
    players = [ModelCoPlayer(m, i, env_config, deterministic=True) for i, m in enumerate(models)]
    return run_episodes(line_config, PerLoader(players), episodes, hours, seed, deterministic=True)


def zip_algo(path: Path) -> str:
    """The algorithm that saved an SB3 zip; ConfigError for a missing or corrupt file."""
    if path.is_dir():
        hint = " (a run directory: `evaluate RUN`)" if (path / "config.yaml").is_file() else ""
        raise ConfigError(f"model {path} is a directory, not a zip{hint}")
    if not path.is_file():
        raise ConfigError(f"model {path} does not exist")
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
        if not isinstance(data, dict) or not isinstance(data.get("policy_class"), dict):
            raise ValueError("its data holds no policy_class object")
        module = data["policy_class"]["__module__"]
    except (zipfile.BadZipFile, KeyError, ValueError, TypeError, OSError, EOFError) as exc:
        # ValueError covers bad JSON and bad UTF-8; OSError and EOFError truncated members.
        detail = " ".join(str(exc).split()) or type(exc).__name__
        raise ConfigError(f"model {path} is not a readable SB3 zip ({detail})") from exc
    if module not in _POLICY_MODULES:
        raise ConfigError(f"model {path}: unknown policy class module {module!r}")
    return _POLICY_MODULES[module]


def load_agent(path: Path) -> Any:
    """Load a zip with the class that saved it."""
    from gantry_sb3.learning.models import load_model

    algo = zip_algo(path)
    try:
        return load_model(algo, path)
    except Exception as exc:  # SB3 raises many kinds on a damaged zip
        raise ConfigError(f"model {path} could not be loaded: {exc}") from exc


def check_spaces(
    models: Sequence[Any], line_config: LineConfig, env_config: EnvConfig, sarl: bool
) -> None:
    """Each model's spaces must fit its loader on this line: say which agent and which sizes."""
    line = make_line(line_config, 0)
    per_agent = []
    for i in range(line.n_loaders):
        decision = LoaderDecision(line, i, env_config)
        per_agent.append((decision.observation.size, decision.actions.n))
    if sarl:
        if len(models) != 1:
            raise ConfigError(f"a single-agent run has one model, got {len(models)}")
        single = GlobalDecision(line, env_config)
        want = (single.size, single.n_actions)
        got = _spaces(models[0])
        if got != want:
            fits = [i for i, w in enumerate(per_agent) if w == got]
            what = (
                f"the size of loader {fits[0] + 1}'s per-agent model: give one zip per loader"
                if fits
                else "neither fits this line"
            )
            raise ConfigError(
                f"one model for a line with {line.n_loaders} loaders is a single-agent (global "
                f"view) model, which needs {want[0]} observations and {want[1]} actions; this one "
                f"has {got[0]} and {got[1]}, {what}"
            )
        return
    if len(models) != line.n_loaders:
        raise ConfigError(f"{len(models)} model(s) for a line with {line.n_loaders} loaders")
    for i, (model, (n_obs, n_act)) in enumerate(zip(models, per_agent, strict=True)):
        got_obs, got_act = _spaces(model)
        if (got_obs, got_act) != (n_obs, n_act):
            # Same actions, other observations: most often another env section (the rule
            # hint the guided default adds, the observation kind) than the one trained with
            why = (
                "; the observation follows env.observation and env.rule_hint: give the config "
                "the models were trained with (their run's config.yaml)"
                if got_act == n_act
                else ""
            )
            raise ConfigError(
                f"agent {i}: model has {got_obs} observations and {got_act} actions, "
                f"the line's loader {i + 1} needs {n_obs} and {n_act}{why}"
            )


def _spaces(model: Any) -> tuple[int, int]:
    """Observation size and action count of a loaded model."""
    return int(np.prod(model.observation_space.shape)), int(model.action_space.n)


def evaluate_agents(
    models: Sequence[Any], line_config: LineConfig, env_config: EnvConfig, sarl: bool, **kw: Any
) -> Evaluation:
    if sarl:
        controller = GlobalModelController(models[0], env_config)
        return run_episodes(line_config, controller, deterministic=True, **kw)
    return evaluate_models(models, line_config, env_config, **kw)
