"""Per-agent views, restrictions, rewards, the global view, PettingZoo, threads."""

from __future__ import annotations

import itertools
import threading
import time
import warnings
from collections.abc import Callable

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gantry_sb3.config.env import Restriction, RestrictionConfig, RewardConfig
from gantry_sb3.config.files import load_preset, preset_names
from gantry_sb3.learning.players import ModelCoPlayer
from gantry_sb3.sim import (
    Completion,
    FifoController,
    Kind,
    Line,
    LineConfig,
    LoaderConfig,
    RewardType,
    make_line,
    run_episode,
)
from gantry_sb3.sim.line import EMPTY, FAILED, FINISHED, PROCESSING, WAIT
from gantry_sb3.wrappers import (
    AgentView,
    EnvConfig,
    GlobalView,
    SharedLine,
    SharedLineAbortedError,
    run_threads,
)
from gantry_sb3.wrappers.restrictions import ActionRules
from gantry_sb3.wrappers.rewards import RewardCalculator

ALL_RULES = RestrictionConfig(enabled=tuple(range(1, 14)))
CI, A, B, C, D, E, F, CO = range(8)  # stations of the 3x2 presets


def preset(name: str) -> LineConfig:
    return LineConfig(**load_preset(name)["line"])


def sample(mask: np.ndarray, rng: np.random.Generator) -> int:
    idx = np.flatnonzero(mask)
    return int(idx[rng.integers(len(idx))])


class Scripted:
    """A co-player (or script) answering requests from a list, recording the request times."""

    def __init__(self, actions: list[int]) -> None:
        self.actions = list(actions)
        self.times: list[float] = []

    def reset(self, line: Line) -> None:
        pass

    def decide(self, line: Line, loader: int) -> int:
        self.times.append(line.time)
        return self.actions.pop(0)


class MaskedRandom:
    """Every loader random among the actions allowed by the restrictions (a sim controller)."""

    def __init__(self, line: Line, config: RestrictionConfig, seed: int) -> None:
        self.rules = [ActionRules(line, i, config) for i in range(line.n_loaders)]
        self.rng = np.random.default_rng(seed)

    def reset(self, line: Line) -> None:
        pass

    def decide(self, line: Line, loader: int) -> int:
        r = self.rules[loader]
        r.update()
        return r.actions.to_global[sample(r.mask, self.rng)]


# ---------------------------------------------------------------------------- scripted sequence
# Loader 1 (index 0) works at Conveyor_In, loader 2 (index 1) at Station_C. Loads take 1 s,
# unloads 3 s (invalid ones as long), the drive C -> D 0.5 s; the episode ends at 6 s. The
# scripts below make the line's requests come as L1, L2, L1, L1, L2, L2, L2, L1, L2.
SCRIPT_LINE = LineConfig(
    steps=3,
    machines_per_step=2,
    load_time=1.0,
    unload_time=3.0,
    travel_times=[1.0, 1.0, 1.0, 0.5, 1.0, 1.0, 1.0],
    loaders=[{"area": ("Conveyor_In", "Station_D")}, {"area": ("Station_C", "Conveyor_Out")}],
)
SCRIPT_ENV = EnvConfig(episode_minutes=0.1)
LOAD, UNLOAD = 8, 9  # global ids on the 8-station line
SCRIPT = {0: [LOAD, LOAD, UNLOAD, UNLOAD], 1: [UNLOAD, LOAD, D, LOAD, LOAD]}
REQUESTS = [
    (0, 0.0),
    (1, 0.0),
    (0, 1.0),
    (0, 2.0),
    (1, 3.0),
    (1, 4.0),
    (1, 4.5),
    (0, 5.0),
    (1, 5.5),
]
# Per loader: request times, then (duration, truncated) of each transition.
OWN = {
    0: ([0.0, 1.0, 2.0, 5.0, 6.0], [(1.0, False), (1.0, False), (3.0, False), (1.0, True)]),
    1: (
        [0.0, 3.0, 4.0, 4.5, 5.5, 6.0],
        [(3.0, False), (1.0, False), (0.5, False), (1.0, False), (0.5, True)],
    ),
}


def run_scripted_view(i: int) -> tuple[list[float], list[tuple[float, bool]], Scripted, AgentView]:
    other = Scripted(SCRIPT[1 - i])
    shared = SharedLine(SCRIPT_LINE, SCRIPT_ENV, seed=0, co_players={1 - i: other})
    view = AgentView(shared, i)
    local = [view.actions.to_local(a) for a in SCRIPT[i]]
    _, info = view.reset()
    times, steps = [info["sim_time"]], []
    for a in local:
        _, _, term, trunc, info = view.step(a)
        assert not term
        times.append(info["sim_time"])
        steps.append((info["duration"], trunc))
        if trunc:
            break
    return times, steps, other, view


@pytest.mark.parametrize("i", [0, 1])
def test_scripted_requests_one_view(i: int) -> None:
    times, steps, other, _ = run_scripted_view(i)
    assert (times, steps) == OWN[i]
    # The co-player was asked exactly at the other loader's requests.
    assert other.times == [t for j, t in REQUESTS if j != i]


def test_scripted_passive_changes_and_rewards() -> None:
    shared = SharedLine(SCRIPT_LINE, SCRIPT_ENV, seed=0, co_players={1: Scripted(SCRIPT[1])})
    view = AgentView(shared, 0)
    names = view.describe()
    obs, _ = view.reset()
    assert obs[names.index("grip=empty")] == 1
    # At t=0 loader 2 has not been served yet: it is idle at Station_C.
    assert obs[names.index("L2.do=idle")] == 1 and obs[names.index("L2.pos=Station_C")] == 1
    obs, r, _, _, info = view.step(view.actions.load)  # valid load at Conveyor_In
    assert (r, info["reward_type"], info["valid"]) == (1.0, "LOAD", True)
    assert obs[names.index("grip=step1")] == 1
    assert obs[names.index("L2.do=unload")] == 1  # loader 2's action, seen passively
    obs, r, _, _, info = view.step(view.actions.load)  # gripper full: a no-op
    assert (r, info["reward_type"], info["valid"]) == (0.0, "INVALID", False)
    obs, _, _, _, info = view.step(view.actions.unload)  # 2 s -> 5 s
    # Meanwhile loader 2 drove to D (4 .. 4.5) and started loading there.
    assert obs[names.index("L2.pos=Station_D")] == 1 and obs[names.index("L2.do=load")] == 1


def test_scripted_requests_two_threads() -> None:
    shared = SharedLine(SCRIPT_LINE, SCRIPT_ENV, seed=0)
    views = [AgentView(shared, 0), AgentView(shared, 1)]
    order: list[tuple[int, float]] = []
    own: dict[int, tuple[list[float], list[tuple[float, bool]]]] = {}

    def agent(i: int) -> None:
        view = views[i]
        _, info = view.reset()
        order.append((i, info["sim_time"]))  # only the thread holding the turn runs
        times, steps = [info["sim_time"]], []
        for a in SCRIPT[i]:
            _, _, _, trunc, info = view.step(view.actions.to_local(a))
            times.append(info["sim_time"])
            steps.append((info["duration"], trunc))
            if trunc:
                break
            order.append((i, info["sim_time"]))
        own[i] = (times, steps)

    run_threads(shared, [lambda: agent(0), lambda: agent(1)], timeout=10)
    assert order == REQUESTS
    assert own == OWN


# ---------------------------------------------------------------------------- restrictions
class StagedLine(Line):
    """A line whose loader state a test sets directly (layout and machines as configured)."""

    def stage(
        self,
        pos: list[int],
        gripper: list[int] | None = None,
        machines: dict[int, int] | None = None,
        ci: int = 0,
        kinds: list[int] | None = None,
    ) -> StagedLine:
        n = len(pos)
        self._pos, self._grip = list(pos), list(gripper or [-1] * n)
        self._kinds = list(kinds or [WAIT] * n)
        self.machine = [EMPTY] * self.n_stations
        for s, state in (machines or {}).items():
            self.machine[s] = state
        self.ci_count = ci
        return self

    def loader_pos(self, i: int) -> int:
        return self._pos[i]

    def gripper(self, i: int) -> int:
        return self._grip[i]

    def loader_kind(self, i: int) -> int:
        return self._kinds[i]

    def loader_blocked(self, i: int) -> bool:
        return False


def staged(name: str, **state: object) -> StagedLine:
    return StagedLine(preset(name), seed=0).stage(**state)  # type: ignore[arg-type]


def local(rules: ActionRules, what: str) -> int:
    """Local id of 'load', 'unload', 'wait' or a station index (drive)."""
    acts = rules.actions
    if isinstance(what, int):
        return acts.to_local(what)
    return {"load": acts.load, "unload": acts.unload, "wait": acts.wait}[what]


X2, X1, X5 = "exp2-restricted", "exp1-all-stations", "exp5-failures-restricted"
# (rule, preset, loader, action, state that triggers it, state that does not)
RULE_CASES = [
    (1, X2, 0, "load", dict(pos=[CI, E], gripper=[0, -1], ci=1), dict(pos=[CI, E], ci=1)),
    (2, X2, 0, "load", dict(pos=[A, E]), dict(pos=[A, E], machines={A: FINISHED})),
    (2, X2, 0, "load", dict(pos=[CI, E], ci=0), dict(pos=[CI, E], ci=2)),
    (
        3,
        X2,
        0,
        "load",
        dict(pos=[A, E], machines={A: PROCESSING}),
        dict(pos=[A, E], machines={A: FINISHED}),
    ),
    (
        3,
        X5,
        0,
        "load",
        dict(pos=[A, E], machines={A: FAILED}),
        dict(pos=[A, E], machines={A: FINISHED}),
    ),
    (4, X2, 1, "load", dict(pos=[A, CO]), dict(pos=[A, E], machines={E: FINISHED})),
    (
        5,
        X2,
        0,
        "load",
        dict(pos=[A, E], machines={A: FINISHED, C: PROCESSING, D: FINISHED}),
        dict(pos=[A, E], machines={A: FINISHED, C: PROCESSING}),
    ),
    (6, X2, 0, "unload", dict(pos=[A, E]), dict(pos=[A, E], gripper=[0, -1])),
    (7, X2, 0, "unload", dict(pos=[CI, E], gripper=[0, -1]), dict(pos=[A, E], gripper=[0, -1])),
    (
        8,
        X2,
        0,
        "unload",
        dict(pos=[A, E], gripper=[0, -1], machines={A: PROCESSING}),
        dict(pos=[A, E], gripper=[0, -1]),
    ),
    (9, X2, 0, "unload", dict(pos=[C, E], gripper=[0, -1]), dict(pos=[C, E], gripper=[1, -1])),
    (9, X2, 1, "unload", dict(pos=[A, CO], gripper=[-1, 2]), dict(pos=[A, CO], gripper=[-1, 3])),
    (10, X2, 0, A, dict(pos=[A, E]), dict(pos=[B, E])),
    (11, X1, 0, D, dict(pos=[A, C]), dict(pos=[A, D])),  # loader 2 at C bars loader 1 from D..F
    (11, X1, 0, F, dict(pos=[A, C]), dict(pos=[A, F])),  # the neighbour's own station is fine
    (11, X1, 1, B, dict(pos=[C, F]), dict(pos=[B, F])),
    (
        12,
        X2,
        0,
        "load",
        dict(pos=[D, F], machines={D: FINISHED}),
        dict(pos=[B, F], machines={B: FINISHED}),
    ),
    (  # exp6: loader 1 reaches steps 1-3 (A..F); F's workpiece needs step 4 (G, H)
        12,
        "exp6-five-steps",
        0,
        "load",
        dict(pos=[F, 8], machines={F: FINISHED}),
        dict(pos=[D, 8], machines={D: FINISHED}),
    ),
]


@pytest.mark.parametrize(("rule", "name", "loader", "action", "on", "off"), RULE_CASES)
def test_each_restriction(
    rule: int, name: str, loader: int, action: object, on: dict, off: dict
) -> None:
    alone = RestrictionConfig(enabled=(rule,))
    for state, triggers in ((on, True), (off, False)):
        line = staged(name, **state)
        rules = ActionRules(line, loader, alone)
        a = local(rules, action)  # type: ignore[arg-type]
        assert rules.violations(a) == ([Restriction(rule)] if triggers else []), state
        rules.update()
        assert rules.mask[a] == (not triggers)
        # Switched off, the rule never restricts.
        off_rules = ActionRules(line, loader, RestrictionConfig(enabled=()))
        off_rules.update()
        assert off_rules.mask.all() and off_rules.violations(a) == []


def test_rule_12_is_on_by_default_and_delivery_is_allowed() -> None:
    # Loader 1 (Conveyor_In..Station_D) at D's finished workpiece: its next step (E, F) is
    # outside the area, so loading it would hold the gripper full for good.
    line = staged(X2, pos=[D, F], machines={D: FINISHED})
    rules = ActionRules(line, 0)
    rules.update()
    assert not rules.mask[rules.actions.load] and not rules.explore[rules.actions.load]
    assert rules.violations(rules.actions.load) == [Restriction.LOAD_NEXT_STEP_OUTSIDE_AREA]
    study = ActionRules(line, 0, RestrictionConfig(enabled=(*range(1, 12), 13)))
    study.update()
    assert study.mask[study.actions.load]  # the study's all-stations list: it may (and is stuck)
    line = staged(X2, pos=[A, CO], gripper=[-1, 3])
    rules = ActionRules(line, 1, ALL_RULES)
    rules.update()
    assert rules.mask[rules.actions.unload]


def test_exploration_mask_drops_idle_wait() -> None:
    # Nothing processing in loader 2's area, the neighbour waits: waiting can only time out.
    line = staged(X2, pos=[A, E], kinds=[WAIT, WAIT])
    rules = ActionRules(line, 1)
    rules.update()
    w = rules.actions.wait
    assert rules.mask[w] and not rules.explore[w]
    assert (rules.explore <= rules.mask).all()
    for state in (
        dict(pos=[A, E], machines={F: PROCESSING}),  # a machine will finish
        dict(pos=[A, E], kinds=[Kind.DRIVE, WAIT]),  # the neighbour will arrive
    ):
        rules = ActionRules(staged(X2, **state), 1)
        rules.update()
        assert rules.explore[w]
    # Conveyor_In empty: the next arrival is a change, for the loader whose area holds it.
    rules = ActionRules(staged(X2, pos=[A, E], ci=0), 0)
    rules.update()
    assert rules.explore[rules.actions.wait]
    off = ActionRules(staged(X2, pos=[A, E]), 1, RestrictionConfig(prune_idle_wait=False))
    off.update()
    assert off.explore[w]


def test_wait_is_kept_when_nothing_else_is_allowed() -> None:
    # Loader 1's area is Conveyor_In alone; with a full gripper nothing but wait is allowed.
    cfg = LineConfig(
        loaders=[{"area": ("Conveyor_In", "Conveyor_In")}, {"area": ("Station_A", "Conveyor_Out")}]
    )
    line = StagedLine(cfg, seed=0).stage(pos=[CI, A], gripper=[0, -1], ci=1)
    rules = ActionRules(line, 0, ALL_RULES)
    rules.update()
    assert rules.actions.n == 4  # drive Conveyor_In, load, unload, wait
    assert rules.mask.tolist() == [False, False, False, True]
    assert rules.explore.tolist() == [False, False, False, True]


def test_env_config() -> None:
    cfg = EnvConfig()
    assert (cfg.episode_minutes, cfg.observation, cfg.penalty) == (20.0, "local", 100.0)
    assert cfg.restrictions.enabled == tuple(range(1, 14)) and cfg.rewards.deliver == 5.0
    with pytest.raises(ValueError):
        EnvConfig(episode_minute=5)  # type: ignore[call-arg]
    with pytest.raises(ValueError):
        EnvConfig(observation="everything")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        cfg.penalty = 5.0  # type: ignore[misc]
    nested = EnvConfig(
        **{"restrictions": {"enabled": [1, 12]}, "rewards": {"function": "graduated"}}
    )
    assert nested.restrictions.enabled == (1, 12) and nested.rewards.function == "graduated"


def test_restriction_config_validation() -> None:
    assert RestrictionConfig().enabled == tuple(range(1, 14))
    assert RestrictionConfig(enabled=[12, 3, 3]).enabled == (3, 12)
    with pytest.raises(ValueError, match="unknown restriction"):
        RestrictionConfig(enabled=(14,))
    with pytest.raises(ValueError):
        RestrictionConfig(bogus=1)  # type: ignore[call-arg]


def test_study_all_stations_presets_pin_the_rules_they_were_measured_with() -> None:
    # Rule 12 became a default after their figures (docs/results.md); the others take it.
    pinned = {
        "exp1-all-stations",
        "exp5-failures-all-stations",
        "exp5-failures-sarl",
        "sarl-2-loaders",
        "exp6-five-steps",
        "exp6-five-steps-slowed",
    }
    for name in preset_names():
        enabled = EnvConfig(**(load_preset(name).get("env") or {})).restrictions.enabled
        assert enabled == ((*range(1, 12), 13) if name in pinned else tuple(range(1, 14))), name


PRESETS = preset_names()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(PRESETS), seed=st.integers(0, 10_000), n=st.integers(0, 400))
def test_masks_agree_with_simulator(name: str, seed: int, n: int) -> None:
    """Random states: rules 1-10 allow only valid actions; valid ones are barred only by 5/11/12/13."""
    from gantry_sb3.sim import RandomController

    line = Line(preset(name), seed=seed)
    ctrl = RandomController(seed)
    i = line.next_request()
    for _ in range(n):
        line.apply(i, ctrl.decide(line, i))
        i = line.next_request()
    loads = ActionRules(line, i, RestrictionConfig(enabled=tuple(range(1, 10))))
    loads.update()
    acts = loads.actions
    for a in (acts.load, acts.unload, acts.wait):
        if loads.mask[a]:
            assert line.is_valid(i, acts.to_global[a]), (a, loads.violations(a))
    strict = ActionRules(line, i, RestrictionConfig(enabled=tuple(range(1, 11))))
    full = ActionRules(line, i, ALL_RULES)
    strict.update()
    full.update()
    acts = full.actions
    for a in range(acts.n):
        g = acts.to_global[a]
        valid = line.is_valid(i, g)
        if strict.mask[a]:
            assert valid, (a, strict.violations(a))
        # The fast mask is the reference rule by rule.
        assert full.mask[a] == (not full.violations(a)), a
        if valid and not full.mask[a]:
            assert set(full.violations(a)) <= {
                Restriction.LOAD_NEXT_STEP_OCCUPIED,
                Restriction.LOAD_NEXT_STEP_OUTSIDE_AREA,
                Restriction.DRIVE_BEHIND_NEIGHBOUR,
                Restriction.DRIVE_INTO_BLOCKED_NEIGHBOUR,
            }
    assert full.mask[acts.wait] and full.explore.any() and (full.explore <= full.mask).all()


@settings(max_examples=14, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(PRESETS), seed=st.integers(0, 10_000))
def test_masked_random_policy_is_always_valid_and_finishes(name: str, seed: int) -> None:
    line = Line(preset(name), seed=seed)
    policy = MaskedRandom(line, ALL_RULES, seed)
    policy.reset(line)
    while (i := line.next_request(3 * 3600.0)) >= 0:
        assert line.completion[i].valid
        line.apply(i, policy.decide(line, i))
    stats = line.stats()
    assert sum(stats.invalid) == 0
    assert stats.finished > 0


# ---------------------------------------------------------------------------- rewards
def completion(kind: Kind, rtype: RewardType, step: int = -1, action: int = 0) -> Completion:
    return Completion(action, kind, 1.0, False, rtype, step, 1.0, rtype != RewardType.INVALID)


def test_reward_functions() -> None:
    L, U, W, DR = Kind.LOAD, Kind.UNLOAD, Kind.WAIT, Kind.DRIVE
    events = [
        completion(L, RewardType.LOAD),
        completion(U, RewardType.UNLOAD, step=0),
        completion(U, RewardType.UNLOAD, step=2),
        completion(U, RewardType.DELIVER),
        completion(W, RewardType.WAIT_BLOCKING),
        completion(W, RewardType.NONE),
        completion(L, RewardType.INVALID),
        completion(DR, RewardType.NONE),
        completion(DR, RewardType.NONE),
    ]
    default = RewardCalculator(RewardConfig(), n_steps=3, n_loaders=1)
    assert [default.reward(0, c) for c in events] == [1, 2, 2, 5, -3, 0, 0, 0, 0]
    graduated = RewardCalculator(RewardConfig(function="graduated"), n_steps=3, n_loaders=1)
    assert [graduated.reward(0, c) for c in events] == [1, 1, 3, 4, -3, 0, 0, 0, 0]
    cfg = RewardConfig(drive_penalty="consecutive", invalid=-0.5)
    consecutive = RewardCalculator(cfg, n_steps=3, n_loaders=2)
    assert [consecutive.reward(0, c) for c in events] == [1, 2, 2, 5, -3, 0, -0.5, 0, -1]
    # Per loader: loader 1's drive is not loader 0's previous action.
    assert consecutive.reward(1, events[-1]) == 0
    consecutive.reset()
    assert consecutive.reward(0, events[-1]) == 0
    every = RewardCalculator(RewardConfig(drive_penalty="every", drive_penalty_value=-2), 3, 1)
    assert [every.reward(0, c) for c in events[-3:]] == [0, -2, -2]
    assert default.reward(0, Completion(-1, Kind.IDLE, 0, False, RewardType.NONE, -1, 0, True)) == 0


@pytest.mark.parametrize("function", ["default", "graduated"])
def test_rewards_on_a_scripted_episode(function: str) -> None:
    """One loader serves the whole line by FIFO's decisions; every reward matches its event."""
    env = EnvConfig(
        episode_minutes=10, rewards=RewardConfig(function=function, drive_penalty="consecutive")
    )
    shared = SharedLine(preset("sarl-1-loader"), env, seed=3)
    view = AgentView(shared, 0)
    line = shared.line
    script = FifoController()
    view.reset()
    script.reset(line)
    counts = dict.fromkeys(RewardType, 0)
    prev = Kind.IDLE
    while True:
        a = view.actions.to_local(script.decide(line, 0))
        _, r, _, trunc, info = view.step(a)
        if trunc:
            assert r == 0.0
            break
        c = line.completion[0]
        assert info["reward_type"] == c.reward_type.name
        expected = {
            RewardType.LOAD: 1.0,
            RewardType.UNLOAD: 2.0 if function == "default" else c.step + 1.0,
            RewardType.DELIVER: 5.0 if function == "default" else 4.0,
            RewardType.WAIT_BLOCKING: -3.0,
        }.get(c.reward_type, 0.0)
        if c.kind == Kind.DRIVE and prev == Kind.DRIVE:
            expected -= 1.0
        assert r == expected
        prev = c.kind
        counts[c.reward_type] += 1
    assert counts[RewardType.DELIVER] == line.finished > 0
    assert counts[RewardType.INVALID] == 0


def fifo_view_rewards(rewards: RewardConfig, n_views: int) -> tuple[list[list[float]], int]:
    """The first ``n_views`` loaders of the three-loader line as views, by FIFO's decisions (the
    rest co-players): each view's rewards, and the workpieces the line delivered."""
    env = EnvConfig(episode_minutes=30, rewards=rewards)
    shared = SharedLine(preset("three-loaders-4x2"), env, seed=5)
    views = [AgentView(shared, i) for i in range(n_views)]
    script = FifoController()  # one for all views (one thread runs at a time): shared jobs
    got: list[list[float]] = [[] for _ in range(n_views)]

    def agent(i: int) -> None:
        view = views[i]
        view.reset()
        if i == 0:
            script.reset(shared.line)
        while True:
            _, r, _, trunc, _ = view.step(view.actions.to_local(script.decide(shared.line, i)))
            got[i].append(r)
            if trunc:
                return

    run_threads(shared, [lambda i=i: agent(i) for i in range(n_views)], timeout=60)
    return got, shared.line.finished


def line_share_rewards(share: float) -> tuple[list[list[float]], int]:
    """Two views of the three-loader line by FIFO's decisions, loader 2 a co-player: rewards."""
    return fifo_view_rewards(RewardConfig(line_share=share), 2)


def test_line_share_pays_the_lines_output() -> None:
    """Share 1: each loader earns 5 per workpiece the line delivered during its steps (the
    co-player's deliveries too: the views never deliver); 0.5 mixes the two rewards step by step.
    """
    own, finished = line_share_rewards(0.0)
    line, finished_1 = line_share_rewards(1.0)
    half, _ = line_share_rewards(0.5)
    assert finished == finished_1 > 0  # rewards do not change what the line does
    for i in range(2):
        assert len(own[i]) == len(line[i]) == len(half[i])
        assert sum(line[i]) == 5.0 * finished  # the final, cut-off step included
        assert all(r % 5 == 0 and r >= 0 for r in line[i])
        assert own[i] != line[i]
        assert half[i] == pytest.approx(
            [0.5 * a + 0.5 * b for a, b in zip(own[i], line[i], strict=True)]
        )
    with pytest.raises(ValueError, match="needs the line"):
        RewardCalculator(RewardConfig(line_share=0.5), n_steps=3, n_loaders=1)
    with pytest.raises(ValueError, match="less than or equal to 1"):
        RewardConfig(line_share=1.5)


def team_share_rewards(share: float) -> list[list[float]]:
    """Every loader of the three-loader line a view, by FIFO's decisions: the rewards."""
    return fifo_view_rewards(RewardConfig(team_share=share), 3)[0]


def test_team_share_pays_every_loaders_rewards() -> None:
    """Share 1: each loader's steps earn, between them, every reward of every loader; each
    step what came in during it (its own included); 0.5 mixes the two step by step."""
    own = team_share_rewards(0.0)
    team = team_share_rewards(1.0)
    half = team_share_rewards(0.5)
    total = sum(map(sum, own))
    assert total > 0 and any(r < 0 for rs in own for r in rs)  # blocking waits cost
    for i in range(3):
        assert len(own[i]) == len(team[i]) == len(half[i])
        assert sum(team[i]) == pytest.approx(total)
        assert team[i] != own[i]
        assert half[i] == pytest.approx(
            [0.5 * a + 0.5 * b for a, b in zip(own[i], team[i], strict=True)]
        )
    with pytest.raises(ValueError, match="exclude each other"):
        RewardConfig(line_share=0.5, team_share=0.5)
    from gantry_sb3.config.run import load_run_config

    shared = {"env": {"rewards": {"team_share": 1.0}}}
    assert load_run_config("exp2-restricted", overrides=shared).env.rewards.team_share == 1.0
    for training, cause in (
        ({"mode": "alternating"}, "mode is alternating"),
        ({"sarl": True}, "sarl is on"),
    ):
        with pytest.raises(
            ValueError, match=f"team_share needs threaded per-agent training .*{cause}"
        ):
            load_run_config("exp2-restricted", overrides={**shared, "training": training})


# ---------------------------------------------------------------------------- views and spaces
@pytest.mark.parametrize("name", PRESETS)
def test_check_env_every_preset_and_loader(name: str) -> None:
    cfg = preset(name)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings count as failures too
        for i in range(len(cfg.loaders)):
            check_env(AgentView(SharedLine(cfg, seed=1), i), skip_render_check=True)
            check_env(
                AgentView(SharedLine(cfg, EnvConfig(observation="global"), seed=1), i),
                skip_render_check=True,
            )
        check_env(GlobalView(cfg, seed=1), skip_render_check=True)


def test_local_observation_encoding() -> None:
    shared = SharedLine(preset("exp5-failures-restricted"), seed=0)
    v0, v1 = (
        AgentView(shared, 0),
        AgentView(SharedLine(preset("exp5-failures-restricted"), seed=0), 1),
    )
    n0, n1 = v0.describe(), v1.describe()
    assert len(n0) == v0.observation_space.shape[0] and len(set(n0)) == len(n0)
    assert "Conveyor_In.available" in n0 and "Conveyor_In.available" not in n1
    assert "Station_A.failed" in n0 and "Station_E.empty" not in n0 and "Station_E.empty" in n1
    assert not any(n.startswith("L3") for n in n0 + n1)
    assert v0.action_names == [
        "drive Conveyor_In", "drive Station_A", "drive Station_B", "drive Station_C",
        "drive Station_D", "load", "unload", "wait",
    ]  # fmt: skip
    assert v1.action_names[-4:] == ["drive Conveyor_Out", "load", "unload", "wait"]
    obs, info = v0.reset(seed=0)
    assert obs.dtype == np.float32 and set(np.unique(obs)) <= {0.0, 1.0}
    assert obs[n0.index("pos=Conveyor_In")] == 1 and obs[n0.index("Conveyor_In.available")] == 1
    for key in ("action_mask", "exploration_mask", "penalty"):
        assert key in info
    assert info["penalty"].dtype == np.float32
    assert ((info["penalty"] == 100.0) == ~info["action_mask"]).all()
    assert (v0.penalty_vector() == info["penalty"]).all()
    middle = AgentView(SharedLine(preset("three-loaders-4x2"), seed=0), 1).describe()
    assert any(n.startswith("L1.") for n in middle) and any(n.startswith("L3.") for n in middle)


def test_step_info_and_episode_end() -> None:
    env = EnvConfig(episode_minutes=2)
    view = AgentView(SharedLine(preset("exp2-restricted"), env, seed=5), 0)
    rng = np.random.default_rng(0)
    obs, info = view.reset()
    t_prev, steps = 0.0, 0
    while True:
        obs, r, term, trunc, info = view.step(sample(view.action_masks(), rng))
        steps += 1
        assert not term and obs in view.observation_space
        assert info["duration"] == pytest.approx(info["sim_time"] - t_prev)
        assert info["duration"] > 0
        t_prev = info["sim_time"]
        assert set(info) >= {
            "duration", "sim_time", "action_mask", "exploration_mask", "penalty",
            "reward_type", "throughput_per_hour", "valid",
        }  # fmt: skip
        assert info["action_mask"].dtype == bool and info["action_mask"][view.actions.wait]
        if trunc:
            break
    assert info["sim_time"] == 120.0 and r == 0.0
    assert info["episode_stats"].sim_time == 120.0
    with pytest.raises(RuntimeError, match="reset"):
        view.step(0)
    obs2, _ = view.reset()
    assert obs2 in view.observation_space


def test_reset_seed_reproduces_episode() -> None:
    view = AgentView(SharedLine(preset("exp5-failures-all-stations"), seed=1), 1)

    def episode(seed: int | None) -> list[float]:
        rng = np.random.default_rng(0)
        _, info = view.reset(seed=seed)
        out = []
        while True:
            _, r, _, trunc, info = view.step(sample(info["action_mask"], rng))
            out.append((r, info["sim_time"]))
            if trunc:
                return out

    a = episode(7)
    b = episode(None)  # the next episode of seed 7's sequence: different failures
    assert episode(7) == a and a != b


def test_global_view() -> None:
    cfg = preset("exp2-restricted")
    env = GlobalView(cfg, EnvConfig(episode_minutes=5), seed=0)
    assert env.n_loaders == 2 and env.action_space.n == 11
    names = env.describe()
    assert (
        names[-2:] == ["request=L1", "request=L2"] and len(names) == env.observation_space.shape[0]
    )
    obs, info = env.reset(seed=0)
    assert info["loader"] == 0 and obs[-2:].tolist() == [1.0, 0.0]
    rng = np.random.default_rng(1)
    last_request = [0.0, 0.0]
    while True:
        mask = env.action_masks()
        lo, hi = cfg.areas[env.requesting_loader]
        assert not mask[:lo].any() and not mask[hi + 1 : 8].any()  # outside the work area
        t = info["sim_time"]
        obs, _, _, trunc, info = env.step(sample(mask, rng))
        if trunc:
            assert obs[-2:].tolist() == [0.0, 0.0] and "episode_stats" in info
            break
        j = info["loader"]
        assert obs[-2:].tolist() == [float(j == 0), float(j == 1)]
        assert info["duration"] == pytest.approx(info["sim_time"] - t)
        assert info["loader_duration"] == pytest.approx(info["sim_time"] - last_request[j])
        last_request[j] = info["sim_time"]
        assert info["valid"]  # masked play with rules 1-10: always valid


# ---------------------------------------------------------------------------- co-players
def test_co_players_and_model_co_player() -> None:
    cfg = preset("exp2-restricted")

    class NoMaskModel:  # SB3-like predict without action_masks
        calls = 0

        def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
            NoMaskModel.calls += 1
            return np.array(len(obs) % 3), None

    class MaskModel:
        def __init__(self) -> None:
            self.masks: list[np.ndarray] = []

        def predict(
            self, obs, state=None, episode_start=None, deterministic=False, action_masks=None
        ):
            self.masks.append(action_masks)
            return np.array([int(np.flatnonzero(action_masks)[-1])]), None

    masked = MaskModel()
    for player in (ModelCoPlayer(NoMaskModel(), 1), ModelCoPlayer(masked, 1)):
        view = AgentView(
            SharedLine(cfg, EnvConfig(episode_minutes=1), seed=0, co_players={1: player}), 0
        )
        view.reset()
        while not view.step(view.actions.wait)[3]:
            pass
    assert NoMaskModel.calls > 0 and masked.masks and all(m.dtype == bool for m in masked.masks)
    with pytest.raises(ValueError, match="has a view"):
        view.shared.set_co_player(0, FifoController())
    with pytest.raises(ValueError, match="already has a view"):
        AgentView(view.shared, 0)


def test_maskable_ppo_runs_on_agent_view() -> None:
    from sb3_contrib import MaskablePPO
    from sb3_contrib.common.maskable.utils import get_action_masks
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    view = AgentView(SharedLine(preset("exp2-restricted"), EnvConfig(episode_minutes=2), seed=0), 0)
    env = DummyVecEnv([lambda: Monitor(view)])
    model = MaskablePPO(
        "MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu"
    )
    model.learn(200)
    env.reset()
    masks = get_action_masks(env)
    assert masks.shape == (1, view.action_space.n) and masks.dtype == bool
    # The trained model as co-player of loader 1 on another line.
    other = SharedLine(preset("exp2-restricted"), EnvConfig(episode_minutes=1), seed=0)
    other.set_co_player(0, ModelCoPlayer(model, 0))
    v1 = AgentView(other, 1)
    v1.reset()
    while not v1.step(v1.actions.wait)[3]:
        pass


def test_single_view_touches_no_threading() -> None:
    class Untouchable:
        def __getattr__(self, name: str) -> None:
            raise AssertionError(f"condition used: {name}")

    shared = SharedLine(preset("exp2-restricted"), EnvConfig(episode_minutes=2), seed=0)
    view = AgentView(shared, 0)
    shared.turns._cond = Untouchable()  # type: ignore[assignment]
    rng = np.random.default_rng(0)
    for _ in range(2):
        _, info = view.reset()
        trunc = False
        while not trunc:
            _, _, _, trunc, info = view.step(sample(info["action_mask"], rng))


# ---------------------------------------------------------------------------- threads
THREAD_ENV = EnvConfig(episode_minutes=3)


def threaded_logs(seed: int, episodes: int = 3) -> list[list[tuple]]:
    shared = SharedLine(preset("exp5-failures-restricted"), THREAD_ENV, seed=seed)
    views = [AgentView(shared, i) for i in range(2)]
    logs: list[list[tuple]] = [[], []]

    def agent(i: int) -> None:
        # Like SB3's DummyVecEnv: reset once, then step, resetting after every episode end.
        view, log = views[i], logs[i]
        rng = np.random.default_rng([seed, i])
        obs, info = view.reset()
        done = 0
        while done < episodes:
            a = sample(info["action_mask"], rng)
            nxt, r, _, trunc, info = view.step(a)
            log.append(
                (obs.tobytes(), a, r, nxt.tobytes(), info["duration"], info["sim_time"], trunc)
            )
            obs = nxt
            if trunc:
                done += 1
                if done < episodes:
                    obs, info = view.reset()

    run_threads(shared, [lambda: agent(0), lambda: agent(1)], timeout=60)
    return logs


def test_threaded_views_are_deterministic() -> None:
    a, b = threaded_logs(seed=11), threaded_logs(seed=11)
    assert a == b
    for log in a:
        assert sum(1 for row in log if row[-1]) == 3  # three episodes, each ends truncated
        # Every transition takes time, the last one too: a request landing exactly on the
        # horizon ends the episode (seed 11 has one for agent 0), no step of length 0 follows.
        assert all(row[4] > 0 for row in log)
    # Every transition of agent i starts where its previous one ended (its own requests).
    for log in a:
        for prev, row in itertools.pairwise(log):
            if not prev[-1]:
                assert row[0] == prev[3] and row[5] == pytest.approx(prev[5] + row[4])
    assert threaded_logs(seed=12) != a


def test_abort_stops_the_other_thread() -> None:
    shared = SharedLine(preset("exp2-restricted"), THREAD_ENV, seed=0)
    views = [AgentView(shared, i) for i in range(2)]
    seen: list[BaseException] = []

    def agent(i: int, fail_at: int) -> None:
        view = views[i]
        rng = np.random.default_rng(i)
        _, info = view.reset()
        k = 0
        try:
            while True:
                k += 1
                if k == fail_at:
                    raise ValueError("injected")
                _, _, _, trunc, info = view.step(sample(info["action_mask"], rng))
                if trunc:
                    _, info = view.reset()
        except SharedLineAbortedError as exc:
            seen.append(exc)
            raise

    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="injected"):
        run_threads(shared, [lambda: agent(0, 50), lambda: agent(1, 10**9)], timeout=20)
    assert time.perf_counter() - t0 < 10
    assert len(seen) == 1 and isinstance(seen[0].__cause__, ValueError)


def test_close_wakes_waiting_views() -> None:
    shared = SharedLine(preset("exp2-restricted"), THREAD_ENV, seed=0)
    views = [AgentView(shared, i) for i in range(2)]
    steps = [0, 0]

    def agent(i: int) -> None:
        view = views[i]
        rng = np.random.default_rng(i)
        _, info = view.reset()
        while True:
            _, _, _, trunc, info = view.step(sample(info["action_mask"], rng))
            steps[i] += 1
            if trunc:
                if shared.closed:
                    assert "episode_stats" not in info
                    return
                _, info = view.reset()

    threads = [threading.Thread(target=agent, args=(i,), daemon=True) for i in range(2)]
    for t in threads:
        t.start()
    time.sleep(0.3)
    shared.close()
    for t in threads:
        t.join(5)
    assert not any(t.is_alive() for t in threads) and min(steps) > 0


def test_released_view_hands_its_loader_to_fifo() -> None:
    shared = SharedLine(preset("exp2-restricted"), THREAD_ENV, seed=0)
    views = [AgentView(shared, i) for i in range(2)]
    episodes = [0, 0]

    def agent(i: int, n_episodes: int) -> Callable[[], None]:
        def run() -> None:
            view = views[i]
            rng = np.random.default_rng(i)
            _, info = view.reset()
            for _ in range(25 if i == 0 else 10**9):
                _, _, _, trunc, info = view.step(sample(info["action_mask"], rng))
                if trunc:
                    episodes[i] += 1
                    if episodes[i] == n_episodes:
                        break
                    _, info = view.reset()
            view.close()  # done: loader i goes to FIFO, the other agent goes on

        return run

    run_threads(shared, [agent(0, 10**9), agent(1, 3)], timeout=30)
    assert episodes == [0, 3] and shared.view_loaders == []


def test_release_whose_handover_reaches_the_end_wakes_the_other_view() -> None:
    """Loader 1's view closes at its request at 5 s; FIFO takes over and the line runs to the end
    (6 s) before loader 2's next request (its unload at 4.5 s lasts until 7.5 s). Loader 2's view,
    waiting for its turn, must see the episode end, not wait forever."""
    shared = SharedLine(SCRIPT_LINE, SCRIPT_ENV, seed=0)
    views = [AgentView(shared, 0), AgentView(shared, 1)]
    script = {0: SCRIPT[0][:3], 1: [UNLOAD, LOAD, D, UNLOAD]}
    last: dict[int, dict] = {}

    def agent(i: int) -> None:
        view = views[i]
        view.reset()
        for a in script[i]:
            *_, trunc, info = view.step(view.actions.to_local(a))
            last[i] = {"sim_time": info["sim_time"], "truncated": trunc}
        if i == 0:
            view.close()  # at its request at 5 s

    run_threads(shared, [lambda: agent(0), lambda: agent(1)], timeout=10)
    assert last == {
        0: {"sim_time": 5.0, "truncated": False},
        1: {"sim_time": 6.0, "truncated": True},
    }


def test_run_threads_on_ctrl_c_closes_the_line_and_waits() -> None:
    """Ctrl-C in the caller: the line is closed, every thread ends; with ``on_interrupt`` the
    results so far come back, without it the KeyboardInterrupt is re-raised."""
    import _thread

    def run(on_interrupt: Callable[[], None] | None) -> tuple[list[str | None], list[str]]:
        shared = SharedLine(preset("exp2-restricted"), THREAD_ENV, seed=0)
        views = [AgentView(shared, i) for i in range(2)]
        calls: list[str] = []

        def agent(i: int) -> str:
            view = views[i]
            rng = np.random.default_rng(i)
            _, info = view.reset()
            steps = 0
            while not shared.closed:
                _, _, _, trunc, info = view.step(sample(info["action_mask"], rng))
                steps += 1
                if steps == 200 and i == 0:
                    time.sleep(0.2)  # the caller waits in run_threads by now
                    _thread.interrupt_main()
                if trunc and not shared.closed:
                    _, info = view.reset()
            return threading.current_thread().name

        def interrupted() -> None:
            calls.append("on_interrupt")

        names = ["first", "second"]
        hook = interrupted if on_interrupt is not None else None
        return run_threads(
            shared, [lambda: agent(0), lambda: agent(1)], 30, names=names, on_interrupt=hook
        ), calls

    results, calls = run(on_interrupt=lambda: None)
    assert results == ["first", "second"] and calls == ["on_interrupt"]
    with pytest.raises(KeyboardInterrupt):
        run(on_interrupt=None)
    assert not [t for t in threading.enumerate() if t.name in ("first", "second")]


# ---------------------------------------------------------------------------- PettingZoo
def test_pettingzoo_aec_api() -> None:
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import api_test

    from gantry_sb3.wrappers.pettingzoo_env import GantryAECEnv

    for name in ("exp2-restricted", "three-loaders-4x2"):
        env = GantryAECEnv(preset(name), EnvConfig(episode_minutes=2), seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # different observation sizes per agent are by design
            api_test(env, num_cycles=300)
    env = GantryAECEnv(preset("exp2-restricted"), EnvConfig(episode_minutes=2), seed=0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    total = dict.fromkeys(env.possible_agents, 0.0)
    for agent in env.agent_iter():
        obs, reward, term, trunc, info = env.last()
        total[agent] += reward
        assert not term and "duration" in info
        action = None if trunc else sample(obs["action_mask"].astype(bool), rng)
        env.step(action)
    assert env.agents == []


@pytest.mark.parametrize("hinted", [True, False])
def test_pettingzoo_rule_action_is_the_rules(hinted: bool) -> None:
    """With ``rule``, every request's info holds the rule's local action, one rule for all
    loaders: agents that follow it play the rule's episode (where the mask may bar the
    rule's drive, as without a hint, the advice is the allowed drive on the way)."""
    pytest.importorskip("pettingzoo")
    from gantry_sb3.wrappers.pettingzoo_env import GantryAECEnv

    cfg = preset("three-loaders-4x2")
    env_cfg = EnvConfig(episode_minutes=20, rule_hint=["fifo"] if hinted else [])
    env = GantryAECEnv(cfg, env_cfg, seed=0, rule="fifo")
    env.reset(seed=7)
    advised = 0
    for _agent in env.agent_iter():
        obs, _, _, trunc, info = env.last()
        if trunc:
            assert "rule_action" not in info  # the end is no request
            env.step(None)
            continue
        action = info["rule_action"]
        assert obs["action_mask"][action]
        advised += 1
        env.step(action)
    stats = info["episode_stats"]
    line = make_line(cfg, 0)
    line.reset(int(np.random.default_rng(7).integers(2**63)))
    fifo = run_episode(line, FifoController(), env_cfg.episode_seconds)
    assert advised > 100
    if hinted:  # a hinted rule's action is always allowed: the episode is FIFO's own
        assert stats.finished == fifo.finished > 0 and stats.actions == fifo.actions
    plain = GantryAECEnv(cfg, env_cfg, seed=0)
    plain.reset(seed=7)
    assert "rule_action" not in plain.last()[4]
    with pytest.raises(ValueError, match="unknown rule"):
        GantryAECEnv(cfg, env_cfg, seed=0, rule="lifo")


def test_wrappers_import_without_pettingzoo() -> None:
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['pettingzoo'] = None\n"
        "import gantry_sb3.wrappers\n"
        "try:\n    import gantry_sb3.wrappers.pettingzoo_env\nexcept ImportError as e:\n    print('ok', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("ok") and "pettingzoo" in out.stdout


def masked_throughput(
    view: AgentView, choose: Callable[[np.ndarray, np.ndarray], int], episodes: int = 2
) -> float:
    out = []
    for _ in range(episodes):
        obs, info = view.reset()
        while True:
            obs, _, _, trunc, info = view.step(choose(obs, info["action_mask"]))
            if trunc:
                out.append(info["throughput_per_hour"])
                break
    return float(np.mean(out))


def test_maskable_ppo_beats_random_masked_policy() -> None:
    """MaskablePPO trains on an unchanged AgentView (loader 2: FIFO) and beats random play."""
    import torch
    from sb3_contrib import MaskablePPO
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(1)
    cfg = preset("exp2-restricted")
    view = AgentView(SharedLine(cfg, EnvConfig(episode_minutes=10), seed=0), 0)
    model = MaskablePPO(
        "MlpPolicy",
        DummyVecEnv([lambda: Monitor(view)]),
        n_steps=512,
        batch_size=128,
        n_epochs=5,
        gamma=0.95,
        ent_coef=0.01,
        learning_rate=1e-3,
        seed=0,
        device="cpu",
    )
    model.learn(8_192)
    rng = np.random.default_rng(0)
    test_view = AgentView(SharedLine(cfg, seed=99), 0)

    def trained(obs: np.ndarray, mask: np.ndarray) -> int:
        return int(model.predict(obs, deterministic=True, action_masks=mask)[0])

    learned = masked_throughput(test_view, trained)
    random = masked_throughput(test_view, lambda obs, mask: sample(mask, rng))
    assert learned > max(3 * random, 50.0), (learned, random)


def test_rule_13_bars_driving_into_a_neighbour_blocked_by_us() -> None:
    cfg = LineConfig(
        loaders=[
            LoaderConfig(area=("Conveyor_In", "Station_F"), start="Station_A"),
            LoaderConfig(area=("Station_A", "Conveyor_Out"), start="Station_C"),
        ]
    )
    line = Line(cfg, 0)
    assert line.next_request() == 0
    line.apply(0, line.actions.wait)
    assert line.next_request() == 1
    line.apply(1, A)  # loader 2 heads for Station_A, where loader 1 stands
    while not line.loader_blocked(1):
        i = line.next_request()
        line.apply(i, line.actions.wait)
    assert line.blocked_by(1) == 0 and line.loader_pos(1) == B
    with_13 = ActionRules(line, 0, RestrictionConfig(enabled=(10, 11, 13)))
    without = ActionRules(line, 0, RestrictionConfig(enabled=(10, 11)))
    with_13.update()
    without.update()
    drive = with_13.actions.to_local
    assert without.mask[drive(B)] and not with_13.mask[drive(B)]
    assert with_13.mask[drive(CI)]
    assert Restriction.DRIVE_INTO_BLOCKED_NEIGHBOUR in with_13.violations(drive(B))
    assert not with_13.violations(drive(CI))
