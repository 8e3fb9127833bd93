"""Product types (issue 16): routes, per-step processing times, a seeded mix or a cyclic release,
dedicated machines; what the simulator, the rules, the masks, the observations, the controllers,
the bound and the reports make of them.

Property tests run random product lines (routes that skip steps, mixes and cycles, dedicated
machines) under FIFO, the heuristic, masked random agents and arbitrary actions, and check after
every event: workpieces conserved per product, routes respected, no machine ever holding a
product it does not accept, time monotone, the episode ending, the bound holding.
"""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.files import ConfigError, load_line_config, preset_names
from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning.evaluation import MaskedRandom
from gantry_sb3.sim import (
    FifoController,
    HeuristicController,
    Line,
    LineConfig,
    LoaderConfig,
    RandomController,
    RewardType,
    make_line,
    run_episode,
)
from gantry_sb3.sim.bound import throughput_bound
from gantry_sb3.sim.generator import generate_line, line_file_mapping
from gantry_sb3.sim.line import EMPTY
from gantry_sb3.sim.planner import RolloutPlanner, line_value
from gantry_sb3.wrappers import EnvConfig
from gantry_sb3.wrappers.decision import LoaderDecision
from gantry_sb3.wrappers.observation import global_observation, local_observation

NEW_PRESETS = ("products-3x2", "products-three-loaders")
CI, A, B, C, D, E, F, OUT = range(8)  # stations of the 3x2 line

PROPERTY_SETTINGS = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


def one_loader_line(**kw: object) -> LineConfig:
    """The 3x2 line with one loader reaching everything (scripted tests)."""
    return LineConfig(loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))], **kw)


# ============================================================================ strategies
@st.composite
def product_lines(draw: st.DrawFn) -> LineConfig:
    """A random valid line with 1-3 products: routes skipping steps, mix or cycle, dedication."""
    steps = draw(st.integers(1, 4))
    machines = draw(st.lists(st.integers(1, 3), min_size=steps, max_size=steps))
    n = sum(machines) + 2
    n_loaders = draw(st.integers(1, 3))
    assume(n >= n_loaders + 1)
    # Ordered areas, each sharing at least one station with the previous one.
    areas: list[tuple[int, int]] = []
    for i in range(n_loaders):
        lo = 0 if i == 0 else draw(st.integers(max(areas[-1][0] + 1, i), areas[-1][1]))
        hi = (
            n - 1
            if i == n_loaders - 1
            else draw(st.integers(max(lo + 1, i + 1), n - n_loaders + i))
        )
        areas.append((lo, hi))
    assume(
        all(
            areas[i][1] >= areas[i - 1][1] and areas[i][0] <= areas[i - 1][1]
            for i in range(1, n_loaders)
        )
    )
    base = LineConfig(
        steps=steps,
        machines_per_step=machines,
        loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))],
    )
    names = base.station_names
    n_products = draw(st.integers(1, 3))
    products = []
    for j in range(n_products):
        route = sorted(draw(st.sets(st.integers(1, steps), min_size=1, max_size=steps)))
        entry: dict = {"name": f"P{j}", "route": route}
        if draw(st.booleans()):
            entry["processing_times"] = [
                draw(st.sampled_from([3.0, 6.0, 10.0, 14.0])) for _ in route
            ]
        products.append(entry)
    kw: dict = {
        "steps": steps,
        "machines_per_step": machines,
        "loaders": [LoaderConfig(area=(names[lo], names[hi])) for lo, hi in areas],
        "products": products,
        "arrival_interval": draw(st.sampled_from([4.0, 10.0, (3.0, 12.0)])),
        "processing_spread": draw(st.sampled_from([0.0, 0.0, 1.0])),
        "conveyor_in_capacity": draw(st.sampled_from([1, 4])),
        "drive_overhead": draw(st.sampled_from([0.0, 0.4])),
    }
    if draw(st.booleans()):
        kw["failures"] = {"enabled": True, "mtbf": 40.0, "mttr": 10.0}
    if n_products > 1 and draw(st.booleans()):
        cycle = [f"P{j}" for j in range(n_products)]
        cycle += draw(st.lists(st.sampled_from(cycle), max_size=3))
        kw["product_sequence"] = draw(st.permutations(cycle))
    elif n_products > 1 and draw(st.booleans()):
        raw = [draw(st.integers(1, 5)) for _ in range(n_products)]
        shares = [r / sum(raw) for r in raw]
        for p, share in zip(products, shares, strict=True):
            p["share"] = share
    accepts: dict[str, list[str]] = {}
    for s in range(1, n - 1):
        if draw(st.integers(0, 2)) == 0:
            accepts[names[s]] = draw(
                st.lists(st.sampled_from([p["name"] for p in products]), unique=True)
            )
    if accepts:
        kw["accepts"] = accepts
    try:
        return LineConfig(**kw)
    except ValidationError:
        assume(False)
        raise


# ============================================================================ the checked run
def product_counts(line: Line) -> Counter:
    """(place, product) -> workpieces, from the line's read API."""
    counts: Counter = Counter()
    for p in line._ci_products:
        counts["queued", p] += 1
    for s in range(1, line.n_stations - 1):
        if line.machine[s] != EMPTY:
            counts["machine", line.product(s)] += 1
    for i in range(line.n_loaders):
        if line.gripper(i) >= 0:
            counts["gripper", line.gripper_product(i)] += 1
    return counts


def check_products(line: Line, last_time: float) -> float:
    """Invariants after every event and decision; returns the time."""
    assert line.time >= last_time
    layout = line.layout
    s = line.stats()
    counts = product_counts(line)
    for p in range(layout.n_products):
        here = counts["queued", p] + counts["machine", p] + counts["gripper", p]
        assert (
            s.arrived_by_product[p] == here + s.finished_by_product[p] + s.destroyed_by_product[p]
        )
    assert sum(s.arrived_by_product) == s.arrived and sum(s.finished_by_product) == s.finished
    assert len(line._ci_products) == line.ci_count
    for st_ in range(1, line.n_stations - 1):
        if line.machine[st_] != EMPTY:
            p = line.product(st_)
            assert layout.accepts[p][st_], f"{line.station_names[st_]} holds product {p}"
            assert line.station_step[st_] in layout.routes[p]
        else:
            assert line.product(st_) == -1
    for i in range(line.n_loaders):
        g, p = line.gripper(i), line.gripper_product(i)
        assert (g < 0) == (p < 0)
        if g >= 0:
            assert g == line.n_steps or g in layout.routes[p]
    return line.time


def run_products(config: LineConfig, seed: int, policy, until: float) -> Line:
    """One episode with the invariants checked after every event, and each delivered
    workpiece's visited steps compared with its product's route."""
    line = Line(config, seed)
    state = {"t": 0.0}
    process = line._process

    def checked(ev):  # type: ignore[no-untyped-def]
        process(ev)
        state["t"] = check_products(line, state["t"])

    line._process = checked  # type: ignore[method-assign]
    visits: dict[int, list[int]] = {}
    held: dict[int, tuple[int, int]] = {}  # loader -> (workpiece, product) at its decision
    bound = int(until * line.n_loaders * 20) + 100
    decisions = 0
    while True:
        i = line.next_request(until)
        state["t"] = check_products(line, state["t"])
        if i < 0:
            break
        c = line.completion[i]
        if i in held:
            wp, p = held.pop(i)
            if c.reward_type == RewardType.UNLOAD:
                visits.setdefault(wp, []).append(c.step)
            elif c.reward_type == RewardType.DELIVER:
                assert visits.pop(wp, []) == line.layout.routes[p], (wp, p)
        a = policy(line, i)
        ld = line._loaders[i]
        held[i] = (ld.grip_wp, ld.product)
        line.apply(i, a)
        decisions += 1
        assert decisions <= bound, "no end in sight"
    assert line.time == until
    return line


def policies(kind: str, seed: int):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    if kind == "any":
        return lambda line, i: int(rng.integers(line.actions.n))
    controller = {
        "fifo": FifoController(),
        "heuristic": HeuristicController(),
        "random": RandomController(seed),
        "masked": MaskedRandom(EnvConfig(), seed),
    }[kind]
    seen: list[Line] = []

    def decide(line: Line, i: int) -> int:
        if not seen or seen[0] is not line:
            controller.reset(line)
            seen[:] = [line]
        return controller.decide(line, i)

    return decide


# ============================================================================ properties
@PROPERTY_SETTINGS
@given(
    product_lines(),
    st.integers(0, 2**32 - 1),
    st.sampled_from(["fifo", "heuristic", "random", "masked", "any"]),
    st.sampled_from([300.0, 900.0]),
)
def test_products_conserved_routes_respected_machines_dedicated(config, seed, kind, until) -> None:
    line = run_products(config, seed, policies(kind, seed), until)
    b = throughput_bound(config, until)
    assert line.finished <= b.max_finished, b.as_dict()


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([2, 3, 4]), st.booleans())
def test_generated_product_lines_run_checked_and_keep_the_bound(seed, n, kinematic) -> None:
    config = generate_line(seed, products=n, kinematics=kinematic)
    assert len(config.products) == n
    for kind in ("fifo", "heuristic", "masked"):
        line = run_products(config, seed, policies(kind, seed), 900.0)
        assert line.finished <= throughput_bound(config, 900.0).max_finished


@PROPERTY_SETTINGS
@given(product_lines(), st.integers(0, 2**32 - 1))
def test_masked_actions_are_valid_and_follow_the_route(config, seed) -> None:
    """With rules 1-10 on, every action the masks allow is one the simulator carries out; an
    unload the masks allow goes into a machine of the product's next step that takes it."""
    line = Line(config, seed)
    decisions = [LoaderDecision(line, i, EnvConfig()) for i in range(line.n_loaders)]
    rng = np.random.default_rng(seed)
    for _ in range(400):
        i = line.next_request(1800.0)
        if i < 0:
            break
        d = decisions[i]
        d.update()
        allowed = np.flatnonzero(d.rules.mask)
        for local in allowed:
            a = d.actions.to_global[local]
            assert line.is_valid(i, a) or a == line.actions.wait, (i, d.actions.names[local])
            assert not d.rules.violations(int(local))
        if d.rules.mask[d.actions.unload] and line.loader_pos(i) < line.n_stations - 1:
            pos, p = line.loader_pos(i), line.gripper_product(i)
            assert line.station_step[pos] == line.gripper(i) and line.layout.accepts[p][pos]
        line.apply(i, d.actions.to_global[int(allowed[rng.integers(len(allowed))])])


@settings(max_examples=30, deadline=None)
@given(product_lines(), st.integers(0, 2**32 - 1))
def test_observation_encodes_the_product_of_every_workpiece(config, seed) -> None:
    line = Line(config, seed)
    run_episode(line, FifoController(), 400.0)
    names = line.layout.product_names
    for obs in [
        global_observation(line),
        *(local_observation(line, i) for i in range(line.n_loaders)),
    ]:
        vec = dict(zip(obs.describe(), obs.build(), strict=True))
        if len(names) < 2:
            assert not any(".product=" in k for k in vec)
            continue
        for i in range(line.n_loaders):
            key = f"L{i + 1}.grip.product="
            got = [k for k, v in vec.items() if k.startswith(key) and v == 1.0]
            if any(k.startswith(key) for k in vec):
                p = line.gripper_product(i)
                assert got == ([key + names[p]] if p >= 0 else [])
        for s in range(line.n_stations - 1):
            key = f"{line.station_names[s]}.product="
            if any(k.startswith(key) for k in vec):
                got = [k for k, v in vec.items() if k.startswith(key) and v == 1.0]
                p = line.product(s)
                assert got == ([key + names[p]] if p >= 0 else [])


# ============================================================================ equivalences
@pytest.mark.parametrize("name", [p for p in preset_names() if p not in NEW_PRESETS])
def test_one_explicit_product_visiting_every_step_is_the_line_without_products(name: str) -> None:
    """The product code path on a preset with one product that visits every step gives exactly
    the episodes of the line without products (for every controller)."""
    plain = load_line_config(name)
    explicit = LineConfig.model_validate({**plain.model_dump(), "products": [{"name": "only"}]})
    assert make_line(explicit).layout.has_products
    for make in (FifoController, HeuristicController, lambda: RandomController(5)):
        a = run_episode(make_line(plain, 7), make(), 2400.0)
        b = run_episode(make_line(explicit, 7), make(), 2400.0)
        assert b == a  # the totals and everything else (the breakdowns are not compared)
        assert b.finished_by_product == a.finished_by_product == [b.finished]
        assert b.arrived_by_product == a.arrived_by_product == [b.arrived]
        assert b.destroyed_by_product == a.destroyed_by_product == [b.destroyed]


# ============================================================================ scripted episodes
def _request(line: Line, loader: int = 0):  # type: ignore[no-untyped-def]
    i = line.next_request()
    assert i == loader
    return line.completion[i]


def _do(line: Line, action: int):  # type: ignore[no-untyped-def]
    line.apply(0, action)
    return _request(line)


def test_route_skips_a_step_and_processing_times_are_the_products() -> None:
    cfg = one_loader_line(
        products=[{"name": "Q", "route": [1, 3], "processing_times": [4.0, 7.0]}],
        arrival_interval=100.0,
    )
    line = Line(cfg, 0)
    acts = line.actions
    _request(line)
    assert line.product(CI) == 0 and line.product(A) == -1
    assert _do(line, acts.load).reward_type == RewardType.LOAD
    assert line.gripper(0) == 0 and line.gripper_product(0) == 0  # next: step 1
    _do(line, A)
    t = line.time
    assert _do(line, acts.unload).step == 0
    assert line.expected_finish[A] == pytest.approx(t + cfg.unload_time + 4.0)
    while line.machine[A] != 2:  # FINISHED
        _do(line, acts.wait)
    _do(line, acts.load)
    assert line.gripper(0) == 2  # step 2 skipped: next is step 3
    _do(line, C)
    bad = _do(line, acts.unload)  # a step-2 machine: not on the route
    assert not bad.valid and bad.reward_type == RewardType.INVALID and line.gripper(0) == 2
    _do(line, E)
    t = line.time
    assert _do(line, acts.unload).step == 2
    assert line.expected_finish[E] == pytest.approx(t + cfg.unload_time + 7.0)
    while line.machine[E] != 2:
        _do(line, acts.wait)
    _do(line, acts.load)
    assert line.gripper(0) == line.n_steps
    _do(line, OUT)
    assert _do(line, acts.unload).reward_type == RewardType.DELIVER
    s = line.stats()
    assert s.finished_by_product == [1] and s.finished == 1


def test_a_dedicated_machine_refuses_other_products_in_simulator_masks_and_fifo() -> None:
    cfg = one_loader_line(
        products=[{"name": "X"}, {"name": "Y"}],
        product_sequence=["Y", "X"],
        accepts={"Station_A": ["X"]},
        arrival_interval=100.0,
    )
    line = Line(cfg, 0)
    acts = line.actions
    rules = LoaderDecision(line, 0, EnvConfig()).rules
    _request(line)
    assert line.product(CI) == 1  # the cycle starts with Y
    _do(line, acts.load)
    _do(line, A)
    rules.update()
    assert not rules.mask[rules.actions.unload]
    assert rules.violations(rules.actions.unload) == [9]  # the wrong machine for Y
    assert not line.is_valid(0, acts.unload)
    fifo = FifoController()
    fifo.reset(line)
    assert fifo.decide(line, 0) == B  # Y's only machine of step 1
    _do(line, B)
    rules.update()
    assert rules.mask[rules.actions.unload] and line.is_valid(0, acts.unload)


def test_rules_5_and_12_follow_the_product_at_the_station() -> None:
    """Rule 5 looks at the machines of the next step that take the product; rule 12 at whether
    the work area holds any."""
    cfg = LineConfig(
        loaders=[
            LoaderConfig(area=("Conveyor_In", "Station_D")),
            LoaderConfig(area=("Station_C", "Conveyor_Out")),
        ],
        products=[{"name": "X", "route": [1, 2, 3]}, {"name": "Y", "route": [2, 3]}],
        product_sequence=["X", "Y"],
        accepts={"Station_C": ["Y"]},
    )
    line = Line(cfg, 0)
    rules = LoaderDecision(line, 0, EnvConfig(restrictions={"enabled": list(range(1, 14))})).rules
    assert rules._dests_by[0][CI] == [A, B] and rules._dests_by[1][CI] == [C, D]
    assert rules._dests_by[0][A] == [D]  # X's step-2 machine in loader 1's area: D only
    assert rules._outside_by[0][C] and rules._outside_by[1][D]  # step 3 lies outside
    right = LoaderDecision(line, 1, EnvConfig()).rules
    assert right._dests_by[1][D] == [E, F] and not right._outside_by[1][D]
    line.next_request()
    load = rules.actions.load
    assert line.product(CI) == 0  # X first
    rules.update()
    assert rules.mask[load]
    line.machine[A] = line.machine[B] = 1  # both of X's step-1 machines busy
    rules.update()
    assert not rules.mask[load] and rules.violations(load) == [5]
    line._ci_products[0] = 1  # Y at the head: its machines C, D are free
    rules.update()
    assert rules.mask[load] and rules.violations(load) == []


def test_cyclic_release_and_seeded_mix() -> None:
    cycle = one_loader_line(
        products=[{"name": "a"}, {"name": "b"}, {"name": "c"}],
        product_sequence=["a", "b", "b", "c"],
        arrival_interval=1.0,
        conveyor_in_capacity=50,
    )
    line = Line(cycle, 3)
    line.next_request()
    line.apply(0, line.actions.wait)
    line.next_request(40.5)
    assert list(line._ci_products)[:8] == [0, 1, 1, 2, 0, 1, 1, 2]
    mixed = cycle.model_copy(update={"product_sequence": None})
    mixed = LineConfig.model_validate(
        {**mixed.model_dump(), "products": [{"name": "a", "share": 0.5}, {"name": "b", "share": 0.3},
                                            {"name": "c", "share": 0.2}]}
    )  # fmt: skip
    draws = []
    for seed in (1, 1, 2):
        line = Line(mixed, seed)
        run_episode(line, RandomController(seed), 3000.0)
        draws.append(line.stats().arrived_by_product)
    assert draws[0] == draws[1] and draws[0] != draws[2]
    total = sum(draws[0])
    shares = [x / total for x in draws[0]]
    assert shares == pytest.approx([0.5, 0.3, 0.2], abs=0.08)


def test_the_mix_does_not_depend_on_the_decisions() -> None:
    """The products arriving come from a stream of their own: whatever the loaders do, the same
    products arrive (a Conveyor_In that never fills, so arrivals never pause)."""
    cfg = load_line_config("products-3x2").model_copy(update={"conveyor_in_capacity": 1000})
    seen = []
    for controller in (FifoController(), RandomController(2), HeuristicController()):
        seen.append(run_episode(make_line(cfg, 11), controller, 1800.0).arrived_by_product)
    assert seen[0] == seen[1] == seen[2] and min(seen[0]) > 0
    assert run_episode(make_line(cfg, 12), FifoController(), 1800.0).arrived_by_product != seen[0]


# ============================================================================ config errors
BAD_PRODUCTS = [
    ({"products": [{"name": "P", "route": [1, 4]}]}, "products.0.route: unknown step 4"),
    ({"products": [{"name": "P", "route": [2, 1]}]}, "products.0.route: steps must increase"),
    (
        {"products": [{"name": "P", "share": 0.5}, {"name": "Q", "share": 0.4}]},
        "products: shares sum to 0.9, they must sum to 1",
    ),
    (
        {"products": [{"name": "P", "share": 0.5}, {"name": "Q"}]},
        "products.1.share: give every product's share",
    ),
    (
        {"products": [{"name": "P"}, {"name": "Q", "route": [3]}], "accepts": {"Station_E": ["P"], "Station_F": ["P"]}},
        "accepts: no machine of step 3 accepts Q, whose route visits it",
    ),
    ({"products": [{"name": "P"}], "accepts": {"Station_Z": ["P"]}}, "accepts: unknown station"),
    ({"products": [{"name": "P"}], "accepts": {"Conveyor_In": ["P"]}}, "accepts: Conveyor_In is a conveyor"),
    ({"products": [{"name": "P"}], "accepts": {"Station_A": ["R"]}}, "accepts.Station_A: unknown product 'R'"),
    ({"accepts": {"Station_A": ["P"]}}, "accepts: needs line.products"),
    ({"products": [{"name": "P"}, {"name": "P"}]}, "products.1.name: duplicate product name"),
    ({"products": [{"name": "P"}], "product_sequence": ["P", "Q"]}, "product_sequence: unknown product 'Q'"),
    ({"products": [{"name": "P"}, {"name": "Q"}], "product_sequence": ["P"]}, "product_sequence: product Q never comes"),
    (
        {"products": [{"name": "P", "share": 1.0}], "product_sequence": ["P"]},
        "products.0.share: give shares or a product_sequence, not both",
    ),
    ({"products": [{"name": "P", "route": [1, 2], "processing_times": [1.0]}]}, "products.0.processing_times: 1 entries"),
    ({"products": [{"name": "P", "route": [1, 3]}]}, "products.0.route: no loader can carry P from step 1 to step 3"),
    ({"products": [{"name": "P", "share": 0.0}]}, "products.0.share"),
]  # fmt: skip


@pytest.mark.parametrize(("line", "message"), BAD_PRODUCTS)
def test_product_config_errors_name_the_field(tmp_path, line: dict, message: str) -> None:
    path = tmp_path / "line.yaml"
    path.write_text(json.dumps({"line": line}))
    with pytest.raises(ConfigError) as err:
        load_run_config(config=path)
    text = str(err.value)
    assert message in text and "\n" not in text, text
    assert text.startswith(f"{path}: line")


def test_product_config_error_through_the_cli_is_one_line_and_exit_2(tmp_path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(json.dumps({"line": {"products": [{"name": "P", "route": [7]}]}}))
    res = CliRunner().invoke(app, ["simulate", "-c", str(path), "--episodes", "1"])
    assert res.exit_code == 2
    assert "products.0.route: unknown step 7" in res.output and res.output.count("\n") == 1


# ============================================================================ reports and peers
def test_simulate_reports_per_product_only_on_product_lines() -> None:
    runner = CliRunner()
    res = runner.invoke(
        app, ["simulate", "-p", "products-3x2", "--episodes", "2", "--hours", "0.5", "--json"]
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    per = out["products"]
    assert list(per) == ["P1", "P2"]
    total = sum(per[p]["throughput_per_hour"]["mean"] for p in per)
    assert total == pytest.approx(out["throughput_per_hour"]["mean"])
    assert all(per[p]["finished"]["mean"] > 0 for p in per)
    plain = json.loads(
        runner.invoke(
            app,
            ["simulate", "-p", "exp2-restricted", "--episodes", "1", "--hours", "0.2", "--json"],
        ).output
    )
    assert "products" not in plain
    text = runner.invoke(
        app, ["simulate", "-p", "products-three-loaders", "--episodes", "1", "--hours", "0.5"]
    )
    assert "  A: " in text.output and "  B: " in text.output


@pytest.mark.parametrize("name", NEW_PRESETS)
def test_presets_run_under_every_rule_within_the_bound(name: str) -> None:
    cfg = load_line_config(name)
    b = throughput_bound(cfg, 3600.0)
    for make in (FifoController, HeuristicController, lambda: MaskedRandom(EnvConfig(), 1)):
        s = run_episode(make_line(cfg, 1), make(), 3600.0)
        assert s.finished <= b.max_finished
    fifo = run_episode(make_line(cfg, 1), FifoController(), 3600.0)
    assert all(f > 0 for f in fifo.finished_by_product), fifo.finished_by_product


def test_planner_on_a_product_line_is_the_heuristic_at_horizon_zero_and_keeps_the_bound() -> None:
    cfg = load_line_config("products-three-loaders")
    heuristic = run_episode(make_line(cfg, 2), HeuristicController(), 900.0)
    at_zero = run_episode(make_line(cfg, 2), RolloutPlanner(horizon=0.0), 900.0)
    assert at_zero == heuristic
    planned = run_episode(make_line(cfg, 2), RolloutPlanner(horizon=30.0, samples=1), 900.0)
    assert planned.finished <= throughput_bound(cfg, 900.0).max_finished


def test_line_value_counts_each_products_own_route() -> None:
    cfg = one_loader_line(products=[{"name": "Q", "route": [2]}], arrival_interval=100.0)
    line = Line(cfg, 0)
    _request(line)
    assert line_value(line) == 0.0
    _do(line, line.actions.load)
    assert line_value(line) == 0.0  # loaded, no step done yet: stage 0 of 2
    _do(line, C)
    _do(line, line.actions.unload)
    while line.machine[C] != 2:
        _do(line, line.actions.wait)
    assert line_value(line) == pytest.approx(0.5)  # its one step done: half of its 2 stages


def test_bound_with_a_cycle_counts_the_cycle() -> None:
    """A cyclic release caps each product at its share of the arrivals: a line whose second
    product has no cheap route is bounded by the cycle, not by the free split."""
    base = dict(
        loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))],
        arrival_interval=1.0,
        processing_times=1.0,
        load_time=0.5,
        unload_time=0.5,
    )
    fast = {"name": "fast", "route": [1]}
    slow = {"name": "slow", "route": [1, 2, 3], "processing_times": [20.0, 20.0, 20.0]}
    mixed = LineConfig(products=[fast, slow], **base)
    cycled = LineConfig(products=[fast, slow], product_sequence=["fast", "slow"], **base)
    assert (
        throughput_bound(cycled, 3600.0).max_finished < throughput_bound(mixed, 3600.0).max_finished
    )
    # and it holds: FIFO never beats it
    for cfg in (mixed, cycled):
        s = run_episode(make_line(cfg, 0), FifoController(), 3600.0)
        assert s.finished <= throughput_bound(cfg, 3600.0).max_finished


def test_generated_product_lines_write_back_as_config_files() -> None:
    cfg = generate_line(4, products=3)
    again = LineConfig.model_validate(line_file_mapping(cfg)["line"])
    assert again == cfg
    plain = line_file_mapping(generate_line(4))["line"]
    assert not {"products", "product_sequence", "accepts", "kinematics"} & set(plain)
    assert generate_line(4) == generate_line(4, products=0)


def test_generate_command_draws_product_and_kinematic_lines(tmp_path) -> None:
    out = tmp_path / "line.yaml"
    res = CliRunner().invoke(
        app, ["generate", "--seed", "3", "--products", "3", "--kinematics", "-o", str(out)]
    )
    assert res.exit_code == 0, res.output
    cfg = load_run_config(config=out).line
    assert len(cfg.products) == 3 and cfg.kinematics is not None
    assert cfg == generate_line(3, products=3, kinematics=True)
    bad = CliRunner().invoke(app, ["generate", "--seed", "3", "--products", "1"])
    assert bad.exit_code == 2 and "products must be 0 or 2..4" in bad.output
