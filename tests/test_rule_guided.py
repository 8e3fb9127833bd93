"""Rule-guided learning (issue 12 item 3): the rule's action from the env, a warm-up that holds
the rule's actions, the rule's share of exploration and its decay, DQfD's large-margin loss and
its annealing, the demonstrations in the replay buffer, save/load and the config options."""

from __future__ import annotations

import itertools
import pickle
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from gantry_sb3.config.env import EnvConfig, RestrictionConfig
from gantry_sb3.config.files import ConfigError, load_preset
from gantry_sb3.config.line import LineConfig
from gantry_sb3.config.run import AgentConfig, load_run_config
from gantry_sb3.learning.demonstrations import (
    NO_RULE_ACTION,
    RuleGuidance,
    large_margin_loss,
    rule_guided_actions,
)
from gantry_sb3.learning.dqn import ActionRestrictions, MaskedDQN
from gantry_sb3.learning.models import build_model
from gantry_sb3.sim.backend import LineBackend
from gantry_sb3.sim.controllers import FifoController, HeuristicController
from gantry_sb3.sim.episode import run_episode
from gantry_sb3.sim.factory import make_line
from gantry_sb3.wrappers import AgentView, GlobalView, SharedLine, run_threads
from gantry_sb3.wrappers.decision import RuleAdvisor
from gantry_sb3.wrappers.info_keys import RULE_ACTION

th.set_num_threads(1)

RULES = {"fifo": FifoController, "heuristic": HeuristicController}


# -- helpers --------------------------------------------------------------------------------


class Recording:
    """A controller that records its decisions per loader, in order."""

    def __init__(self, controller: FifoController) -> None:
        self.controller = controller
        self.decisions: dict[int, list[int]] = {}

    def reset(self, line: LineBackend) -> None:
        self.controller.reset(line)

    def decide(self, line: LineBackend, loader: int) -> int:
        action = self.controller.decide(line, loader)
        self.decisions.setdefault(loader, []).append(action)
        return action


def rule_run(line_config: LineConfig, seed: int, rule: str, seconds: float) -> dict[int, list[int]]:
    """The rule's decisions per loader when it plays every loader of one episode alone."""
    line = make_line(line_config, 0)
    line.reset(seed)
    recording = Recording(RULES[rule]())
    recording.reset(line)
    run_episode(line, recording, seconds)
    return recording.decisions


def record_episode_seeds(line: Any) -> list[int]:
    """Spy on ``line.reset``: the seeds of the episodes the views start."""
    seeds: list[int] = []
    reset = line.reset

    def spy(seed: int | None = None) -> None:
        seeds.append(seed)
        reset(seed)

    line.reset = spy
    return seeds


def episodes_of(model: MaskedDQN) -> list[slice]:
    """The buffer rows of each complete episode (the last one may be cut off)."""
    buf = model.replay_buffer
    ends = np.flatnonzero(buf.dones[: buf.pos, 0]) + 1
    starts = [0, *ends.tolist()]
    return [slice(a, b) for a, b in zip(starts, [*ends.tolist(), buf.pos], strict=True)]


class StopAfterEpisodes(BaseCallback):
    """Close the shared line after ``episodes`` episodes; every learner then stops."""

    def __init__(self, shared: SharedLine, episodes: int) -> None:
        super().__init__()
        self.shared, self.episodes, self.seen = shared, episodes, 0

    def _on_step(self) -> bool:
        self.seen += int(self.locals["dones"].sum())
        if self.seen >= self.episodes:
            self.shared.close()
        return not self.shared.closed


def guided(env: Any, guidance: RuleGuidance, **kwargs: Any) -> MaskedDQN:
    defaults: dict[str, Any] = {"buffer_size": 20_000, "seed": 0, "learning_starts": 10**9}
    return MaskedDQN("MlpPolicy", env, rule_guidance=guidance, **{**defaults, **kwargs})


EXP2_NO_RULE_11 = EnvConfig(
    episode_minutes=10,
    restrictions=RestrictionConfig(enabled=[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 13]),
)


# -- the rule's action from the env ------------------------------------------------------------


def test_views_send_the_rules_action_only_with_a_rule() -> None:
    line = LineConfig(**load_preset("exp2-restricted")["line"])
    plain = AgentView(SharedLine(line, EnvConfig(), seed=0, co_players={1: FifoController()}), 0)
    _, info = plain.reset()
    assert RULE_ACTION not in info
    assert RULE_ACTION not in plain.step(int(np.flatnonzero(plain.action_masks())[0]))[4]

    shared = SharedLine(line, EnvConfig(), seed=0, co_players={1: FifoController()})
    view = AgentView(shared, 0, RuleAdvisor(FifoController()))
    _, info = view.reset()
    reference = FifoController()
    reference.reset(shared.line)
    expected = view.actions.to_local(reference.decide(shared.line, 0))
    assert info[RULE_ACTION] == expected >= 0
    assert view.action_masks()[info[RULE_ACTION]]


def test_a_drive_the_mask_bars_goes_up_to_the_neighbour() -> None:
    # With rule 11 on (exp2-restricted), the rule sometimes drives behind its neighbour,
    # expecting it to give way once blocked; the mask bars that drive, so the view sends the
    # allowed drive on the way nearest to the target (up to the neighbour), else wait.
    line = LineConfig(**load_preset("exp2-restricted")["line"])
    env = EnvConfig(restrictions=RestrictionConfig(enabled=list(range(1, 14))))
    shared = SharedLine(line, env, seed=0, co_players={1: FifoController()})
    recording = Recording(FifoController())
    view = AgentView(shared, 0, RuleAdvisor(recording))  # type: ignore[arg-type]
    acts = view.actions
    _, info = view.reset()
    barred = 0
    for _ in range(3000):
        chosen, rule = recording.decisions[0][-1], info[RULE_ACTION]
        mask = view.action_masks()
        assert mask[rule]
        if mask[acts.to_local(chosen)]:
            assert acts.to_global[rule] == chosen
        else:
            barred += 1
            pos = shared.line.loader_pos(0)
            assert chosen < shared.line.n_stations  # only drives are ever barred
            target = acts.to_global[rule]
            if rule != acts.wait:
                assert min(pos, chosen) < target < max(pos, chosen)
                on_the_way = range(
                    target + (1 if chosen > pos else -1), chosen, 1 if chosen > pos else -1
                )
                assert not any(mask[s - acts.lo] for s in on_the_way if acts.lo <= s <= acts.hi)
        _, _, _, truncated, info = view.step(rule)
        if truncated:
            _, info = view.reset()
    assert barred > 10


def test_advisor_resets_the_rule_once_per_episode() -> None:
    class Counting(FifoController):
        resets = 0

        def reset(self, line: LineBackend) -> None:
            Counting.resets += 1
            super().reset(line)

    line = make_line(LineConfig(**load_preset("three-loaders-4x2")["line"]), 0)
    advisor = RuleAdvisor(Counting())
    for episode in range(3):
        line.reset(episode)
        for _ in range(400):
            i = line.next_request(600.0)
            if i < 0:
                break
            line.apply(i, advisor.decide(line, i))
    assert Counting.resets == 3


# -- warm-up from the rule -------------------------------------------------------------------


@pytest.mark.parametrize("rule", ["fifo", "heuristic"])
def test_warmup_holds_the_rules_actions_one_loader(rule: str) -> None:
    """Every warm-up transition is the rule's decision: the episodes are those of the rule alone."""
    line = LineConfig(**load_preset("sarl-1-loader")["line"])
    env = EnvConfig(episode_minutes=10)
    shared = SharedLine(line, env, seed=3)
    seeds = record_episode_seeds(shared.line)
    view = AgentView(shared, 0, RuleAdvisor.named(rule))
    model = guided(DummyVecEnv([lambda: view]), RuleGuidance(warmup=True))
    model.learn(700)
    buf = model.replay_buffer
    actions = buf.actions[: buf.pos, 0, 0]
    np.testing.assert_array_equal(buf.demo_actions[: buf.pos, 0], actions)  # all demonstrations
    episodes = episodes_of(model)
    assert len(episodes) >= 2  # a complete episode and the start of the next
    for rows, seed in zip(episodes, seeds, strict=False):
        expected = rule_run(line, seed, rule, env.episode_seconds)[0]
        stored = [view.actions.to_global[a] for a in actions[rows]]
        assert stored == expected[: len(stored)]
        assert len(stored) == len(expected) or rows.stop == buf.pos


def test_warmup_holds_the_rules_actions_single_agent() -> None:
    line = LineConfig(**load_preset("sarl-1-loader")["line"])
    env = EnvConfig(episode_minutes=10)
    view = GlobalView(line, env, seed=5, rule=RuleAdvisor.named("heuristic"))
    seeds = record_episode_seeds(view.line)
    model = guided(DummyVecEnv([lambda: view]), RuleGuidance(warmup=True))
    model.learn(700)
    buf = model.replay_buffer
    actions = buf.actions[: buf.pos, 0, 0]
    np.testing.assert_array_equal(buf.demo_actions[: buf.pos, 0], actions)
    rows = episodes_of(model)[0]
    assert actions[rows].tolist() == rule_run(line, seeds[0], "heuristic", env.episode_seconds)[0]


@pytest.mark.parametrize("rule", ["fifo", "heuristic"])
def test_warmup_of_two_agents_is_the_rules_joint_play(rule: str) -> None:
    """Two threaded agents in warm-up play exactly as the rule playing both loaders: one advisor
    for the line keeps the rule's reservations coordinated, and resets once per episode."""
    line = LineConfig(**load_preset("exp2-restricted")["line"])
    shared = SharedLine(line, EXP2_NO_RULE_11, seed=11)
    seeds = record_episode_seeds(shared.line)
    advisor = RuleAdvisor.named(rule)
    views = [AgentView(shared, i, advisor) for i in range(2)]
    models = [guided(DummyVecEnv([lambda v=v: v]), RuleGuidance(warmup=True)) for v in views]

    def learn(model: MaskedDQN) -> None:
        model.learn(10**6, callback=StopAfterEpisodes(shared, 2))

    run_threads(shared, [lambda m=m: learn(m) for m in models], timeout=120)
    assert len(seeds) >= 2  # the views may have started a third episode before the stop
    expected = [rule_run(line, s, rule, EXP2_NO_RULE_11.episode_seconds) for s in seeds[:2]]
    for i, (model, view) in enumerate(zip(models, views, strict=True)):
        buf = model.replay_buffer
        actions = buf.actions[: buf.pos, 0, 0]
        np.testing.assert_array_equal(buf.demo_actions[: buf.pos, 0], actions)
        episodes = episodes_of(model)
        first = [view.actions.to_global[a] for a in actions[episodes[0]]]
        assert first == expected[0][i]
        second = [view.actions.to_global[a] for a in actions[episodes[1]]]
        assert second == expected[1][i][: len(second)] and len(second) > 100


def test_warmup_ends_at_learning_starts() -> None:
    line = LineConfig(**load_preset("exp2-restricted")["line"])
    env = EnvConfig(restrictions=RestrictionConfig(enabled=list(range(1, 14))))
    shared = SharedLine(line, env, seed=0, co_players={1: FifoController()})
    view = AgentView(shared, 0, RuleAdvisor.named("fifo"))
    rules: list[int] = []

    class Log(gym.Wrapper):
        def reset(self, **kw: Any) -> Any:
            obs, info = self.env.reset(**kw)
            rules.append(info.get(RULE_ACTION, NO_RULE_ACTION))
            return obs, info

        def step(self, action: Any) -> Any:
            out = self.env.step(action)
            rules.append(out[4].get(RULE_ACTION, NO_RULE_ACTION))
            return out

    model = guided(
        DummyVecEnv([lambda: Log(view)]),
        RuleGuidance(warmup=True),
        learning_starts=1500,
        exploration_initial_eps=0.0,
        exploration_final_eps=0.0,
    )
    model.learn(2000)
    buf = model.replay_buffer
    actions, demos = buf.actions[:2000, 0, 0], buf.demo_actions[:2000, 0]
    # rules[k] is the rule's action in the state of transition k (a reset info after each end)
    state_rules = []
    k = 0
    for done in buf.dones[:2000, 0]:
        state_rules.append(rules[k])
        k += 2 if done else 1  # the end's step info, then the next reset's
    state_rules = np.array(state_rules)
    assert (state_rules >= 0).all()  # the views always have a rule action within the mask
    np.testing.assert_array_equal(actions[:1500], state_rules[:1500])
    np.testing.assert_array_equal(demos[:1500], state_rules[:1500])
    assert (demos[1500:] == NO_RULE_ACTION).all()  # greedy after the warm-up: no demonstrations
    assert (actions[1500:] != state_rules[1500:]).any()


def test_warmup_without_a_rule_action_explores_and_stores_no_demonstration() -> None:
    model = guided(RuleEnv(no_rule_every=4), RuleGuidance(warmup=True), learning_starts=2000)
    model.learn(2000)
    buf = model.replay_buffer
    actions, demos = buf.actions[:2000, 0, 0], buf.demo_actions[:2000, 0]
    masks = buf.penalties[:2000, 0] == 0
    rules = masks.shape[1] - 1 - np.argmax(masks[:, ::-1], axis=1)  # RuleEnv's rule
    without = np.arange(2000) % 4 == 0  # the first state of an episode and every 4th after it
    np.testing.assert_array_equal(actions[~without], rules[~without])
    np.testing.assert_array_equal(demos[~without], rules[~without])
    assert (demos[without] == NO_RULE_ACTION).all()
    assert masks[np.flatnonzero(without), actions[without]].all()
    assert (actions[without] != rules[without]).mean() > 0.3  # random, not the rule's


def test_guidance_without_the_rules_actions_is_refused() -> None:
    line = LineConfig(**load_preset("sarl-1-loader")["line"])
    view = AgentView(SharedLine(line, EnvConfig(), seed=0), 0)
    model = guided(DummyVecEnv([lambda: view]), RuleGuidance(warmup=True))
    with pytest.raises(ValueError, match="rule_action"):
        model.learn(10)


# -- the rule in exploration -----------------------------------------------------------------


class RuleEnv(gym.Env):
    """Random masks, observed; fixed-length episodes; the 'rule' is the last allowed action."""

    def __init__(self, n_actions: int = 6, length: int = 200, no_rule_every: int = 0) -> None:
        self.observation_space = spaces.Box(0.0, 1.0, (n_actions,), np.float32)
        self.action_space = spaces.Discrete(n_actions)
        self.length = length
        self.no_rule_every = no_rule_every  # > 0: no rule action at every such step
        self.t = 0

    def _state(self) -> tuple[np.ndarray, dict[str, Any]]:
        rng, n = self.np_random, self.action_space.n
        self.mask = rng.random(n) < 0.6
        self.mask[0] = True
        self.rule = int(np.flatnonzero(self.mask)[-1])
        info = {
            "action_mask": self.mask.copy(),
            "penalty": np.where(self.mask, 0.0, 100.0).astype(np.float32),
            RULE_ACTION: self.rule,
        }
        if self.no_rule_every and self.t % self.no_rule_every == 0:
            info[RULE_ACTION] = NO_RULE_ACTION
        return self.mask.astype(np.float32), info

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        super().reset(seed=seed)
        self.t = 0
        return self._state()

    def step(self, action: int) -> Any:
        assert self.mask[int(action)]
        self.t += 1
        obs, info = self._state()
        return obs, 0.0, False, self.t >= self.length, info


NO_TRAINING = {"gradient_step_prob": 0.0, "episode_end_gradient_steps": 0}


@pytest.mark.parametrize("n_envs", [1, 3])
def test_rule_share_of_exploration_steps(n_envs: int) -> None:
    eps, share, n = 0.5, 0.4, 6000
    model = guided(
        DummyVecEnv([RuleEnv] * n_envs),
        RuleGuidance(share=share),
        learning_starts=0,
        exploration_decay=None,
        exploration_initial_eps=eps,
        exploration_final_eps=eps,
        **NO_TRAINING,
    )
    model.learn(n)
    buf = model.replay_buffer
    demos, actions = buf.demo_actions[: n // n_envs], buf.actions[: n // n_envs, :, 0]
    rate = (demos >= 0).mean()
    sd = np.sqrt(eps * share * (1 - eps * share) / n)
    assert abs(rate - eps * share) < 4 * sd
    np.testing.assert_array_equal(demos[demos >= 0], actions[demos >= 0])
    # the rule is RuleEnv's last allowed action
    masks = buf.penalties[: n // n_envs] == 0
    rules = masks.shape[2] - 1 - np.argmax(masks[:, :, ::-1], axis=2)
    np.testing.assert_array_equal(demos[demos >= 0], rules[demos >= 0])


def test_rule_share_decays_per_episode_once_training_has_begun() -> None:
    length = 400
    model = guided(
        RuleEnv(length=length),
        RuleGuidance(share=0.8, share_decay=0.5),
        learning_starts=0,
        exploration_decay=None,
        exploration_initial_eps=1.0,
        exploration_final_eps=1.0,
        **NO_TRAINING,
    )
    model.learn(6 * length)
    demos = model.replay_buffer.demo_actions[: 6 * length, 0].reshape(6, length) >= 0
    for episode, rate in enumerate(demos.mean(axis=1)):
        expected = 0.8 * 0.5**episode
        assert abs(rate - expected) < 4 * np.sqrt(expected * (1 - expected) / length) + 1e-9
    assert model._training_episodes == 6
    guidance = RuleGuidance(share=0.8, share_decay=0.5, warmup=True)
    assert guidance.exploration_share(True, 7) == 1.0  # a rule warm-up takes the rule always
    assert guidance.exploration_share(False, 3) == pytest.approx(0.1)


def test_a_barred_rule_action_is_never_taken() -> None:
    restrictions = ActionRestrictions(3, 4, 100.0)
    restrictions.set_allowed(0, np.array([True, False, True, True]))
    restrictions.set_allowed(1, np.array([True, True, False, True]))
    restrictions.set_allowed(2, np.array([False, False, False, True]))
    rule = np.array([1, 1, NO_RULE_ACTION])  # barred in state 0, allowed in state 1, none in 2
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(200):
        actions, by_rule = rule_guided_actions(
            rng, 1.0, 1.0, rule, restrictions, lambda: np.zeros(3, np.int64)
        )
        assert by_rule.tolist() == [False, True, False]
        assert actions[0] in (0, 2, 3) and actions[1] == 1 and actions[2] == 3
        seen.add(int(actions[0]))
        # one env at a time: the scalar path
        for i in range(3):
            one = ActionRestrictions(1, 4, 100.0)
            one.set_allowed(0, restrictions.allowed[i])
            action, by = rule_guided_actions(rng, 1.0, 1.0, rule[i : i + 1], one, lambda: None)
            assert by[0] == (i == 1) and one.allowed[0, action[0]]
            assert action[0] == 1 or i != 1
    assert seen == {0, 2, 3}


def test_greedy_steps_are_untouched_by_the_rule() -> None:
    restrictions = ActionRestrictions(2, 3, 100.0)
    rule = np.array([2, 2])
    actions, by_rule = rule_guided_actions(
        np.random.default_rng(0), 0.0, 1.0, rule, restrictions, lambda: np.array([0, 1])
    )
    assert actions.tolist() == [0, 1] and not by_rule.any()


# -- the large-margin loss -------------------------------------------------------------------


def test_margin_loss_on_a_hand_built_batch() -> None:
    q = th.tensor(
        [
            [1.0, 2.0, 0.5],  # a_E = 1 leads by more than the margin: 0
            [1.0, 1.8, 0.5],  # a_E = 1 leads by exactly the margin: 0
            [1.0, 2.0, 0.5],  # a_E = 0: max(1, 2.8, 1.3) - 1 = 1.8
            [1.0, 5.0, 0.5],  # a_E = 0, action 1 masked: max(1, 1.3) - 1 = 0.3 (not 4.8)
            [1.0, 1.5, 0.5],  # a_E = 1 leads by less than the margin: 1.8 - 1.5 = 0.3
            [9.0, 0.0, 0.0],  # no demonstration: 0
        ],
        requires_grad=True,
    )
    demo = th.tensor([[1], [1], [0], [0], [1], [NO_RULE_ACTION]])
    allowed = th.ones(6, 3, dtype=th.bool)
    allowed[3, 1] = False
    allowed[5, 0] = False  # a masked placeholder in a non-demonstration row changes nothing
    loss = large_margin_loss(q, demo, allowed, margin=0.8)
    assert loss.item() == pytest.approx((0 + 0 + 1.8 + 0.3 + 0.3 + 0) / 6)
    for row in (0, 1):
        one = large_margin_loss(q[row : row + 1], demo[row : row + 1], allowed[row : row + 1], 0.8)
        assert one.item() == 0.0
    loss.backward()
    # The gradient pushes Q(s, a_E) up and the margin-violating action down, nothing masked
    assert q.grad is not None
    assert q.grad[2, 0] < 0 and q.grad[2, 1] > 0 and q.grad[2, 2] == 0
    assert q.grad[3, 1] == 0 and q.grad[5].abs().sum() == 0


def test_margin_loss_annealing_reaches_zero() -> None:
    guidance = RuleGuidance(warmup=True, margin_loss_weight=2.0, margin_anneal_episodes=10)
    weights = [guidance.margin_weight(e) for e in range(13)]
    assert weights[0] == 2.0 and weights[5] == pytest.approx(1.0)
    assert weights[10:] == [0.0, 0.0, 0.0]
    assert all(a >= b for a, b in itertools.pairwise(weights))


def test_margin_loss_annealing_ends_at_its_final_weight() -> None:
    guidance = RuleGuidance(
        warmup=True, margin_loss_weight=1.0, margin_loss_final=0.25, margin_anneal_episodes=100
    )
    assert guidance.margin_weight(0) == 1.0
    assert guidance.margin_weight(50) == pytest.approx(0.625)
    assert guidance.margin_weight(100) == guidance.margin_weight(10_000) == 0.25


@pytest.mark.parametrize("steps", [0, 300])
def test_pretraining_steps_come_once_when_training_begins(steps: int) -> None:
    # No cadence and no episode-end steps: every update is a pre-training step
    model = guided(
        RuleEnv(length=100),
        RuleGuidance(warmup=True, margin_loss_weight=1.0, pretrain_steps=steps),
        learning_starts=500,
        **NO_TRAINING,
    )
    model.learn(500)
    assert model._n_updates == 0  # still in the warm-up
    model.learn(300, reset_num_timesteps=False)
    assert model._n_updates == steps
    model.learn(300, reset_num_timesteps=False)
    assert model._n_updates == steps  # once only


def test_kept_demonstrations_survive_the_buffer_wrapping_around() -> None:
    model = guided(
        RuleEnv(length=100),
        RuleGuidance(warmup=True, margin_loss_weight=1.0, keep_demonstrations=True),
        learning_starts=300,
        buffer_size=1000,
        **NO_TRAINING,
    )
    model.learn(300)
    buf = model.replay_buffer
    warmup = buf.observations[:300].copy(), buf.demo_actions[:300].copy()
    assert (warmup[1] >= 0).all()  # the warm-up is all demonstrations
    model.learn(2500, reset_num_timesteps=False)  # the buffer wraps around twice
    # kept: what was stored when training began, the warm-up and the step that began it
    assert buf.kept == 301 and buf.full
    assert (buf.observations[:300] == warmup[0]).all()
    assert (buf.demo_actions[:300] == warmup[1]).all()
    # everything after the kept part was overwritten by later, non-demonstration transitions
    assert (buf.demo_actions[300:] == -1).all()


def test_without_keeping_the_warmup_is_overwritten() -> None:
    model = guided(
        RuleEnv(length=100),
        RuleGuidance(warmup=True, margin_loss_weight=1.0),
        learning_starts=300,
        buffer_size=1000,
        **NO_TRAINING,
    )
    model.learn(1300)
    assert model.replay_buffer.kept == 0 and (model.replay_buffer.demo_actions == -1).all()


def test_margin_loss_teaches_the_rules_action_and_stops_when_annealed() -> None:
    """Trained on demonstrations with a zero reward, the margin loss alone makes the greedy
    choice the rule's; once annealed, training logs no margin loss."""
    model = guided(
        RuleEnv(length=100),
        RuleGuidance(warmup=True, margin_loss_weight=5.0, margin_anneal_episodes=3),
        learning_starts=2000,
        learning_rate=3e-3,
        **NO_TRAINING,
    )
    model.learn(2000)  # the warm-up: 2000 demonstrations
    buf = model.replay_buffer
    assert (buf.demo_actions[:2000, 0] == buf.actions[:2000, 0, 0]).all()
    obs = buf.observations[:2000, 0]
    masks = buf.penalties[:2000, 0] == 0
    rules = buf.actions[:2000, 0, 0]

    def agreement() -> float:
        q = model.q_net(th.as_tensor(obs)).detach().numpy()
        return float((np.where(masks, q, -np.inf).argmax(axis=1) == rules).mean())

    before = agreement()
    model.train(gradient_steps=600, batch_size=64)
    assert agreement() > max(0.9, before + 0.3)
    logged = model.logger.name_to_value
    assert logged["train/margin_loss"] >= 0 and logged["train/margin_weight"] == 5.0
    model._training_episodes = 3
    model.logger.name_to_value.clear()
    model.train(gradient_steps=5, batch_size=64)
    assert "train/margin_loss" not in model.logger.name_to_value


# -- save, load, resume ----------------------------------------------------------------------


def test_save_load_keeps_guidance_demonstrations_and_schedules(tmp_path: Path) -> None:
    guidance = RuleGuidance(warmup=True, share=0.5, share_decay=0.9, margin_loss_weight=1.0)
    model = guided(RuleEnv(length=50), guidance, learning_starts=300)
    model.learn(600)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "replay.pkl")
    loaded = MaskedDQN.load(tmp_path / "model.zip", env=RuleEnv(length=50))
    assert loaded.rule_guidance == guidance
    assert loaded._training_episodes == model._training_episodes > 0
    loaded.load_replay_buffer(tmp_path / "replay.pkl")
    np.testing.assert_array_equal(
        loaded.replay_buffer.demo_actions, model.replay_buffer.demo_actions
    )
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.replay_buffer.pos == 800
    assert (loaded.replay_buffer.demo_actions[600:800, 0] >= 0).any()

    # A buffer pickled before it held demonstrations loads as holding none
    old = model.replay_buffer
    del old.demo_actions
    with open(tmp_path / "old.pkl", "wb") as f:
        pickle.dump(old, f)
    loaded.load_replay_buffer(tmp_path / "old.pkl")
    assert (loaded.replay_buffer.demo_actions == NO_RULE_ACTION).all()


def test_unguided_model_is_the_studys() -> None:
    model = MaskedDQN("MlpPolicy", RuleEnv(), seed=0)
    assert not model.rule_guidance.active
    line = load_run_config(preset="exp2-restricted")
    assert line.agent.guide_rule == "none"
    env = DummyVecEnv([lambda: RuleEnv()])
    built = build_model(line.agent, env, penalty=100.0, seed=0, tensorboard_log=None)
    assert isinstance(built, MaskedDQN) and not built.rule_guidance.active
    agent = line.agent.model_copy(update={"guide_rule": "fifo", "rule_share": 0.3})
    built = build_model(agent, env, penalty=100.0, seed=0, tensorboard_log=None)
    assert isinstance(built, MaskedDQN)
    assert built.rule_guidance == RuleGuidance(warmup=True, share=0.3)
    assert built.learning_rate_final is None
    agent = line.agent.model_copy(update={"learning_rate_final": 1e-4})
    built = build_model(agent, env, penalty=100.0, seed=0, tensorboard_log=None, episodes=300)
    assert isinstance(built, MaskedDQN)
    assert (built.learning_rate_final, built.anneal_episodes) == (1e-4, 300)


# -- config --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("agent", "message"),
    [
        (
            {"rule_share": 0.2},
            "keep_demonstrations and rule_guard need a guide_rule",
        ),
        (
            {"margin_loss_weight": 1.0},
            "keep_demonstrations and rule_guard need a guide_rule",
        ),
        ({"guide_rule": "fifo", "algo": "maskable-ppo"}, "guide_rule needs algo dqn"),
        ({"learning_rate_final": 1e-4, "algo": "sb3-dqn"}, "learning_rate_final needs algo dqn"),
        ({"learning_rate_final": 0.0}, "learning_rate_final"),
        (
            {"guide_rule": "fifo", "rule_warmup": False, "margin_loss_weight": 1.0},
            "margin_loss_weight needs demonstrations",
        ),
        ({"guide_rule": "fifo", "rule_share": 1.5}, "rule_share"),
        ({"guide_rule": "planner"}, "guide_rule"),
        (
            {"pretrain_steps": 100},
            "pretrain_steps, keep_demonstrations and rule_guard need a guide_rule",
        ),
        ({"keep_demonstrations": True}, "keep_demonstrations and rule_guard need a guide_rule"),
        ({"rule_guard": True}, "rule_guard need a guide_rule"),
        (
            {"guide_rule": "fifo", "margin_loss_weight": 0.5, "margin_loss_final": 1.0},
            "margin_loss_final must be at most margin_loss_weight",
        ),
    ],
)
def test_config_refuses_guidance_that_cannot_work(agent: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message) as err:
        load_run_config(preset="exp2-restricted", overrides={"agent": agent})
    assert "\n" not in str(err.value)


def test_config_options_are_documented() -> None:
    fields = AgentConfig.model_fields
    for name in (
        "guide_rule",
        "rule_warmup",
        "rule_share",
        "rule_share_decay",
        "margin_loss_weight",
        "margin",
        "margin_anneal_episodes",
        "margin_loss_final",
        "pretrain_steps",
        "keep_demonstrations",
        "rule_guard",
        "learning_rate_final",
        "average_episodes",
        "munchausen_tau",
        "munchausen_start",
        "target_update_final",
        "n_steps",
        "hysteresis",
    ):
        assert fields[name].description, name


# -- training runs -------------------------------------------------------------------------


@pytest.mark.parametrize("sarl", [False, True])
def test_guided_run_resumes_from_its_checkpoint(tmp_path: Path, sarl: bool) -> None:
    from gantry_sb3.learning.models import load_model
    from gantry_sb3.learning.rundir import RunDirectory
    from gantry_sb3.learning.trainer import Trainer

    agent = {
        "learning_starts": 100,
        "buffer_size": 5_000,
        "epsilon_decay": 0.9,
        "guide_rule": "heuristic",
        "rule_share": 0.5,
        "rule_share_decay": 0.9,
        "margin_loss_weight": 1.0,
        "learning_rate_final": 1e-4,
        "average_episodes": 3,
        "munchausen_tau": 0.03,
        "munchausen_start": 0.5,
    }
    training = {"episodes": 2, "checkpoint_every": 1, "save_replay": True, "sarl": sarl}
    cfg = load_run_config(
        "exp2-restricted",
        overrides={"env": {"episode_minutes": 2.0}, "agent": agent, "training": training},
    )
    run = RunDirectory(tmp_path / "run")
    run.create()
    Trainer(cfg, run).run()
    first = load_model("dqn", run.model_path(0, "checkpoint"))
    assert isinstance(first, MaskedDQN) and first.rule_guidance.share == 0.5
    assert first.anneal_episodes == 2
    assert first.munchausen_start_episodes == 1
    more = cfg.model_copy(update={"training": cfg.training.model_copy(update={"episodes": 4})})
    Trainer(more, run, resume=True).run()
    final = load_model("dqn", run.model_path(0, "final"))
    assert isinstance(final, MaskedDQN)
    assert final.rule_guidance == first.rule_guidance
    # The weight average is kept through the checkpoint, apart from the latest weights
    assert final._n_updates > 0 and final.average_episodes == 3
    assert not th.equal(final.acting_q_net.q_net[0].weight, final.q_net.q_net[0].weight)
    assert final.anneal_episodes == 4  # the raised budget stretches the learning rate's fall
    assert final.munchausen_start_episodes == 2  # and moves Munchausen's start with it
    # The rule's clock goes on from the checkpoint's. A model is saved at an episode's end
    # before it counts that episode (SB3 calls back first), as for ε: +1 or +2 after 2 episodes.
    assert first._training_episodes + 1 <= final._training_episodes <= first._training_episodes + 2
    final.load_replay_buffer(run.replay_path(0))
    buf = final.replay_buffer
    demos = buf.demo_actions[: buf.pos, 0]
    assert (demos >= 0).sum() > 100  # the warm-up's and the rule share's
    np.testing.assert_array_equal(demos[demos >= 0], buf.actions[: buf.pos, 0, 0][demos >= 0])


@pytest.mark.parametrize(
    ("preset", "rule"), [("products-three-loaders", "fifo"), ("exp2-kinematic", "heuristic")]
)
def test_auto_guide_rule_is_the_better_rule_on_the_line(preset: str, rule: str) -> None:
    from gantry_sb3.learning.evaluation import better_rule, run_episodes

    line = load_run_config(preset=preset).line
    assert better_rule(line, 3, 1.0, 1000) == rule
    scores = {
        name: run_episodes(line, RULES[name](), 3, 1.0, 1000).throughput_per_hour.mean
        for name in RULES
    }
    assert scores[rule] > min(scores.values())
