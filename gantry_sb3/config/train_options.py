"""What a ``gantry-sb3 train`` command asks for, resolved into a run config and a run directory.

The policy of the command lives here, not in the CLI: the default line for ``--agents N``, the
default budget, budget scaling with the ε decay, the run directory's name, and the rules of
``--resume`` (the run's own config; only ``--episodes`` may change). Every refusal is a
:class:`ConfigError` whose message the CLI prints as it is.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gantry_sb3.config.files import ConfigError
from gantry_sb3.config.run import RunConfig, load_run_config

# The default line for `train --agents N`.
AGENT_PRESETS = {1: "sarl-1-loader", 2: "exp2-restricted", 3: "three-loaders-4x2"}
DEFAULT_EPISODES = 1200  # `train --agents N`: minutes on a laptop; ε reaches its floor by ~1000
MAX_EPSILON_DECAY = 0.999999  # λ^(1/F) of a tiny budget must stay below 1 (a decay at all)


@dataclass(frozen=True)
class TrainOptions:
    """The options of ``gantry-sb3 train``; None (or False) where not given."""

    agents: int | None = None
    preset: str | None = None
    config: Path | None = None
    mode: str | None = None
    episodes: int | None = None
    budget: float | None = None
    episode_minutes: float | None = None
    seed: int | None = None
    run_dir: Path | None = None
    sarl: bool = False
    algo: str | None = None
    save_replay: bool = False
    overwrite: bool = False

    def given(self) -> dict[str, bool]:
        """Which options were given, by flag, in the order of the command's help."""
        return {
            "--agents": self.agents is not None,
            "--preset": self.preset is not None,
            "--config": self.config is not None,
            "--mode": self.mode is not None,
            "--episodes": self.episodes is not None,
            "--budget": self.budget is not None,
            "--episode-minutes": self.episode_minutes is not None,
            "--seed": self.seed is not None,
            "--run-dir": self.run_dir is not None,
            "--sarl": self.sarl,
            "--algo": self.algo is not None,
            "--save-replay": self.save_replay,
            "--overwrite": self.overwrite,
        }


@dataclass(frozen=True)
class TrainingPlan:
    """A new run: its resolved config, its directory, and what to tell the user first."""

    config: RunConfig
    run_dir: Path
    notes: tuple[str, ...] = ()  # the default budget, a scaled budget


def scale_budget(cfg: RunConfig, budget: float, episodes: int) -> tuple[RunConfig, str]:
    """Scale the episode count, and the per-episode schedules with it below budget 1: the ε
    decay, the rule's exploration share decay and the margin loss's anneal reach the same point
    of their schedule at the same fraction of the run.

    Returns the scaled config and a sentence saying what changed.
    """
    n = max(1, round(episodes * budget))
    agent = cfg.agent
    update: dict[str, Any] = {}
    notes = []
    if budget < 1:  # a longer run keeps the schedules: they end early and stay there
        if agent.epsilon_decay is not None:
            decay = min(agent.epsilon_decay ** (1.0 / budget), MAX_EPSILON_DECAY)
            update["epsilon_decay"] = decay
            notes.append(f"ε decay {agent.epsilon_decay:g} -> {decay:.5f}")
        if agent.rule_share > 0 and agent.rule_share_decay < 1:
            decay = agent.rule_share_decay ** (1.0 / budget)
            update["rule_share_decay"] = decay
            notes.append(f"rule share decay {agent.rule_share_decay:g} -> {decay:.5f}")
        if agent.margin_loss_weight > 0 and agent.margin_loss_final != agent.margin_loss_weight:
            anneal = max(1, round(agent.margin_anneal_episodes * budget))
            update["margin_anneal_episodes"] = anneal
            notes.append(f"margin anneal {agent.margin_anneal_episodes} -> {anneal} episodes")
    agent = agent.model_copy(update=update)
    note = "".join(f", {x}" for x in notes)
    scaled = cfg.model_copy(
        update={"agent": agent, "training": cfg.training.model_copy(update={"episodes": n})}
    )
    return scaled, f"budget {budget:g}: {n} episodes instead of {episodes}{note}"


def _overrides(options: TrainOptions, default_budget: bool) -> dict[str, dict[str, Any]]:
    """The config sections' values the options set."""
    training: dict[str, Any] = {}
    env: dict[str, Any] = {}
    agent: dict[str, Any] = {}
    if options.mode is not None:
        training["mode"] = options.mode
    if options.seed is not None:
        training["seed"] = options.seed
    if options.sarl:
        training["sarl"] = True
    if options.save_replay:
        training["save_replay"] = True
    if options.episode_minutes is not None:
        env["episode_minutes"] = options.episode_minutes
    if options.algo is not None:
        agent["algo"] = options.algo
    if options.episodes is not None:
        training["episodes"] = options.episodes
    if default_budget:
        training["episodes"] = DEFAULT_EPISODES
    return {"training": training, "env": env, "agent": agent}


def plan_training(options: TrainOptions) -> TrainingPlan:
    """The config and run directory of a new run; ConfigError if the options do not fit."""
    agents, preset, config = options.agents, options.preset, options.config
    if agents is not None and preset is None and config is None:
        if agents not in AGENT_PRESETS:
            raise ConfigError(f"no default line for {agents} loaders; give --preset or --config")
        preset = AGENT_PRESETS[agents]
    # `--agents N` alone is the quick main job: the default budget, not the preset's (the study's).
    default_line = agents is not None and preset == AGENT_PRESETS.get(agents)
    default_budget = default_line and options.episodes is None and options.budget is None
    cfg = load_run_config(preset, config, _overrides(options, default_budget))
    if agents is not None and len(cfg.line.loaders) != agents:
        raise ConfigError(f"--agents {agents} but the line has {len(cfg.line.loaders)} loaders")
    notes = []
    if cfg.agent.guided:
        a = cfg.agent
        notes.append(
            f"learner: the guided DQN (agent.defaults: guided): guide rule {a.guide_rule}, "
            f"rule hint {'+'.join(cfg.env.rule_hint) or 'none'}, "
            f"rule guard {'on' if a.rule_guard else 'off'} "
            "(agent.defaults: study trains the study's DQN)"
        )
    if default_budget:
        study = load_run_config(preset).training.episodes
        notes.append(
            f"default budget: {DEFAULT_EPISODES} episodes (the study: {study}; "
            f"--episodes {study} for the full run)"
        )
    if options.budget is not None:
        cfg, note = scale_budget(cfg, options.budget, cfg.training.episodes)
        notes.append(note)
    run_dir = options.run_dir
    if run_dir is None:
        name = preset or (config.stem if config else "run")
        kind = "sarl" if cfg.training.sarl else cfg.training.mode
        run_dir = Path("runs") / f"{name}-{kind}-s{cfg.training.seed}"
    return TrainingPlan(cfg, run_dir, tuple(notes))


def check_resume_options(options: TrainOptions) -> None:
    """``--resume`` takes the run's own config: every option but ``--episodes`` is refused."""
    dropped = [flag for flag, given in options.given().items() if given and flag != "--episodes"]
    if dropped:
        raise ConfigError(
            "--resume takes the run's own config (only --episodes may change); "
            f"drop {' '.join(dropped)}"
        )


def resumed_config(
    saved: RunConfig, state: Mapping[str, Any], episodes: int | None, run_dir: Path
) -> RunConfig:
    """A stopped run's config, with a new episode budget if given.

    ``state`` is the run's checkpoint state ({} without a checkpoint). A run that completed its
    budget, or a budget below the checkpoint's episode, is refused.
    """
    cfg = saved
    if episodes is not None:
        cfg = cfg.model_copy(
            update={"training": cfg.training.model_copy(update={"episodes": episodes})}
        )
    if not state.get("interrupted", True) and state.get("episode", 0) >= cfg.training.episodes:
        raise ConfigError(
            f"{run_dir} is complete ({state['episode']} episodes); raise --episodes to go on"
        )
    if state and episodes is not None and episodes < state["episode"]:
        raise ConfigError(
            f"--episodes {episodes} is below the checkpoint's episode {state['episode']}"
        )
    return cfg
