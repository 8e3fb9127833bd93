"""`gantry-sb3 evaluate`, the baselines and the upper bound."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.files import load_line_config, preset_names
from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning.evaluation import MaskedRandom, run_episodes
from gantry_sb3.learning.players import (
    GlobalModelController,
    ModelCoPlayer,
    PerLoader,
    RuleUntilLearning,
)
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.learning.trainer import Trainer
from gantry_sb3.sim import (
    FifoController,
    HeuristicController,
    LineConfig,
    LoaderConfig,
    RandomController,
    make_line,
    run_episode,
)
from gantry_sb3.sim.bound import throughput_bound
from gantry_sb3.wrappers import AgentView, EnvConfig, GlobalView, LoaderDecision, SharedLine

runner = CliRunner()

TINY = {
    "env": {"episode_minutes": 2.0},
    "agent": {"learning_starts": 100, "buffer_size": 5_000},
    "training": {"episodes": 3, "best_window": 2},
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for mode in ("threaded", "alternating"):
        over = {k: dict(v) for k, v in TINY.items()}
        over["training"]["mode"] = mode
        run = RunDirectory(tmp_path_factory.mktemp(mode) / "run")
        run.create()
        Trainer(load_run_config("exp2-restricted", overrides=over), run).run()
        out[mode] = run.root
    return out


def invoke(*args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, list(args))
    return res.exit_code, res.stdout, res.stderr


@pytest.mark.parametrize("mode", ["threaded", "alternating"])
def test_evaluate_run_directory_json(runs: dict[str, Path], mode: str) -> None:
    code, out, err = invoke(
        "evaluate", str(runs[mode]), "--episodes", "2", "--hours", "0.5", "--json"
    )
    assert code == 0, err
    d = json.loads(out)
    assert set(d["throughput_per_hour"]) >= {"mean", "ci95", "min", "max"}
    assert len(d["actions_per_hour"]) == 2 and all(a > 0 for a in d["actions_per_hour"])
    assert d["fifo_throughput_per_hour"]["mean"] > 100
    assert d["upper_bound_per_hour"] >= d["fifo_throughput_per_hour"]["max"]
    assert d["throughput_per_hour"]["max"] <= d["upper_bound_per_hour"]
    assert 0 < d["expected_ceiling_per_hour"] <= d["upper_bound_per_hour"]
    saved = json.loads((runs[mode] / "evaluation_best.json").read_text())
    assert saved["throughput_per_hour"] == d["throughput_per_hour"]


def test_evaluate_zips_by_path(runs: dict[str, Path]) -> None:
    root = runs["threaded"]
    code, out, err = invoke(
        "evaluate", "--agent", str(root / "agent_0/final.zip"), "--agent", str(root / "agent_1/final.zip"),
        "-p", "exp2-restricted", "--episodes", "1", "--hours", "0.5", "--json",
    )  # fmt: skip
    assert code == 0, err
    assert json.loads(out)["model"] == "given"


def _one_line_error(code: int, err: str, *needles: str) -> None:
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], err


def test_evaluate_errors(runs: dict[str, Path], tmp_path: Path) -> None:
    root = runs["threaded"]
    _one_line_error(*invoke("evaluate", str(tmp_path / "nothing"))[::2], "not a run directory")
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(root / "config.yaml", empty / "config.yaml")
    _one_line_error(*invoke("evaluate", str(empty))[::2], "has no best models")
    _one_line_error(
        *invoke("evaluate", "--agent", str(tmp_path / "x.zip"), "--agent", "y.zip")[::2],
        "does not exist",
    )
    bad = tmp_path / "bad.zip"
    bad.write_text("not a zip")
    _one_line_error(
        *invoke("evaluate", "--agent", str(bad), "--agent", str(bad))[::2], "not a readable SB3 zip"
    )
    code, _out, err = invoke("evaluate", str(root), "-p", "exp6-five-steps", "--episodes", "1")
    _one_line_error(code, err, "agent 0", "observations", "needs")
    _one_line_error(*invoke("evaluate")[::2], "run directory or --agent")


def test_evaluate_single_agent_run(tmp_path: Path) -> None:
    over = {k: dict(v) for k, v in TINY.items()}
    over["training"]["sarl"] = True
    run = RunDirectory(tmp_path / "sarl")
    run.create()
    Trainer(load_run_config("exp2-restricted", overrides=over), run).run()
    code, out, err = invoke(
        "evaluate", str(run.root), "--episodes", "1", "--hours", "0.5", "--json"
    )
    assert code == 0, err
    assert len(json.loads(out)["actions_per_hour"]) == 2


def _line(steps: int, machines: int, loaders: int, failures: bool, spread: float) -> LineConfig:
    names = LineConfig(
        steps=steps,
        machines_per_step=machines,
        loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))],
    ).station_names
    n = len(names)
    # Contiguous areas overlapping by one station, covering the track.
    cuts = [round(k * (n - 1) / loaders) for k in range(loaders + 1)]
    areas = [
        (names[max(cuts[k] - (1 if k else 0), k)], names[min(cuts[k + 1], n - loaders + k)])
        for k in range(loaders)
    ]
    return LineConfig(
        steps=steps,
        machines_per_step=machines,
        processing_spread=spread,
        arrival_interval=(6.0, 14.0) if spread else 10.0,
        failures={"enabled": failures, "mtbf": 60.0, "mttr": 20.0},
        loaders=[LoaderConfig(area=a) for a in areas],
    )


@settings(max_examples=25, deadline=None)
@given(
    steps=st.integers(1, 4),
    machines=st.integers(1, 3),
    loaders=st.integers(1, 3),
    failures=st.booleans(),
    spread=st.sampled_from([0.0, 3.0]),
    seed=st.integers(0, 10_000),
    hours=st.sampled_from([0.1, 0.5, 1.0]),
)
def test_no_controller_exceeds_the_bound(
    steps: int, machines: int, loaders: int, failures: bool, spread: float, seed: int, hours: float
) -> None:
    try:
        cfg = _line(steps, machines, loaders, failures, spread)
    except ValueError:
        return  # too many loaders for so short a line
    bound = throughput_bound(cfg, hours * 3600)
    for controller in (
        FifoController(),
        HeuristicController(),
        RandomController(seed),
        MaskedRandom(EnvConfig(), seed),
    ):
        ev = run_episodes(cfg, controller, episodes=2, hours=hours, seed=seed)
        assert ev.throughput_per_hour.max <= bound.per_hour + 1e-9, (type(controller).__name__, cfg)
        assert max(e.finished for e in ev.episodes) <= bound.max_finished + 1e-9


@pytest.mark.parametrize("name", preset_names())
def test_bound_holds_on_presets(name: str) -> None:
    cfg = load_line_config(name)
    bound = throughput_bound(cfg, 7200)
    for controller in (FifoController(), HeuristicController()):
        ev = run_episodes(cfg, controller, episodes=3, hours=2.0, seed=0)
        assert 0 < ev.throughput_per_hour.max <= bound.per_hour


# ---- the model adapters show a model what its view showed it ----------------------------------
class RecordingModel:
    """An SB3-like masked model recording what it is shown; its choice depends on that and on
    how many decisions it made (so two copies shown the same agree throughout)."""

    def __init__(self) -> None:
        self.seen: list[tuple[bytes, bytes]] = []

    def predict(self, obs, state=None, episode_start=None, deterministic=False, action_masks=None):
        self.seen.append((obs.tobytes(), action_masks.tobytes()))
        allowed = np.flatnonzero(action_masks)
        return np.array(allowed[(len(self.seen) * 5 + int(obs.sum())) % len(allowed)]), None


def _view_play(env: Any, model: RecordingModel, seed: int) -> float:
    """One episode on a view, actions from ``model``; the episode's throughput."""
    obs, info = env.reset(seed=seed)
    while True:
        action, _ = model.predict(obs, action_masks=info["action_mask"])
        obs, _, _, trunc, info = env.step(int(action))
        if trunc:
            return info["throughput_per_hour"]


def _episode_seed(seed: int) -> int:
    return int(np.random.default_rng(seed).integers(2**63))  # a view's first episode seed


@pytest.mark.parametrize("name", ["exp2-restricted", "three-loaders-4x2"])
def test_model_co_player_sees_what_the_agent_view_showed(name: str) -> None:
    cfg, env = load_line_config(name), EnvConfig(episode_minutes=20)
    in_view = RecordingModel()
    thr = _view_play(AgentView(SharedLine(cfg, env, seed=0), 0), in_view, seed=3)
    as_player = RecordingModel()
    line = make_line(cfg, 0)
    line.reset(_episode_seed(3))
    fifo = FifoController()  # the view's co-players: one FIFO for the others
    players = PerLoader([ModelCoPlayer(as_player, 0, env), *[fifo] * (line.n_loaders - 1)])
    stats = run_episode(line, players, env.episode_seconds)
    assert len(in_view.seen) > 50 and as_player.seen == in_view.seen
    assert stats.throughput_per_hour == thr


def test_rule_until_learning_plays_the_rule_then_the_model() -> None:
    """Before their models learn, alternating co-players play the rule (their models unasked):
    with one advisor for all loaders, the episode is FIFO's. Once a model learns, it plays, as a
    plain co-player would."""
    from gantry_sb3.wrappers.advice import RuleAdvisor

    cfg, env = load_line_config("three-loaders-4x2"), EnvConfig(episode_minutes=20)

    def episode(players: list[Any]) -> float:
        line = make_line(cfg, 0)
        line.reset(_episode_seed(5))
        return run_episode(line, PerLoader(players), env.episode_seconds).throughput_per_hour

    fifo = episode([FifoController()] * 3)
    rule = RuleAdvisor.named("fifo")
    waiting = [RecordingModel() for _ in range(3)]
    early = [
        RuleUntilLearning(ModelCoPlayer(m, i, env), rule, lambda: False)
        for i, m in enumerate(waiting)
    ]
    assert episode(early) == fifo > 0 and all(m.seen == [] for m in waiting)

    plain, learning = RecordingModel(), RecordingModel()
    alone = episode([ModelCoPlayer(plain, 0, env), *[FifoController()] * 2])
    late = RuleUntilLearning(
        ModelCoPlayer(learning, 0, env), RuleAdvisor.named("fifo"), lambda: True
    )
    assert episode([late, *[FifoController()] * 2]) == alone
    assert learning.seen == plain.seen != []


def test_global_model_controller_sees_what_the_global_view_showed() -> None:
    cfg, env = load_line_config("exp2-restricted"), EnvConfig(episode_minutes=20)
    in_view = RecordingModel()
    thr = _view_play(GlobalView(cfg, env, seed=0), in_view, seed=4)
    as_controller = RecordingModel()
    line = make_line(cfg, 0)
    line.reset(_episode_seed(4))
    stats = run_episode(line, GlobalModelController(as_controller, env), env.episode_seconds)
    assert len(in_view.seen) > 50 and as_controller.seen == in_view.seen
    assert stats.throughput_per_hour == thr


def test_masked_random_picks_only_allowed_actions() -> None:
    cfg = load_line_config("exp5-failures-all-stations")
    line = make_line(cfg, 0)
    player = MaskedRandom(EnvConfig(), seed=1)
    player.reset(line)
    rules = [LoaderDecision(line, i) for i in range(line.n_loaders)]
    for _ in range(2000):
        i = line.next_request(3600.0)
        if i < 0:
            break
        action = player.decide(line, i)
        rules[i].update()
        assert rules[i].rules.mask[rules[i].actions.to_local(action)]
        line.apply(i, action)


def test_evaluate_with_the_planner_as_a_baseline(runs: dict[str, Path]) -> None:
    result = CliRunner().invoke(
        app,
        [
            "evaluate",
            str(runs["threaded"]),
            "--episodes",
            "1",
            "--hours",
            "0.1",
            "--rollout",
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    d = json.loads(result.stdout.splitlines()[-1])
    bound = d["upper_bound_per_hour"]
    assert 0 <= d["rollout_throughput_per_hour"]["max"] <= bound
    for name in ("learned", "fifo", "heuristic", "rollout"):
        assert 0 <= d["percent_of_bound"][name] <= 100


class CountingController:
    """A controller that counts its decisions (to tell how many episodes were played)."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.decisions = inner, 0

    def reset(self, line: Any) -> None:
        self.inner.reset(line)

    def decide(self, line: Any, loader: int) -> int:
        self.decisions += 1
        return self.inner.decide(line, loader)


def _played(cfg: LineConfig, controller: Any, deterministic: bool) -> tuple[Any, int]:
    counting = CountingController(controller)
    ev = run_episodes(cfg, counting, 3, 0.5, 7, deterministic=deterministic)
    return ev, counting.decisions


@pytest.mark.parametrize(
    ("name", "rule"),
    [
        *[
            (name, rule)
            for name in ("exp2-restricted", "three-loaders-4x2", "exp1-all-stations")
            for rule in (FifoController, HeuristicController)
        ],
        ("exp2-restricted", "model"),  # the models trained on it
    ],
)
def test_a_deterministic_controller_plays_an_unseeded_line_once_for_every_episode(
    runs: dict[str, Path], name: str, rule: Any
) -> None:
    from gantry_sb3.learning.models import load_model

    cfg = load_line_config(name)
    assert not cfg.seeded
    if rule == "model":
        run = RunDirectory(runs["threaded"])
        models = [load_model("dqn", run.model_path(i, "final")) for i in range(2)]
        make = lambda: PerLoader([ModelCoPlayer(m, i) for i, m in enumerate(models)])  # noqa: E731
    else:
        make = rule
    full, full_decisions = _played(cfg, make(), deterministic=False)
    once, once_decisions = _played(cfg, make(), deterministic=True)
    assert once_decisions * 3 == full_decisions > 0
    assert [e.deliveries for e in once.episodes] == [e.deliveries for e in full.episodes]
    assert once.as_dict() == full.as_dict()


def test_a_deterministic_controller_plays_every_episode_of_a_seeded_line() -> None:
    cfg = load_line_config("exp5-failures-restricted")
    assert cfg.seeded
    ev, _ = _played(cfg, FifoController(), deterministic=True)
    assert len({tuple(e.deliveries) for e in ev.episodes}) == 3
