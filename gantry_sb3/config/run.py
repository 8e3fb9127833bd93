"""Agent and training settings, and the resolved run configuration saved with every run."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    ValidationError,
    model_validator,
)

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.files import ConfigError, load_raw, validate_section
from gantry_sb3.config.line import LineConfig

# SB3 seeds numpy's legacy generator (0 .. 2**32-1) with the run's seed plus the agent's index.
MAX_SEED = 2**31 - 1

# The models every run saves per agent (agent_<i>/<name>.zip): the best moving average of
# throughput (``training.best_window``) and the last.
SavedModel = Literal["best", "final"]

# The learner issue 12's 3-seed measurements chose (docs/results-lines.md): the study's DQN
# started from the better rule and then let go, with the rule guard after training. The agent
# fields a config leaves unset take these values unless ``agent.defaults`` is ``study``.
# Read-only: a caller that edited it would change every later config's defaults.
GUIDED_AGENT: Mapping[str, Any] = MappingProxyType(
    {
        "guide_rule": "auto",
        "pretrain_steps": 2000,
        "margin_loss_weight": 1.0,
        "margin_loss_final": 0.0,
        "margin_anneal_episodes": 300,
        "rule_share": 0.5,
        "rule_guard": True,
    }
)
# ... and the observation it was measured with (env.rule_hint), unless the config sets its own.
GUIDED_RULE_HINT = ("fifo", "heuristic")


def _guided(defaults: str, guide_rule: str) -> bool:
    """Whether an agent with these fields takes GUIDED_AGENT's values (and the rule hints)."""
    return defaults == "guided" and guide_rule != "none"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class AgentConfig(_Strict):
    """The learner of each loader.

    With ``defaults: guided`` (the default for ``algo: dqn``) the fields left unset take
    :data:`GUIDED_AGENT`'s values, unless ``guide_rule`` is ``none``; with ``defaults: study``
    (the presets' choice, and any other algo's) they take the study's, the fields' own defaults.
    """

    defaults: Literal["guided", "study"] = Field(
        default="guided",
        description="where the unset agent fields take their values: guided, the rule-guided "
        "DQN with the rule guard that issue 12's measurements chose (GUIDED_AGENT, and "
        "env.rule_hint [fifo, heuristic]; algo dqn only, the default there); study, the "
        "study's DQN (the field defaults below; the default for every other algo)",
    )

    algo: Literal["dqn", "maskable-ppo", "sb3-dqn"] = Field(
        default="dqn",
        description="dqn: gantry-sb3's MaskedDQN; maskable-ppo: sb3-contrib MaskablePPO; "
        "sb3-dqn: plain SB3 DQN (no penalty, no duration discount)",
    )
    learning_rate: PositiveFloat = 1e-3
    learning_rate_final: PositiveFloat | None = Field(
        default=None,
        description="dqn: the learning rate falls linearly from learning_rate, reaching this "
        "after training.episodes episodes of training (the warm-up's not counted), so late "
        "updates move the greedy policy less; null: constant, as in the study",
    )
    average_episodes: PositiveInt | None = Field(
        default=None,
        description="dqn: validate, save and act outside training (evaluate, guard, export, "
        "serve) with an exponential moving average of the Q-network's weights over about this "
        "many episodes (weight averaging), so one late update moves the greedy policy less; "
        "training's own steps keep the learned weights; null: the latest weights, as in the study",
    )
    gamma: float = Field(default=0.99, gt=0, le=1)
    batch_size: PositiveInt = 64
    buffer_size: PositiveInt = 100_000
    learning_starts: NonNegativeInt = 10_000
    net_arch: list[PositiveInt] = Field(default_factory=lambda: [32, 32, 32])
    duration_discount: bool | None = Field(
        default=None,
        description="discount each step by gamma^d, d its simulated duration; false: gamma per "
        "step; null: on, but off for the single agent (training.sarl), as in the study",
    )
    epsilon_decay: float | None = Field(
        default=0.99311, gt=0, lt=1, description="λ per episode; null: SB3's linear schedule"
    )
    epsilon_min: float = Field(default=0.001, ge=0, le=1)
    exploration_fraction: float = Field(default=0.5, gt=0, le=1, description="linear schedule only")
    gradient_step_prob: float | None = Field(
        default=0.05, ge=0, le=1, description="study cadence; null: one step every train_freq steps"
    )
    train_freq: PositiveInt = 20
    target_update_episodes: PositiveInt = 10
    target_update_final: PositiveInt | None = Field(
        default=None,
        description="dqn: the target network's sync interval moves linearly from "
        "target_update_episodes to this many episodes over training.episodes episodes of "
        "training, so a rising interval holds the targets steadier late in the run; null: "
        "fixed, as in the study",
    )
    n_steps: PositiveInt = Field(
        default=1,
        description="dqn: n-step returns: each target sums the rewards of the loader's next n "
        "steps (discounted by their durations, cut at the episode end) before bootstrapping, "
        "so values follow what the actions did more and their own estimates less; 1: the "
        "study's one-step targets; excludes munchausen_tau",
    )
    hysteresis: float | None = Field(
        default=None,
        gt=0,
        lt=1,
        description="dqn: hysteretic Q-learning: samples whose target lies below their Q-value "
        "weigh this much in the loss (the others 1), so values fall more slowly than they rise "
        "and one loader's losses from another's exploration or change of policy unlearn less "
        "of its coordinated policy; null: every sample weighs 1, as in the study",
    )
    fast_inference: bool = True
    double_q: bool = Field(
        default=False, description="dqn: Double DQN targets with the penalty mask (not the study's)"
    )
    munchausen_tau: PositiveFloat | None = Field(
        default=None,
        description="dqn: Munchausen-DQN targets at this softmax temperature (the paper's "
        "0.03): a log-policy bonus that keeps successive greedy policies close; null: off, "
        "as in the study; excludes double_q",
    )
    munchausen_start: float = Field(
        default=0.0,
        ge=0,
        lt=1,
        description="with munchausen_tau: the share of training.episodes trained with DQN's "
        "targets before Munchausen's set in (0: from the start)",
    )
    guide_rule: Literal["none", "fifo", "heuristic", "auto"] = Field(
        default="none",
        description="dqn: a hand-written rule whose decisions guide learning (the env then asks "
        "it at every decision): the warm-up, rule_share and the margin loss below; auto: the "
        "rule with the higher throughput on the line's validation episodes; none: the study's DQN",
    )
    rule_warmup: bool = Field(
        default=True,
        description="with a guide_rule: the learning_starts warm-up takes the rule's actions "
        "(within the masks) instead of uniform random ones",
    )
    rule_share: float = Field(
        default=0.0,
        ge=0,
        le=1,
        description="with a guide_rule: the share of ε-steps (random actions) that take the "
        "rule's action instead of a uniform masked random one",
    )
    rule_share_decay: float = Field(
        default=1.0,
        gt=0,
        le=1,
        description="rule_share is multiplied by this at each episode end once training has begun",
    )
    margin_loss_weight: NonNegativeFloat = Field(
        default=0.0,
        description="with a guide_rule: weight of a large-margin loss (DQfD) on the transitions "
        "whose action the rule chose; 0: off",
    )
    margin: NonNegativeFloat = Field(
        default=0.8,
        description="the margin by which Q of the rule's action should lead every other allowed "
        "action",
    )
    margin_anneal_episodes: PositiveInt = Field(
        default=200,
        description="the margin loss's weight falls linearly to margin_loss_final over this many "
        "episodes once training has begun",
    )
    margin_loss_final: NonNegativeFloat = Field(
        default=0.0,
        description="the margin loss's weight after the annealing (DQfD keeps it: the rule's "
        "transitions go on anchoring Q while they are in the buffer); at most margin_loss_weight",
    )
    keep_demonstrations: bool = Field(
        default=False,
        description="with a guide_rule: the warm-up's transitions are never overwritten in the "
        "replay buffer (DQfD keeps its demonstrations), so the margin loss acts on them all run",
    )
    pretrain_steps: NonNegativeInt = Field(
        default=0,
        description="with a guide_rule: gradient steps on the warm-up's transitions alone when "
        "learning_starts is reached, before the first learned action (DQfD's pre-training)",
    )
    rule_guard: bool = Field(
        default=False,
        description="with a guide_rule: after training, best and final models follow the guide "
        "rule's advice unless their Q-values lead it by more than a threshold chosen on "
        "validation episodes (from the learned policy to the rule itself); needs the rule "
        "in env.rule_hint",
    )
    ppo_learning_rate: PositiveFloat = 3e-4
    ppo_n_steps: PositiveInt = 1024
    ppo_batch_size: PositiveInt = 64

    @model_validator(mode="before")
    @classmethod
    def _fill_defaults(cls, data: Any) -> Any:
        # Explicit fields win; the resolved values are dumped whole, so a run's config.yaml
        # trains the same whatever the defaults become.
        if not isinstance(data, dict):
            return data
        algo = data.get("algo", "dqn")
        chosen = data.get("defaults")
        if chosen is None:
            chosen = "guided" if algo == "dqn" else "study"
        elif chosen == "guided" and algo != "dqn":
            raise ValueError(
                f"defaults guided is the rule-guided DQN and needs algo dqn, not {algo}; "
                "set defaults: study"
            )
        data = {**data, "defaults": chosen}
        if _guided(chosen, data.get("guide_rule", GUIDED_AGENT["guide_rule"])):
            data = {**GUIDED_AGENT, **data}
        return data

    @property
    def guided(self) -> bool:
        """Whether the guided defaults apply: ``defaults: guided`` and a guide rule."""
        return _guided(self.defaults, self.guide_rule)

    @model_validator(mode="after")
    def _check_learning_rate_final(self) -> AgentConfig:
        # Only MaskedDQN counts training episodes, which the fall runs over.
        if self.learning_rate_final is not None and self.algo != "dqn":
            raise ValueError(f"learning_rate_final needs algo dqn, not {self.algo}")
        if self.target_update_final is not None and self.algo != "dqn":
            raise ValueError(f"target_update_final needs algo dqn, not {self.algo}")
        if self.average_episodes is not None and self.algo != "dqn":
            raise ValueError(f"average_episodes needs algo dqn, not {self.algo}")
        if self.n_steps > 1 and self.algo != "dqn":
            raise ValueError(f"n_steps needs algo dqn, not {self.algo}")
        if self.n_steps > 1 and (
            self.munchausen_tau is not None or self.duration_discount is False
        ):
            raise ValueError("n_steps needs duration_discount and excludes munchausen_tau")
        if self.hysteresis is not None and self.algo != "dqn":
            raise ValueError(f"hysteresis needs algo dqn, not {self.algo}")
        if self.munchausen_tau is not None and self.algo != "dqn":
            raise ValueError(f"munchausen_tau needs algo dqn, not {self.algo}")
        if self.munchausen_start > 0 and self.munchausen_tau is None:
            raise ValueError("munchausen_start needs munchausen_tau")
        if self.munchausen_tau is not None and self.double_q:
            raise ValueError(
                "munchausen_tau and double_q exclude each other (both replace the max)"
            )
        return self

    @model_validator(mode="after")
    def _check_rule_guidance(self) -> AgentConfig:
        if self.margin_loss_final > self.margin_loss_weight:
            raise ValueError("margin_loss_final must be at most margin_loss_weight")
        if self.guide_rule == "none":
            if (
                self.rule_share > 0
                or self.margin_loss_weight > 0
                or self.pretrain_steps > 0
                or self.keep_demonstrations
                or self.rule_guard
            ):
                raise ValueError(
                    "rule_share, margin_loss_weight, pretrain_steps, keep_demonstrations and "
                    "rule_guard need a guide_rule"
                )
            return self
        if self.algo != "dqn":
            raise ValueError(f"guide_rule needs algo dqn, not {self.algo}")
        if self.margin_loss_weight > 0 and not self.rule_warmup and self.rule_share == 0:
            raise ValueError(
                "margin_loss_weight needs demonstrations: rule_warmup true or rule_share > 0"
            )
        return self


class TrainingConfig(_Strict):
    mode: Literal["threaded", "alternating"] = "threaded"
    episodes: PositiveInt = 1200
    alternate_episodes: PositiveInt = Field(
        default=10, description="alternating mode: episodes each agent learns per turn (K)"
    )
    co_player_epsilon: bool = Field(
        default=True,
        description="alternating mode: co-players act with the shared ε (greedy if false; an "
        "untrained greedy co-player may block the learner's loader for whole episodes)",
    )
    seed: int = Field(default=0, ge=0, le=MAX_SEED)
    best_by: Literal["validation", "moving_average"] = Field(
        default="validation",
        description="how best.zip is chosen: 'validation', greedy masked episodes on fixed seeds "
        "every validate_every episodes (and at the end); 'moving_average', the study's best "
        "best_window-episode moving average of the training throughput",
    )
    validate_every: PositiveInt = 50
    validation_episodes: PositiveInt = 3
    validation_minutes: PositiveFloat = Field(
        default=60.0, description="simulated minutes of each validation episode"
    )
    guard_minutes: PositiveFloat = Field(
        default=120.0,
        description="simulated minutes of each of the rule guard's calibration episodes "
        "(4 × validation_episodes of them, as many again to confirm the winner; "
        "agent.rule_guard): as long as evaluate's, since a "
        "stall that builds up over hours does not show in short episodes",
    )
    best_window: PositiveInt = 10
    best_tie_break_actions: bool = Field(
        default=False, description="among equal best moving averages, prefer fewer actions"
    )
    checkpoint_every: PositiveInt = 50
    save_replay: bool = False
    sarl: bool = False


class RunConfig(_Strict):
    description: str = ""
    line: LineConfig = LineConfig()
    env: EnvConfig = EnvConfig()
    agent: AgentConfig = AgentConfig()
    training: TrainingConfig = TrainingConfig()

    @model_validator(mode="before")
    @classmethod
    def _fill_rule_hint(cls, data: Any) -> Any:
        # The guided learner reads the rules' advice (and its guard needs it): an env that
        # does not name its own rule_hint takes both rules.
        if not isinstance(data, dict):
            return data
        agent = data.get("agent", {})
        if not isinstance(agent, AgentConfig):
            try:
                agent = AgentConfig(**(agent or {}))
            except (TypeError, ValidationError):
                return data  # the field's own validation reports it, at agent.<field>
        if not agent.guided:
            return data
        env = data.get("env", {})
        if isinstance(env, EnvConfig):
            if "rule_hint" not in env.model_fields_set:
                env = env.model_copy(update={"rule_hint": GUIDED_RULE_HINT})
        elif isinstance(env, dict) and "rule_hint" not in env:
            env = {**env, "rule_hint": GUIDED_RULE_HINT}
        return {**data, "agent": agent, "env": env}

    @model_validator(mode="after")
    def _check_guard_advice(self) -> RunConfig:
        if self.agent.rule_guard:
            rule = self.agent.guide_rule
            needed = ["fifo", "heuristic"] if rule == "auto" else [rule]
            missing = [r for r in needed if r not in self.env.rule_hint]
            if missing:
                raise ValueError(
                    f"agent.rule_guard reads the guide rule's advice from the observation: "
                    f"env.rule_hint must name {', '.join(missing)}"
                )
        return self

    @model_validator(mode="after")
    def _check_single_agent_steps(self) -> RunConfig:
        # n-step sums are discounted by durations; unset, the single agent discounts per step
        if self.agent.n_steps > 1 and not self.duration_discount:
            raise ValueError(
                "agent.n_steps needs duration discounting, which the single agent "
                "(training.sarl) leaves off unless agent.duration_discount is true"
            )
        return self

    @model_validator(mode="after")
    def _check_team_share(self) -> RunConfig:
        # The team's rewards are the views'; in the alternating mode the others are co-players
        if self.env.rewards.team_share > 0 and (
            self.training.mode == "alternating" or self.training.sarl
        ):
            # Name the conflicting setting: it may come from the command line, not the file
            other = "training.sarl is on" if self.training.sarl else "training.mode is alternating"
            raise ValueError(f"env.rewards.team_share needs threaded per-agent training ({other})")
        return self

    @property
    def duration_discount(self) -> bool:
        """Whether the run's models discount by γ^d: ``agent.duration_discount``, or unset, on
        for the per-loader learners and off for the single agent (γ per step, as in the study)."""
        if self.agent.duration_discount is None:
            return not self.training.sarl
        return self.agent.duration_discount

    @property
    def n_agents(self) -> int:
        """Models the run trains: one per loader, or one for the whole line (``training.sarl``)."""
        return 1 if self.training.sarl else len(self.line.loaders)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


# The validated sections of a run config file, in file order (``description`` is free text).
SECTION_MODELS: dict[str, type[BaseModel]] = {
    "line": LineConfig,
    "env": EnvConfig,
    "agent": AgentConfig,
    "training": TrainingConfig,
}


def load_run_config(
    preset: str | None = None,
    config: str | Path | None = None,
    overrides: dict[str, dict[str, Any]] | None = None,
) -> RunConfig:
    """Validate a preset or file, with per-section overrides (e.g. from the command line)."""
    data, origin = load_raw(preset, config)
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for section, values in (overrides or {}).items():
        merged = dict(data.get(section) or {})
        merged.update(values)
        data[section] = merged
    sections: dict[str, Any] = {"description": str(data.get("description", ""))}
    for name, model in SECTION_MODELS.items():
        sections[name] = validate_section(model, data, name, origin)
        _require_finite(sections[name].model_dump(), name, origin)
    try:
        return RunConfig(**sections)
    except ValidationError as exc:  # a rule across sections
        reasons = "; ".join(str(e["msg"]).removeprefix("Value error, ") for e in exc.errors())
        raise ConfigError(f"{origin}: {reasons}") from exc


def _require_finite(value: Any, loc: str, origin: str) -> None:
    """No number of a run config may be inf or nan (an infinite episode never ends).

    The line, agent and training sections refuse them already; this covers the env section's
    models (episode length, penalty, reward values) as well.
    """
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{origin}: {loc}: must be a finite number, got {value}")
    if isinstance(value, dict):
        for key, v in value.items():
            _require_finite(v, f"{loc}.{key}", origin)
    elif isinstance(value, (list, tuple)):
        for k, v in enumerate(value):
            _require_finite(v, f"{loc}.{k}", origin)


def run_config_from_file(path: str | Path) -> RunConfig:
    """A run's saved config.yaml."""
    try:
        return load_run_config(config=path)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
