"""The end of an episode on a line shared by threaded views does not depend on thread timing.

At the end every view's final transition is built from the line's one final state. The hinted
observation asks the line's shared rule advisors (which keep reservations), and the team share
sums the views' final rewards, so the order in which the views build their final transitions
matters. Built in whichever order the woken threads ran, the same seed could give different
final transitions from run to run (and so different learning). These tests let one view's
thread lag after the end and check that nothing changes.
"""

from __future__ import annotations

import itertools
import time
from typing import Any

import numpy as np
import pytest

from gantry_sb3.config.env import EnvConfig, RewardConfig
from gantry_sb3.config.files import load_preset
from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.generator import generate_line
from gantry_sb3.wrappers import AgentView, SharedLine, run_threads
from gantry_sb3.wrappers.advice import RuleAdvisor

LAG_SECONDS = 0.05


def final_transitions(
    preset: str,
    env: EnvConfig,
    lagging: int | None,
    episodes: int = 3,
    cut_after: int | None = None,
) -> tuple[list[list[Any]], list[tuple[float, str, int]]]:
    """Per view, each episode's final (observation, reward), and every (time, rule, loader) the
    line's hint advisors were asked for, in order; the thread of view ``lagging`` sleeps right
    after its line reports the end, before its step returns. With ``cut_after``, view 0 resets
    after that many steps of each episode, which ends the episode for the others."""
    line = LineConfig(**load_preset(preset)["line"])
    shared = SharedLine(line, env, seed=3)
    views = [AgentView(shared, i) for i in range(len(line.loaders))]
    asked: list[tuple[float, str, int]] = []
    for name in env.rule_hint:
        advisor = RuleAdvisor.shared(shared.line, name)

        def spy(at: Any, loader: int, decide: Any = advisor.decide, name: str = name) -> int:
            asked.append((at.time, name, loader))
            return decide(at, loader)  # type: ignore[no-any-return]

        advisor.decide = spy  # type: ignore[method-assign]
    step_turn = shared.step_turn

    def lagged(loader: int, action: int) -> bool:
        going_on = step_turn(loader, action)
        if not going_on and loader == lagging:
            time.sleep(LAG_SECONDS)
        return going_on

    shared.step_turn = lagged  # type: ignore[method-assign]

    def play(view: AgentView) -> list[Any]:
        rng = np.random.default_rng(view.loader)
        out = []
        for _ in range(episodes):
            view.reset()
            for k in itertools.count():
                if view.loader == 0 and k == cut_after:
                    break  # its next reset cuts the episode short
                choices = np.flatnonzero(view.action_masks())
                obs, reward, _, truncated, _ = view.step(int(rng.choice(choices)))
                if truncated:
                    out.append((obs.tolist(), reward))
                    break
        view.close()
        return out

    return run_threads(shared, [lambda v=v: play(v) for v in views]), asked


@pytest.mark.parametrize(
    ("preset", "env"),
    [
        # Asked for one loader, the rules' reservations (FIFO's jobs) can change another's advice
        ("three-loaders-4x2", EnvConfig(episode_minutes=7, rule_hint=["fifo", "heuristic"])),
        # Both loaders' actions end with the episode: each one's team reward counts the other's
        ("exp2-restricted", EnvConfig(episode_minutes=2, rewards=RewardConfig(team_share=1.0))),
    ],
    ids=["rule-hints", "team-share"],
)
def test_final_transitions_do_not_depend_on_which_thread_runs_first(
    preset: str, env: EnvConfig
) -> None:
    reference = final_transitions(preset, env, lagging=None)
    for lagging in range(len(reference[0])):
        assert final_transitions(preset, env, lagging) == reference, f"view {lagging} lagging"


def test_an_episode_cut_short_by_a_reset_ends_alike_whichever_thread_runs_first() -> None:
    env = EnvConfig(episode_minutes=7, rule_hint=["fifo", "heuristic"])
    reference = final_transitions("three-loaders-4x2", env, None, cut_after=40)
    assert reference[0][0] == [] and len(reference[0][1]) == 3  # view 0 cut each episode
    for lagging in (1, 2):
        got = final_transitions("three-loaders-4x2", env, lagging, cut_after=40)
        assert got == reference, f"view {lagging} lagging"


def first_episodes(first: int) -> list[list[tuple[float, float]]]:
    """Per view, (reward, time) of each step of two episodes on a stochastic line; the views
    pass different reset seeds and view ``first``'s thread reaches the barrier well before the
    other's."""
    line = generate_line(5, loaders=2, stochastic=True, failures=True)
    shared = SharedLine(line, EnvConfig(episode_minutes=5), seed=1)
    views = [AgentView(shared, i) for i in range(len(line.loaders))]

    def play(view: AgentView) -> list[tuple[float, float]]:
        if view.loader != first:
            time.sleep(LAG_SECONDS)
        rng = np.random.default_rng(view.loader)
        out = []
        for episode in range(2):
            view.reset(seed=100 + view.loader if episode == 0 else None)
            while True:
                choices = np.flatnonzero(view.action_masks())
                _, reward, _, truncated, info = view.step(int(rng.choice(choices)))
                out.append((reward, info["sim_time"]))
                if truncated:
                    break
        view.close()
        return out

    return run_threads(shared, [lambda v=v: play(v) for v in views])


def test_reset_seeds_apply_in_loader_order_whichever_thread_comes_last() -> None:
    assert first_episodes(first=0) == first_episodes(first=1)
