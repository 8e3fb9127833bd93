"""Building (and loading) each agent's model for the chosen algorithm."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stable_baselines3 import DQN
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from gantry_sb3.config.run import AgentConfig
from gantry_sb3.learning.demonstrations import RuleGuidance
from gantry_sb3.learning.dqn import MaskedDQN

# Plain DQN has no episode-based target sync: steps between syncs, about ten episodes' worth.
SB3_DQN_TARGET_UPDATE_STEPS = 5_000


def algo_class(algo: str) -> type[BaseAlgorithm]:
    if algo == "dqn":
        return MaskedDQN
    if algo == "sb3-dqn":
        return DQN
    if algo == "maskable-ppo":
        from sb3_contrib import MaskablePPO

        return MaskablePPO
    raise ValueError(f"unknown algo {algo!r}")


def build_model(
    agent: AgentConfig,
    env: VecEnv,
    *,
    penalty: float,
    seed: int,
    tensorboard_log: Path | None,
    duration_discount: bool | None = None,
    episodes: int | None = None,
) -> BaseAlgorithm:
    """A fresh model for one agent; every hyperparameter comes from ``agent``, and ``episodes``
    (the run's budget) times ``agent.learning_rate_final``'s fall and
    ``agent.target_update_final``'s change."""
    tb = str(tensorboard_log) if tensorboard_log is not None else None
    policy_kwargs: dict[str, Any] = {"net_arch": list(agent.net_arch)}
    common = {"seed": seed, "tensorboard_log": tb, "device": "cpu", "verbose": 0}
    replay = {
        "learning_rate": agent.learning_rate,
        "buffer_size": agent.buffer_size,
        "learning_starts": agent.learning_starts,
        "batch_size": agent.batch_size,
        "gamma": agent.gamma,
        "exploration_fraction": agent.exploration_fraction,
        "exploration_final_eps": agent.epsilon_min,
        "policy_kwargs": policy_kwargs,
    }
    if agent.algo == "dqn":
        if agent.munchausen_start > 0 and not episodes:
            raise ValueError("munchausen_start needs the run's episodes")
        study_cadence = agent.gradient_step_prob is not None
        return MaskedDQN(
            "MlpPolicy",
            env,
            train_freq=1 if study_cadence else agent.train_freq,
            gradient_steps=1,
            penalty=penalty,
            # unset in both: on, as for a per-loader learner (RunConfig resolves the single agent's)
            duration_discount=agent.duration_discount is not False
            if duration_discount is None
            else duration_discount,
            gradient_step_prob=agent.gradient_step_prob,
            target_update_episodes=agent.target_update_episodes,
            target_update_episodes_final=agent.target_update_final,
            exploration_decay=agent.epsilon_decay,
            fast_inference=agent.fast_inference,
            double_q=agent.double_q,
            n_steps=agent.n_steps,
            hysteresis=agent.hysteresis,
            munchausen_tau=agent.munchausen_tau,
            munchausen_start_episodes=munchausen_start_episodes(agent, episodes),
            learning_rate_final=agent.learning_rate_final,
            anneal_episodes=episodes,
            average_episodes=agent.average_episodes,
            rule_guidance=rule_guidance(agent),
            **replay,
            **common,
        )
    if agent.algo == "sb3-dqn":
        return DQN(
            "MlpPolicy",
            env,
            train_freq=agent.train_freq,
            gradient_steps=1,
            target_update_interval=SB3_DQN_TARGET_UPDATE_STEPS,
            **replay,
            **common,
        )
    from sb3_contrib import MaskablePPO

    return MaskablePPO(
        "MlpPolicy",
        env,
        learning_rate=agent.ppo_learning_rate,
        n_steps=agent.ppo_n_steps,
        batch_size=agent.ppo_batch_size,
        gamma=agent.gamma,
        policy_kwargs=policy_kwargs,
        **common,
    )


def munchausen_start_episodes(agent: AgentConfig, episodes: int | None) -> int:
    """``agent.munchausen_start``, a share of the run's budget, in training episodes."""
    return round(agent.munchausen_start * (episodes or 0))


def fit_to_budget(model: BaseAlgorithm, agent: AgentConfig, episodes: int) -> None:
    """Move a loaded model's schedules that run over the budget (the learning rate's fall, the
    target interval's change, Munchausen's start) to ``episodes``: a resumed run with a raised
    budget stretches them as a fresh model of that budget would have them."""
    if isinstance(model, MaskedDQN):
        model.anneal_episodes = episodes
        model.munchausen_start_episodes = munchausen_start_episodes(agent, episodes)


def rule_guidance(agent: AgentConfig) -> RuleGuidance | None:
    """The rule-guided options of ``agent`` (None without a ``guide_rule``)."""
    if agent.guide_rule == "none":
        return None
    return RuleGuidance(
        warmup=agent.rule_warmup,
        share=agent.rule_share,
        share_decay=agent.rule_share_decay,
        margin_loss_weight=agent.margin_loss_weight,
        margin=agent.margin,
        margin_anneal_episodes=agent.margin_anneal_episodes,
        margin_loss_final=agent.margin_loss_final,
        pretrain_steps=agent.pretrain_steps,
        keep_demonstrations=agent.keep_demonstrations,
    )


def load_model(algo: str, path: Path, env: VecEnv | None = None) -> BaseAlgorithm:
    return algo_class(algo).load(path, env=env, device="cpu")
