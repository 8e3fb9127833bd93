"""The rule guard (agent.rule_guard): the guarded choice, the calibration, and guarded models
in play, saving and export."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.files import ConfigError
from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning.forked import can_fork
from gantry_sb3.learning.guard import RuleGuard
from gantry_sb3.learning.guard_calibration import advice_offset, advice_offsets, calibrate

INF = -np.inf

# Observations of 2 base features and a 3-action advice block at offset 2
OBS = np.array(
    [
        [0.0, 1.0, 0.0, 1.0, 0.0],  # advises action 1
        [1.0, 0.0, 0.0, 0.0, 1.0],  # advises action 2
        [0.0, 0.0, 0.0, 0.0, 0.0],  # no advice
        [1.0, 1.0, 1.0, 0.0, 0.0],  # advises action 0, which is barred
    ],
    dtype=np.float32,
)
SCORES = np.array(
    [
        [3.0, 2.5, 0.0],  # learned 0 leads the advised 1 by 0.5
        [1.0, 0.0, 0.9],  # learned 0 leads the advised 2 by 0.1
        [0.0, 5.0, 1.0],
        [INF, 1.0, 2.0],
    ]
)
GREEDY = SCORES.argmax(axis=1)


@pytest.mark.parametrize(
    ("threshold", "expected", "deviations"),
    [
        (0.0, [0, 0, 1, 2], 2),  # the learned policy
        (0.2, [0, 2, 1, 2], 1),  # only the larger lead deviates
        (0.5, [1, 2, 1, 2], 0),  # a lead equal to the threshold does not
        (math.inf, [1, 2, 1, 2], 0),  # the rule wherever it advises an allowed action
    ],
)
def test_the_guard_deviates_only_where_the_learned_lead_exceeds_the_threshold(
    threshold: float, expected: list[int], deviations: int
) -> None:
    guard = RuleGuard(offset=2, threshold=threshold, leads=[])
    np.testing.assert_array_equal(guard.choose(OBS, SCORES, GREEDY), expected)
    assert guard.advised == 2  # rows 0 and 1: no advice in row 2, a barred one in row 3
    assert guard.deviations == deviations
    assert guard.leads == pytest.approx([0.5, 0.1])


def test_advice_offset_names_the_rules_block() -> None:
    names = ["a", "b", "fifo advises drive 1", "fifo advises wait", "heuristic advises wait"]
    assert advice_offset(names, "fifo") == 2
    assert advice_offset(names, "heuristic") == 4
    with pytest.raises(ValueError, match=r"env\.rule_hint must name it"):
        advice_offset(names[:2], "fifo")


class _Model:
    rule_guard: RuleGuard | None = None


def test_calibration_keeps_the_best_threshold_and_a_tie_goes_to_the_rule() -> None:
    models = [_Model(), _Model()]

    def validate() -> list[float]:
        guards = [m.rule_guard for m in models]
        assert all(g is not None for g in guards)
        if guards[0].leads is not None:  # the unguarded pass records leads
            guards[0].leads.extend([1.0, 2.0, 3.0])
            guards[1].leads.extend([10.0])
            return [100.0, 100.0]
        t = guards[0].threshold
        return {2.0: [104.0, 104.0], 2.8: [101.0, 101.0], math.inf: [99.0, 99.0]}[t]

    choice = calibrate(models, [7, 9], "heuristic", validate, per_loader=False)
    assert choice.tried == {"q0": 100.0, "q0.5": 104.0, "q0.9": 101.0, "rule": 99.0}
    assert choice.quantile == 0.5 and choice.thresholds == [2.0, 10.0]
    assert [m.rule_guard.threshold for m in models] == [2.0, 10.0]
    assert [m.rule_guard.offset for m in models] == [7, 9]
    assert all(m.rule_guard.leads is None for m in models)  # a saved guard keeps no history

    flat = calibrate([_Model()], [0], "fifo", lambda: [50.0])  # no lead at all: every try ties
    assert flat.quantile == math.inf and flat.thresholds == [math.inf]
    assert json.loads(json.dumps(flat.as_dict()))["thresholds"] == [None]


def _per_loader_validate(
    models: list[_Model], scores: dict[tuple[bool, ...], list[float]]
) -> Callable[[], list[float]]:
    """A validation whose episodes depend on which models follow the rule (threshold inf)."""

    def validate() -> list[float]:
        guards = [m.rule_guard for m in models]
        for g in guards:
            if g.leads is not None:
                g.leads.extend([1.0, 2.0])
        return scores[tuple(math.isinf(g.threshold) for g in guards)]

    return validate


def test_per_loader_one_model_follows_the_rule_where_that_beats_every_common_level() -> None:
    models = [_Model(), _Model()]
    scores = {
        (False, False): [100.0] * 4,  # both deviate: ahead of the rule
        (True, True): [99.0] * 4,  # the rule
        (True, False): [105.0] * 4,  # model 0 follows the rule, model 1 deviates: better
        (False, True): [90.0] * 4,
    }
    choice = calibrate(models, [0, 0], "fifo", _per_loader_validate(models, scores), (0.0,))
    # Model 1 is tried with model 0 on the rule: both on it is the rule, already played
    assert choice.tried == {"q0": 100.0, "rule": 99.0, "rule/q0": 105.0}
    assert choice.quantiles == [math.inf, 0.0] and choice.quantile == 0.0
    # Model 1 on the learned policy (threshold 0, as in the common q0), not at its smallest lead
    assert choice.thresholds == [math.inf, 0.0]
    assert [m.rule_guard.threshold for m in models] == [math.inf, 0.0]
    assert json.loads(json.dumps(choice.as_dict()))["quantiles"] == [None, 0.0]
    # Off, the common level stays
    common = calibrate(
        models, [0, 0], "fifo", _per_loader_validate(models, scores), (0.0,), per_loader=False
    )
    assert common.quantiles == [0.0, 0.0] and list(common.tried) == ["q0", "rule"]


def test_per_loader_a_change_within_the_noise_keeps_the_common_level() -> None:
    models = [_Model(), _Model()]
    rule = [50.0, 60.0, 40.0, 55.0]
    scores = {
        (False, False): [r + 2.0 for r in rule],
        (True, True): rule,
        # +1.0 over the common level on average, from −3 to +5: within two standard errors
        (True, False): [r + 2.0 + g for r, g in zip(rule, [5.0, -3.0, 4.0, -2.0], strict=True)],
        (False, True): [r + 1.0 for r in rule],
    }
    choice = calibrate(models, [0, 0], "fifo", _per_loader_validate(models, scores), (0.0,))
    assert choice.tried["rule/q0"] > choice.tried["q0"]
    assert choice.quantiles == [0.0, 0.0]


def test_a_per_loader_winner_must_beat_the_rule_on_held_out_episodes_too() -> None:
    models = [_Model(), _Model()]
    scores = {
        (False, False): [90.0] * 4,
        (True, True): [99.0] * 4,
        (True, False): [105.0] * 4,
        (False, True): [80.0] * 4,
    }
    validate = _per_loader_validate(models, scores)
    choice = calibrate(models, [0, 0], "fifo", validate, (0.0,), confirm=lambda: [99.0] * 4)
    assert choice.confirmed == {"rule/q0": 99.0, "rule": 99.0}
    assert choice.quantiles == [math.inf, math.inf] and choice.quantile == math.inf


def test_a_gain_within_the_episodes_noise_keeps_the_rule() -> None:
    model = _Model()
    rule = [50.0, 60.0, 40.0, 55.0]

    def validate(gains: list[float]) -> list[float]:
        guard = model.rule_guard
        if guard.leads is not None:
            guard.leads.extend([0.5, 1.0])
        if math.isinf(guard.threshold):
            return rule
        return [r + g for r, g in zip(rule, gains, strict=True)]

    # +1.0 on average, but −4 to +6 episode by episode: the standard error (2.1) exceeds it
    noisy = calibrate([model], [0], "fifo", lambda: validate([6.0, -4.0, 5.0, -3.0]))
    assert noisy.tried["q0"] > noisy.tried["rule"] and noisy.quantile == math.inf
    # +1.0 on average, from -0.5 to +2.5: more than one standard error (0.74), not two
    marginal = calibrate([model], [0], "fifo", lambda: validate([2.5, -0.5, 2.0, 0.0]))
    assert marginal.tried["q0"] == marginal.tried["rule"] + 1.0 and marginal.quantile == math.inf
    # +1.0 on every episode: a real gain
    steady = calibrate([model], [0], "fifo", lambda: validate([1.0, 1.0, 1.0, 1.0]))
    assert steady.quantile == 0.9  # all three deviating candidates tie: the nearest the rule


def test_the_calibrations_winner_must_beat_the_rule_again_on_held_out_episodes() -> None:
    model = _Model()
    rule = [50.0, 60.0, 40.0, 55.0]

    def validate() -> list[float]:  # the learned policy ahead by 1.0 on every episode
        guard = model.rule_guard
        if guard.leads is not None:
            guard.leads.extend([0.5, 1.0])
        return rule if math.isinf(guard.threshold) else [r + 1.0 for r in rule]

    def confirm(gains: list[float], played: list[float]) -> list[float]:
        played.append(model.rule_guard.threshold)
        held_out = [45.0, 58.0, 61.0, 52.0]
        if math.isinf(model.rule_guard.threshold):
            return held_out
        return [r + g for r, g in zip(held_out, gains, strict=True)]

    played: list[float] = []
    kept = calibrate([model], [0], "fifo", validate, confirm=lambda: confirm([0.5] * 4, played))
    assert kept.quantile == 0.9 and kept.confirmed == {"q0.9": 54.5, "rule": 54.0}
    assert played == [0.95, math.inf]  # the winner's threshold (q0.9 of the leads), then the rule
    assert model.rule_guard.threshold == 0.95 and kept.deviation_share == [0.0]
    # Behind the rule on the held-out episodes: the rule
    lost = calibrate([model], [0], "fifo", validate, confirm=lambda: confirm([-1.0] * 4, []))
    assert lost.quantile == math.inf and model.rule_guard.threshold == math.inf
    assert lost.confirmed == {"q0.9": 53.0, "rule": 54.0}
    assert lost.tried == kept.tried  # the calibration itself is unchanged
    # Ahead by 0.5 on average but within one standard error (−2 to +3): the rule
    noisy = calibrate(
        [model], [0], "fifo", validate, confirm=lambda: confirm([3.0, -2.0, 3.0, -2.0], [])
    )
    assert noisy.confirmed["q0.9"] > noisy.confirmed["rule"] and noisy.quantile == math.inf
    # The rule won the calibration: nothing to confirm
    played.clear()
    flat = calibrate([_Model()], [0], "fifo", lambda: [50.0], confirm=lambda: played.append(0))
    assert flat.quantile == math.inf and flat.confirmed == {} and played == []


def test_config_needs_the_guide_rules_advice() -> None:
    agent = {"guide_rule": "auto", "rule_guard": True}
    with pytest.raises(ConfigError, match=r"env\.rule_hint must name fifo, heuristic") as err:
        load_run_config("exp2-restricted", overrides={"agent": agent})
    assert "\n" not in str(err.value)
    agent = {"guide_rule": "heuristic", "rule_guard": True}
    cfg = load_run_config(
        "exp2-restricted", overrides={"agent": agent, "env": {"rule_hint": ["heuristic"]}}
    )
    assert cfg.agent.rule_guard


# -- guarded models ---------------------------------------------------------------------------


def _guarded_run(
    tmp_path: Path, sarl: bool = False, preset: str = "exp2-restricted"
) -> tuple[Any, Any]:
    from gantry_sb3.learning.rundir import RunDirectory
    from gantry_sb3.learning.trainer import Trainer

    cfg = load_run_config(
        preset,
        overrides={
            "env": {"episode_minutes": 5.0, "rule_hint": ["fifo", "heuristic"]},
            "agent": {
                "learning_starts": 200,
                "buffer_size": 5_000,
                "guide_rule": "heuristic",
                "rule_guard": True,
            },
            "training": {
                "episodes": 4,
                "validate_every": 2,
                "validation_episodes": 1,
                "validation_minutes": 10.0,
                "guard_minutes": 10.0,
                "sarl": sarl,
            },
        },
    )
    run = RunDirectory(tmp_path / "run")
    run.create()
    Trainer(cfg, run).run()
    return cfg, run


def test_on_a_line_whose_episodes_differ_by_seed_the_guard_keeps_one_level_for_all(
    tmp_path: Path,
) -> None:
    cfg, run = _guarded_run(tmp_path, preset="exp5-failures-restricted")
    assert cfg.line.seeded and cfg.n_agents == 2
    for c in json.loads((run.root / "guard.json").read_text()).values():
        assert list(c["tried"]) == ["q0", "q0.5", "q0.9", "rule"]  # no per-loader candidate
        assert len(set(c["quantiles"])) == 1


@pytest.mark.parametrize("sarl", [False, True])
def test_training_saves_guarded_models_and_what_the_calibration_tried(
    tmp_path: Path, sarl: bool
) -> None:
    from gantry_sb3.learning.evaluation import evaluate_agents, run_episodes
    from gantry_sb3.learning.models import load_model
    from gantry_sb3.sim import HeuristicController

    cfg, run = _guarded_run(tmp_path, sarl)
    choices = json.loads((run.root / "guard.json").read_text())
    assert set(choices) == {"final", "best"}
    for which, c in choices.items():
        assert c["rule"] == "heuristic" and list(c["tried"])[:4] == ["q0", "q0.5", "q0.9", "rule"]
        assert len(c["tried"]) == 4 + (0 if sarl else 3 * cfg.n_agents)  # the per-loader pass
        names = ["rule" if q is None else f"q{q:g}" for q in c["quantiles"]]
        chosen = names[0] if len(set(names)) == 1 else "/".join(names)
        # The rule, or a threshold that beat it (by two standard errors)
        assert chosen == "rule" or c["tried"][chosen] > c["tried"]["rule"]
        models = [load_model("dqn", run.model_path(i, which)) for i in range(cfg.n_agents)]
        offsets = advice_offsets(cfg.line, cfg.env, sarl, "heuristic")
        assert [m.rule_guard.offset for m in models] == offsets
        assert all(m.rule_guard.leads is None for m in models)
        # A guard at inf plays the rule itself: the advice is always allowed (env.rule_hint)
        for m in models:
            m.rule_guard.threshold = math.inf
        guarded = evaluate_agents(models, cfg.line, cfg.env, sarl, episodes=2, hours=0.5, seed=5)
        heuristic = run_episodes(cfg.line, HeuristicController(), episodes=2, hours=0.5, seed=5)
        assert [e.deliveries for e in guarded.episodes] == [
            e.deliveries for e in heuristic.episodes
        ]
        assert all(m.rule_guard.deviations == 0 and m.rule_guard.advised > 0 for m in models)


def test_guarded_choice_reproduces_the_advice_block_of_the_observation(tmp_path: Path) -> None:
    """At threshold inf a guarded model takes exactly its observation's advised action."""
    from gantry_sb3.learning.models import load_model
    from gantry_sb3.sim.factory import make_line
    from gantry_sb3.wrappers.decision import LoaderDecision

    cfg, run = _guarded_run(tmp_path)
    model = load_model("dqn", run.model_path(0, "final"))
    model.rule_guard.threshold = math.inf
    line = make_line(cfg.line, 3)
    line.reset(3)
    decision = LoaderDecision(line, 0, EnvConfig(rule_hint=("fifo", "heuristic")))
    obs = decision.observe()
    off, n = model.rule_guard.offset, decision.actions.n
    advised = int(np.argmax(obs[off : off + n]))
    action, _ = model.predict(obs, deterministic=True, action_masks=decision.action_mask())
    assert int(action) == advised


def test_guard_command_calibrates_an_unguarded_run(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from gantry_sb3.cli.app import app
    from gantry_sb3.learning.models import load_model

    _, run = _guarded_run(tmp_path)
    model = load_model("dqn", run.model_path(0, "best"))
    model.rule_guard = None
    model.save(run.model_path(0, "best"))
    (run.root / "guard.json").unlink()
    result = CliRunner().invoke(app, ["guard", str(run.root), "--rule", "fifo"])
    assert result.exit_code == 0, result.output
    assert "rule guard, best:" in result.output and "rule guard, final:" in result.output
    assert load_model("dqn", run.model_path(0, "best")).rule_guard is not None
    assert json.loads((run.root / "guard.json").read_text())["best"]["rule"] == "fifo"
    bad = CliRunner().invoke(app, ["guard", str(tmp_path / "nothing")])
    assert bad.exit_code == 2 and "not a run directory" in bad.output


@pytest.mark.parametrize("threshold", [0.0, 0.05, math.inf])
def test_the_onnx_graph_takes_the_guarded_action(tmp_path: Path, threshold: float) -> None:
    pytest.importorskip("onnx", reason="the [onnx] extra (onnx) is not installed")
    pytest.importorskip("onnxruntime", reason="the [onnx] extra is not installed")
    from gantry_sb3.learning.export import export_run
    from gantry_sb3.learning.models import load_model

    cfg, run = _guarded_run(tmp_path)
    for i in range(cfg.n_agents):
        model = load_model("dqn", run.model_path(i, "final"))
        model.rule_guard.threshold = threshold
        model.save(run.model_path(i, "final"))
    result = export_run(run.root, tmp_path / "onnx", which="final", n_states=200)
    for agent in result.agents:
        # verify() replays the model's own (guarded) predict against the graph
        assert agent.verification.agreement == 1.0
        guard = agent.rule_guard
        assert guard is not None and guard["rule"] == "heuristic"
        assert guard["threshold"] == (None if math.isinf(threshold) else threshold)
        features = agent.observation_features
        assert features[guard["advice_features_from"]].startswith("heuristic advises ")


def _save_final_as_best(cfg: Any, run: Any, change: Any) -> None:
    """Save each agent's final model, after ``change(model)``, as the run's best."""
    from gantry_sb3.learning.models import load_model

    for i in range(cfg.n_agents):
        model = load_model("dqn", run.model_path(i, "final"))
        change(model)
        model.save(run.model_path(i, "best"))


def _record_calibrations(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The rule of every calibrate() call guard_run makes from now on (it still calibrates)."""
    from gantry_sb3.learning import guard_calibration

    calls: list[str] = []
    real = guard_calibration.calibrate
    monkeypatch.setattr(
        guard_calibration, "calibrate", lambda *a, **k: calls.append(a[2]) or real(*a, **k)
    )
    return calls


def test_auto_takes_the_better_rule_on_the_calibration_episodes_and_a_best_that_is_final_plays_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from gantry_sb3.learning import guard_calibration
    from gantry_sb3.learning.evaluation import better_rule
    from gantry_sb3.learning.models import load_model
    from gantry_sb3.learning.trainer import VALIDATION_SEED

    cfg, run = _guarded_run(tmp_path)
    # Best is the final model saved apart, as at a last validation that was the best: the same
    # parameters in a file of other bytes (a counter the policy does not read)
    _save_final_as_best(cfg, run, lambda model: setattr(model, "_n_calls", model._n_calls + 1))
    for i in range(cfg.n_agents):
        assert run.model_path(i, "best").read_bytes() != run.model_path(i, "final").read_bytes()
    calls = _record_calibrations(monkeypatch)
    choices = guard_calibration.guard_run(cfg, run, "auto", VALIDATION_SEED)
    t = cfg.training
    expected = better_rule(
        cfg.line, 4 * t.validation_episodes, t.guard_minutes / 60, VALIDATION_SEED
    )
    assert calls == [expected]  # calibrated once, for the final models
    assert choices["best"] == choices["final"] and choices["final"].rule == expected
    for i in range(cfg.n_agents):
        best = load_model("dqn", run.model_path(i, "best")).rule_guard
        final = load_model("dqn", run.model_path(i, "final")).rule_guard
        assert (best.offset, best.threshold) == (final.offset, final.threshold)


def test_a_best_model_other_than_the_final_one_is_calibrated_on_its_own(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch as th

    from gantry_sb3.learning import guard_calibration
    from gantry_sb3.learning.trainer import VALIDATION_SEED

    def one_parameter_apart(model: Any) -> None:
        with th.no_grad():
            next(model.q_net.parameters()).add_(1e-3)

    cfg, run = _guarded_run(tmp_path)
    _save_final_as_best(cfg, run, one_parameter_apart)
    calls = _record_calibrations(monkeypatch)
    guard_calibration.guard_run(cfg, run, "heuristic", VALIDATION_SEED)
    assert calls == ["heuristic", "heuristic"]  # final, then best


def test_held_out_episodes_are_played_only_on_a_line_that_draws_from_its_seed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from gantry_sb3.learning import guard_calibration
    from gantry_sb3.learning.trainer import VALIDATION_SEED

    cfg, run = _guarded_run(tmp_path)
    confirms: list[Any] = []
    real = guard_calibration.calibrate
    monkeypatch.setattr(
        guard_calibration,
        "calibrate",
        lambda *a, **k: confirms.append(k.get("confirm")) or real(*a, **k),
    )
    guard_calibration.guard_run(cfg, run, "heuristic", VALIDATION_SEED)
    # exp2-restricted: every seed gives the same episode, so held-out ones would repeat them
    assert not cfg.line.seeded and confirms and all(c is None for c in confirms)
    confirms.clear()
    line = cfg.line.model_copy(update={"processing_spread": 2.0})
    seeded = cfg.model_copy(update={"line": line})
    guard_calibration.guard_run(seeded, run, "heuristic", VALIDATION_SEED)
    assert seeded.line.seeded and confirms and all(callable(c) for c in confirms)


@pytest.mark.skipif(not can_fork(), reason="parallel calibration needs the fork start method")
def test_calibration_played_in_forked_workers_gives_one_process_results(tmp_path: Path) -> None:
    from gantry_sb3.learning.evaluation import better_rule
    from gantry_sb3.learning.guard_calibration import play_calibration
    from gantry_sb3.learning.models import load_model
    from gantry_sb3.learning.trainer import VALIDATION_SEED

    cfg, run = _guarded_run(tmp_path)
    models = [load_model("dqn", run.model_path(i, "final")) for i in range(cfg.n_agents)]
    offsets = advice_offsets(cfg.line, cfg.env, False, "heuristic")
    # Episodes that differ by seed (else one is played for all, test below)
    cfg = cfg.model_copy(update={"line": cfg.line.model_copy(update={"processing_spread": 2.0})})
    seen = []
    for jobs in (1, 2, 3):
        for model, offset in zip(models, offsets, strict=True):
            model.rule_guard = RuleGuard(offset, 0.0, leads=[])  # q0: records its leads
        scores = play_calibration(models, cfg, 5, 0.2, VALIDATION_SEED, jobs=jobs)
        guards = [(g.advised, g.deviations, g.leads) for g in (m.rule_guard for m in models)]
        seen.append((scores, guards))
    assert len(seen[0][0]) == 5 and seen[0][1][0][0] > 0
    assert seen[1] == seen[0] and seen[2] == seen[0]
    one = better_rule(cfg.line, 3, 0.2, VALIDATION_SEED)
    assert better_rule(cfg.line, 3, 0.2, VALIDATION_SEED, jobs=2) == one


def test_on_an_unseeded_line_one_calibration_episode_counts_for_all(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from gantry_sb3.learning import evaluation
    from gantry_sb3.learning.guard_calibration import play_calibration
    from gantry_sb3.learning.models import load_model
    from gantry_sb3.learning.trainer import VALIDATION_SEED

    cfg, run = _guarded_run(tmp_path)
    assert not cfg.line.seeded
    models = [load_model("dqn", run.model_path(i, "final")) for i in range(cfg.n_agents)]
    offsets = advice_offsets(cfg.line, cfg.env, False, "heuristic")

    def played(jobs: int) -> tuple[list[float], list[tuple[int, int, Any]]]:
        for model, offset in zip(models, offsets, strict=True):
            model.rule_guard = RuleGuard(offset, 0.0, leads=[])  # q0: records its leads
        scores = play_calibration(models, cfg, 4, 0.2, VALIDATION_SEED, jobs=jobs)
        return scores, [(g.advised, g.deviations, g.leads) for g in (m.rule_guard for m in models)]

    once = played(jobs=2)
    monkeypatch.setattr(evaluation, "episodes_to_play", lambda line, episodes: episodes)
    every = played(jobs=1)  # each of the 4 episodes played
    assert len(once[0]) == 4 and once[1][0][0] > 0
    assert once == every


def test_the_summary_says_what_the_held_out_episodes_gave() -> None:
    from gantry_sb3.cli.train import guard_summary

    choice = {
        "rule": "fifo",
        "quantile": None,
        "thresholds": [None],
        "tried": {"q0": 70.0, "rule": 68.0},
        "deviation_share": [0.0],
        "confirmed": {"q0": 66.5, "rule": 69.0},
    }
    text = guard_summary({"best": choice})
    assert "follows fifo wherever it advises" in text
    assert text.endswith("validated /h: q0 70.0, rule 68.0; held out /h: q0 66.5, rule 69.0")
    assert "held out" not in guard_summary({"best": {**choice, "confirmed": {}}})


def test_the_summary_names_each_loaders_level_when_chosen_per_loader() -> None:
    from gantry_sb3.cli.train import guard_summary

    choice = {
        "rule": "fifo",
        "quantile": 0.0,
        "quantiles": [None, 0.5, 0.0],
        "thresholds": [None, 1.5, 0.0],
        "tried": {"q0": 7.0, "rule": 153.5, "rule/q0.5/q0": 161.0},
        "deviation_share": [0.0, 0.12, 0.3],
    }
    text = guard_summary({"final": choice})
    assert (
        "deviates from fifo per loader (threshold, share deviating): loader 0 follows it, "
        "loader 1 q0.5 (12.0%), loader 2 q0 (30.0%)" in text
    )
