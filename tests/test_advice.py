"""The rules' advice as observation features (``env.rule_hint``).

A controller that follows the hinted action of a rule must run the line exactly as the rule
does: the advice blocks hold the rule's own decisions, coordinated across loaders by one
advisor per line, in both the per-agent and the single-agent views.
"""

from __future__ import annotations

import numpy as np
import pytest

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.files import load_line_config
from gantry_sb3.sim import FifoController, HeuristicController, Line
from gantry_sb3.sim.generator import generate_line
from gantry_sb3.wrappers.advice import RuleAdvisor
from gantry_sb3.wrappers.decision import GlobalDecision, LoaderDecision

HOURS = 1.0
RULES = {"fifo": FifoController, "heuristic": HeuristicController}


class FollowLocalHint:
    """Each loader takes the action its LoaderDecision's ``rule`` block advises."""

    def __init__(self, env: EnvConfig, rule: str) -> None:
        self.env, self.k = env, env.rule_hint.index(rule)
        self.decisions: list[LoaderDecision] = []

    def reset(self, line: Line) -> None:
        self.decisions = [LoaderDecision(line, i, self.env) for i in range(line.n_loaders)]

    def decide(self, line: Line, loader: int) -> int:
        d = self.decisions[loader]
        obs = d.observe()
        n, base = d.actions.n, d.observation.base.size
        block = obs[base + self.k * n : base + (self.k + 1) * n]
        assert block.sum() == 1.0, "the rule gave no advice"
        local = int(np.argmax(block))
        assert d.action_mask()[local], "the advice is outside the mask"
        return d.actions.to_global[local]


class FollowGlobalHint:
    def __init__(self, env: EnvConfig, rule: str) -> None:
        self.env, self.k = env, env.rule_hint.index(rule)
        self.decision: GlobalDecision | None = None

    def reset(self, line: Line) -> None:
        self.decision = GlobalDecision(line, self.env)

    def decide(self, line: Line, loader: int) -> int:
        d = self.decision
        assert d is not None
        obs = d.observe(loader)
        n = d.n_actions
        block = obs[d.size - (len(self.env.rule_hint) - self.k) * n :][:n]
        assert block.sum() == 1.0
        return int(np.argmax(block))


def _deliveries(config, controller, seed: int) -> list[float]:
    line = Line(config, seed=seed)
    line.reset(seed)
    return line.run(controller, HOURS * 3600.0).deliveries


LINES = [
    ("exp2-restricted", lambda: load_line_config("exp2-restricted")),
    ("three-loaders-4x2", lambda: load_line_config("three-loaders-4x2")),
    ("products-three-loaders", lambda: load_line_config("products-three-loaders")),
    ("generated-3-loaders", lambda: generate_line(5, loaders=3, stochastic=True, failures=True)),
    ("generated-overlap", lambda: generate_line(11, loaders=2, overlap=True, stochastic=False)),
]


@pytest.mark.parametrize("rule", ["fifo", "heuristic"])
@pytest.mark.parametrize(("name", "make"), LINES, ids=[n for n, _ in LINES])
def test_following_the_advice_runs_the_line_as_the_rule(rule: str, name: str, make) -> None:
    config = make()
    env = EnvConfig(rule_hint=("heuristic", "fifo"))
    expected = _deliveries(config, RULES[rule](), seed=3)
    assert len(expected) > 10, f"{rule} delivered too little on {name} to compare"
    assert _deliveries(config, FollowLocalHint(env, rule), seed=3) == expected
    assert _deliveries(config, FollowGlobalHint(env, rule), seed=3) == expected


def test_the_hint_extends_the_observation_and_names_its_features() -> None:
    line = Line(load_line_config("exp2-restricted"), seed=0)
    plain = LoaderDecision(line, 0, EnvConfig())
    hinted = LoaderDecision(line, 0, EnvConfig(rule_hint=("fifo",)))
    n = plain.actions.n
    assert hinted.observation.size == plain.observation.size + n
    assert hinted.observation.space.shape == (plain.observation.size + n,)
    names = hinted.observation.describe()
    assert names[: plain.observation.size] == plain.observation.describe()
    assert names[-1] == "fifo advises wait"
    g_plain, g_hint = (
        GlobalDecision(line, EnvConfig()),
        GlobalDecision(line, EnvConfig(rule_hint=("fifo",))),
    )
    assert g_hint.size == g_plain.size + g_plain.n_actions == len(g_hint.describe())


def test_one_advisor_per_line_and_rule() -> None:
    a, b = (
        Line(load_line_config("exp2-restricted"), seed=0),
        Line(load_line_config("exp2-restricted"), seed=0),
    )
    assert RuleAdvisor.shared(a, "fifo") is RuleAdvisor.shared(a, "fifo")
    assert RuleAdvisor.shared(a, "fifo") is not RuleAdvisor.shared(b, "fifo")
    assert RuleAdvisor.shared(a, "fifo") is not RuleAdvisor.shared(a, "heuristic")


def test_a_rule_named_twice_is_refused() -> None:
    with pytest.raises(ValueError, match="twice"):
        EnvConfig(rule_hint=("fifo", "fifo"))


def test_update_allows_the_advice_as_observe_does() -> None:
    # The mask an env reports after update() must be the one the hinted observation was built on
    # bench_lines' g3-det-overlap, where FIFO inside the plain mask falls from 79 to 4 parts/h
    config = generate_line(9104, loaders=3, overlap=True, stochastic=False, failures=False)
    line = Line(config, seed=0)
    line.reset(0)
    env = EnvConfig(rule_hint=("fifo",))
    decisions = [LoaderDecision(line, i, env) for i in range(line.n_loaders)]

    class Check:
        widened = 0

        def reset(self, line: Line) -> None:
            pass

        def decide(self, line: Line, loader: int) -> int:
            d = decisions[loader]
            obs = d.observe()
            seen = d.action_mask()
            d.update()
            assert (d.action_mask() == seen).all()
            d.rules.update()  # the restrictions alone
            Check.widened += int((seen & ~d.rules.mask).any())
            d.update()
            advice = obs[d.observation.base.size :]  # follow FIFO
            return d.actions.to_global[int(np.argmax(advice))]

    line.run(Check(), 1800.0)
    assert Check.widened > 0, "the advice never needed the mask widened on this line"
