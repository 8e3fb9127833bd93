"""The expected ceiling (gantry_sb3.sim.ceiling): its arithmetic, that the simulator scraps
parts at the rate it assumes, and that no controller's mean exceeds it."""

from __future__ import annotations

import json
import math
import statistics

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_bound import SINGLE  # the bound's hand-computed line: start-up 22 s, a part every 4 s
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.files import load_line_config
from gantry_sb3.sim import FifoController, HeuristicController, Line, LineConfig
from gantry_sb3.sim.bound import throughput_bound
from gantry_sb3.sim.ceiling import expected_arrivals, expected_ceiling, processing_survival
from gantry_sb3.sim.generator import generate_line


def test_fixed_arrivals_without_failures_count_the_arrivals_in_time() -> None:
    c = expected_ceiling(SINGLE, 600.0)
    # Arrivals at 0, 4, ..., 576 can be through by 600 (start-up 22 s): 145 of them.
    assert c.expected_arrivals == 145.0 and c.survival == 1.0
    assert c.expected_finished == 145.0 and c.per_hour == pytest.approx(145 * 6.0)
    assert c.sure_bound_per_hour == throughput_bound(SINGLE, 600.0).per_hour
    assert c.limit_per_hour == min(c.per_hour, c.sure_bound_per_hour)


def test_failures_scrap_each_processing_with_its_own_chance() -> None:
    failures = {"enabled": True, "mtbf": 100.0, "mttr": 5.0}
    cfg = LineConfig.model_validate(
        {**SINGLE.model_dump(), "failures": failures, "processing_spread": 2.0}
    )
    c = expected_ceiling(cfg, 600.0)
    s = processing_survival(5.0, 2.0, 100.0)
    assert c.survival == pytest.approx(s * s)  # two steps of 5 +- 2 s
    assert c.expected_finished == pytest.approx(c.expected_arrivals * s * s)


def test_processing_survival_is_the_mean_over_the_uniform_time() -> None:
    edges = np.linspace(30.0 - 12.0, 30.0 + 12.0, 200_001)
    grid = (edges[:-1] + edges[1:]) / 2  # midpoints: the integral's mean to ~1e-10
    assert processing_survival(30.0, 12.0, 80.0) == pytest.approx(
        np.exp(-grid / 80.0).mean(), rel=1e-8
    )
    assert processing_survival(30.0, 0.0, 80.0) == pytest.approx(math.exp(-30.0 / 80.0))
    assert processing_survival(30.0, 1e-9, 80.0) == pytest.approx(math.exp(-30.0 / 80.0))
    assert processing_survival(30.0, 5.0, math.inf) == 1.0


def test_expected_arrivals_bound_the_mean_of_uniform_intervals() -> None:
    rng = np.random.default_rng(0)
    t, lo, hi = 1000.0, 10.0, 50.0
    gaps = rng.uniform(lo, hi, size=(20_000, 200)).cumsum(axis=1)
    counts = 1 + (gaps <= t).sum(axis=1)  # the first at 0
    bound = expected_arrivals(t, (lo, hi))
    assert counts.mean() <= bound
    assert bound - counts.mean() < 1.0  # and not loose: within one arrival
    assert expected_arrivals(-1.0, (lo, hi)) == 0.0
    assert expected_arrivals(10.0, 4.0) == 3.0  # 0, 4, 8


def test_products_weigh_the_survival_by_their_share_or_cycle() -> None:
    base = load_line_config("products-3x2").model_dump()
    base["failures"] = {"enabled": True, "mtbf": 400.0, "mttr": 10.0}
    mixed = LineConfig.model_validate({**base, "product_sequence": None})
    c = expected_ceiling(mixed)
    per_product = [
        math.prod(processing_survival(t, mixed.processing_spread, 400.0) for t in times if t > 0)
        for times in mixed.product_processing_times
    ]
    shares = mixed.product_shares or []
    assert c.survival == pytest.approx(
        sum(w * s for w, s in zip(shares, per_product, strict=True)) / sum(shares)
    )
    assert min(per_product) <= c.survival <= max(per_product)
    unshared = [{**p, "share": None} for p in base["products"]]
    cycled = LineConfig.model_validate(
        {**base, "products": unshared, "product_sequence": ["P1", "P1", "P1", "P2"]}
    )
    cc = expected_ceiling(cycled)
    # One extra cycle of slack over the cycle's own mix (3 of the first, 1 of the second)
    mix = (3 * per_product[0] + per_product[1]) / 4
    assert cc.expected_finished == pytest.approx(
        min(cc.expected_arrivals, (cc.expected_arrivals + 4) * mix)
    )


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_failures_only_lower_the_ceiling(seed: int) -> None:
    cfg = generate_line(seed, failures=True)
    data = cfg.model_dump()
    sturdier = LineConfig.model_validate(
        {**data, "failures": {**data["failures"], "mtbf": 2 * cfg.failures.mtbf}}
    )
    none = LineConfig.model_validate({**data, "failures": {**data["failures"], "enabled": False}})
    c, c2, c0 = (expected_ceiling(x) for x in (cfg, sturdier, none))
    assert 0.0 < c.survival < c2.survival < c0.survival == 1.0
    assert c.per_hour <= c2.per_hour <= c0.per_hour
    assert c0.expected_finished == c0.expected_arrivals


@pytest.mark.parametrize("seed", [1, 4])
def test_the_simulator_scraps_parts_at_the_assumed_rate_and_no_rule_beats_the_mean(
    seed: int,
) -> None:
    cfg = generate_line(seed, loaders=2, stochastic=True, failures=True)
    c = expected_ceiling(cfg, 7200.0)
    for controller in (FifoController, HeuristicController):
        line = Line(cfg, seed=seed)
        finished, destroyed = [], 0
        for ep in range(20):
            line.reset(1000 * seed + ep)
            stats = line.run(controller(), until=7200.0)
            finished.append(stats.finished)
            destroyed += stats.destroyed
        done = sum(finished) + destroyed  # parts that left the line, finished or scrapped
        share = sum(finished) / done
        assert abs(share - c.survival) < 4 * math.sqrt(c.survival * (1 - c.survival) / done)
        se = statistics.stdev(finished) / math.sqrt(len(finished))
        assert statistics.mean(finished) <= c.expected_finished + 3 * se


def test_episode_length_must_be_positive() -> None:
    with pytest.raises(ValueError, match="episode_seconds"):
        expected_ceiling(SINGLE, 0.0)


def test_a_given_bound_is_used_only_for_its_own_episode_length() -> None:
    b = throughput_bound(SINGLE, 600.0)
    assert expected_ceiling(SINGLE, 600.0, bound=b) == expected_ceiling(SINGLE, 600.0)
    with pytest.raises(ValueError, match=r"bound is for episodes of 600\.0 s"):
        expected_ceiling(SINGLE, 700.0, bound=b)


def test_bound_command_prints_and_exports_the_ceiling() -> None:
    runner = CliRunner()
    cfg = load_line_config("exp5-failures-restricted")
    c = expected_ceiling(cfg, 7200.0)
    res = runner.invoke(app, ["bound", "-p", "exp5-failures-restricted"])
    assert res.exit_code == 0, res.output
    assert f"expected ceiling: {c.limit_per_hour:.1f} parts/h" in res.stdout
    js = json.loads(
        runner.invoke(app, ["bound", "-p", "exp5-failures-restricted", "--json"]).stdout
    )
    assert js["expected_ceiling"]["survival"] == pytest.approx(c.survival)
    assert js["expected_ceiling"]["limit_per_hour"] == pytest.approx(c.limit_per_hour)


def test_simulate_reports_the_ceiling() -> None:
    runner = CliRunner()
    c = expected_ceiling(load_line_config("exp5-failures-restricted"), 1800.0)
    args = ["simulate", "-p", "exp5-failures-restricted", "--episodes", "1", "--hours", "0.5"]
    js = json.loads(runner.invoke(app, [*args, "--json"]).stdout)
    assert js["expected_ceiling_per_hour"] == pytest.approx(c.limit_per_hour)
    text = runner.invoke(app, args).stdout
    assert f"expected ceiling {c.limit_per_hour:.1f}/h" in text
