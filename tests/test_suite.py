"""The benchmark suite's bookkeeping: cached results, the table, the moving-average figure.

The suite itself trains for hours; these tests exercise its logic on hand-made results.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_benchmark(name: str) -> Any:
    """A module of benchmarks/ (not a package) by its file name."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


suite = _load_benchmark("suite")


def _args(tmp_path: Path, **kw: Any) -> argparse.Namespace:
    base = {
        "budget": 1.0,
        "max_episodes": 5000,
        "val_episodes": 100,
        "val_hours": 2.0,
        "seeds": 1,
        "jobs": 1,
        "fresh": False,
        "out": str(tmp_path),
    }
    return argparse.Namespace(**{**base, **kw})


def _evaluation(mean: float) -> dict[str, Any]:
    tp = {"mean": mean, "ci95": 0.5}
    return {
        "throughput_per_hour": tp,
        "actions_per_hour": [1400.0, 1300.0],
        "fifo_throughput_per_hour": {"mean": 155.0, "ci95": 0.0},
        "heuristic_throughput_per_hour": {"mean": 158.5, "ci95": 0.0},
        "upper_bound_per_hour": 234.1,
    }


def _result(mean: float) -> dict[str, Any]:
    return {
        "best": _evaluation(mean),
        "final": _evaluation(mean - 2),
        "episodes": 2500,
        "budget": 1.0,
        "to95": (300.0, 120.0),
        "train_wall": 60.0,
        "eval_wall": 30.0,
    }


def _store(e: Any, args: argparse.Namespace, seed: int, result: dict[str, Any]) -> None:
    data = {**result, "settings": suite.settings(e, args, seed)}
    suite.result_path(e, args, seed).write_text(json.dumps(data))


def test_cached_result_is_reused_only_with_the_same_settings(tmp_path: Path) -> None:
    e = suite.ENTRIES[3]  # exp2-restricted
    args = _args(tmp_path)
    assert suite.cached_result(e, args, 0) is None
    _store(e, args, 0, _result(166.0))
    hit = suite.cached_result(e, args, 0)
    assert hit is not None and hit["reused"] and hit["best"]["throughput_per_hour"]["mean"] == 166
    assert suite.cached_result(e, args, 1) is None  # another seed
    assert suite.cached_result(e, _args(tmp_path, val_episodes=50), 0) is None
    assert suite.cached_result(e, _args(tmp_path, budget=0.3), 0) is None
    assert suite.cached_result(e, _args(tmp_path, fresh=True), 0) is None
    # Entries on one preset with different overrides never share a result.
    ppo = next(x for x in suite.ENTRIES if x.label == "peer: MaskablePPO")
    assert suite.result_path(ppo, args, 0) != suite.result_path(e, args, 0)
    assert suite.cached_result(ppo, args, 0) is None


def test_cached_result_knows_the_restrictions_it_trained_with(tmp_path: Path) -> None:
    """A result stored before the settings held the resolved restrictions trained with the
    default of then (rules 1-11 and 13): reused where the config pins that list now, not where
    it takes today's default (1-13)."""
    args = _args(tmp_path)

    def store_as_before(e: Any, config: dict[str, Any] | None = None) -> None:
        """As the suite stored results then: the entry's config as it was, no restrictions."""
        settings = {k: v for k, v in suite.settings(e, args, 0).items() if k != "restrictions"}
        config = config if config is not None else suite.entry_config(e, args)[0]
        data = {**_result(150.0), "settings": {**settings, "config": config}}
        suite.result_path(e, args, 0).write_text(json.dumps(data))

    line = tmp_path / "own-line.yaml"
    line.write_text("line: {steps: 3, machines_per_step: 2}\n")
    own = suite.Entry("own line", str(line), "study")
    store_as_before(own)
    assert suite.settings(own, args, 0)["restrictions"] == list(range(1, 14))
    assert suite.cached_result(own, args, 0) is None  # trained without rule 12, now a default
    # The same run, its list given as an override, is the one it trained with.
    before = suite.Entry(
        "own line, rules of then",
        str(line),
        "study",
        {"env": {"restrictions": {"enabled": suite.RESTRICTIONS_BEFORE_RULE_12}}},
    )
    store_as_before(before)
    assert suite.cached_result(before, args, 0) is not None
    # exp1-all-stations now pins the list it used to take by default: its results still hold.
    exp1 = next(x for x in suite.ENTRIES if x.preset == "exp1-all-stations" and not x.overrides)
    config, pinned = suite._split_restrictions(suite.entry_config(exp1, args)[0])
    assert pinned == suite.RESTRICTIONS_BEFORE_RULE_12
    store_as_before(exp1, config)  # the preset as it was, without the pin
    assert suite.cached_result(exp1, args, 0) is not None
    # Stored with today's settings, a list is compared as resolved.
    _store(own, args, 0, _result(151.0))
    assert suite.cached_result(own, args, 0)["best"]["throughput_per_hour"]["mean"] == 151


def test_long_override_lists_keep_file_names_under_the_limit() -> None:
    short = suite.Entry("x", "exp2-restricted", "preset", {"agent": {"rule_share": 0.5}})
    assert suite.slug(short) == "exp2-restricted-rule-share-0.5"  # names of stored runs stay
    rules = {"restrictions": {"enabled": list(range(1, 14))}}
    agent = {f"option_{k}": 0.0001 for k in range(12)}
    names = {
        suite.slug(suite.Entry("x", "exp5-failures-all-stations", "preset", o))
        for o in ({"agent": agent, "env": rules}, {"agent": {**agent, "option_0": 0.001}})
    }
    assert len(names) == 2  # cut names of different overrides still differ
    assert all(len(f"{n}-s12.result.json") <= 255 for n in names)


def test_budget_cap_and_longest_first(tmp_path: Path) -> None:
    args = _args(tmp_path)
    sarl = next(x for x in suite.ENTRIES if x.preset == "sarl-2-loaders")
    data, budget = suite.entry_config(sarl, args)
    assert data["training"]["episodes"] * budget == pytest.approx(5000)
    exp2 = next(x for x in suite.ENTRIES if x.preset == "exp2-restricted")
    ppo = next(x for x in suite.ENTRIES if x.label == "peer: MaskablePPO")
    assert suite.estimated_cost(ppo, args) > suite.estimated_cost(exp2, args)


def test_table_rows_for_done_missing_failed_and_several_seeds(tmp_path: Path) -> None:
    entries = suite.ENTRIES[2:5]
    results = {
        (0, 0): _result(160.0),
        (0, 1): _result(164.0),
        (1, 0): {"error": "train failed (exit 1), see x.log"},
    }
    text = suite.table(entries, results, seeds=2)
    rows = text.splitlines()[2:]
    assert len(rows) == 3
    assert "162.0 (seeds: 160.0, 164.0)" in rows[0] and "160.0 (seeds: 158.0, 162.0)" in rows[0]
    assert "failed: train failed" in rows[1]
    assert "not run yet" in rows[2]
    one = suite.table(entries[:1], {(0, 0): _result(160.0)}, seeds=1)
    assert "160.0 ± 0.5" in one and "155.0 ± 0.0" in one and "234.1" in one


def test_episodes_to_95(tmp_path: Path) -> None:
    metrics = tmp_path / "metrics.csv"
    tp = [0, 0, 100, 100, 100, 100, 100, 100, 100, 100, 100, 100]
    rows = ["episode,throughput_per_hour,wall_seconds"]
    rows += [f"{i + 1},{v},{2.0 * (i + 1)}" for i, v in enumerate(tp)]
    metrics.write_text("\n".join(rows) + "\n")
    # Moving average over 10: reaches 95 only once both zeros left the window (episode 12).
    assert suite.episodes_to_95(metrics) == (12.0, 24.0)
    metrics.write_text("episode,throughput_per_hour,wall_seconds\n1,0,1.0\n")
    assert all(math.isnan(v) for v in suite.episodes_to_95(metrics))


def test_guarded_copy_of_a_run_trained_again_is_not_reused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os
    import subprocess

    bench_lines = _load_benchmark("bench_lines")
    run = tmp_path / "line-s0"
    (run / "agent_0").mkdir(parents=True)
    model = run / "agent_0" / "best.zip"
    model.write_bytes(b"first")
    out = tmp_path / "line-s0-guarded"
    out.mkdir()
    rule = {"rule": "fifo", "quantile": None, "thresholds": [None], "tried": {}}
    cached = {"guard": {"best": rule, "final": rule}, "best": _evaluation(150.0)}
    (out / "guarded.json").write_text(json.dumps(cached))
    calls: list[list[str]] = []

    def no_guard(cmd: list[str], **kw: Any) -> subprocess.CompletedProcess[str]:
        calls.append(cmd)
        return subprocess.CompletedProcess(cmd, 1, "", "not here")

    monkeypatch.setattr(bench_lines.subprocess, "run", no_guard)
    args = _args(tmp_path, val_episodes=50)
    written = (out / "guarded.json").stat().st_mtime
    os.utime(model, (written - 10, written - 10))  # trained before the guard
    hit = bench_lines.guarded({"run": str(run)}, args)
    assert calls == [] and hit["best"]["throughput_per_hour"]["mean"] == 150.0
    os.utime(model, (written + 10, written + 10))  # trained again since
    again = bench_lines.guarded({"run": str(run)}, args)
    assert "guard" in calls[0] and again["error"] == "guard failed: not here"


def test_overrides_keep_a_presets_other_nested_values() -> None:
    """An override of one reward value keeps the preset's others (exp4's drive penalty)."""
    e = suite.Entry("x", "exp4-drive-penalty", "preset", {"env": {"rewards": {"line_share": 1.0}}})
    data, _ = suite.entry_config(e, argparse.Namespace(budget=1.0, max_episodes=0))
    rewards = data["env"]["rewards"]
    assert rewards["line_share"] == 1.0
    assert rewards["drive_penalty"] != "none"


def test_the_line_benchmark_trains_the_default_learner_on_presets_too(tmp_path: Path) -> None:
    from gantry_sb3.config.run import GUIDED_AGENT, RunConfig, load_run_config

    bench_lines = _load_benchmark("bench_lines")
    line = str(bench_lines.write_generated(tmp_path)["g2-det-disjoint"])
    default = load_run_config(config=line)  # no agent settings: the default learner

    def resolved(entry: str, learner: str) -> RunConfig:
        e = suite.Entry(entry, entry, "preset", bench_lines.learner_overrides(learner))
        return RunConfig(**suite.entry_config(e, _args(tmp_path))[0])

    # The presets pin the study's defaults; the benchmark trains the guided learner on them,
    # with its guard after training (on a copy of the run) instead of in it
    for entry in (line, "exp2-restricted", "products-three-loaders"):
        cfg = resolved(entry, "guided")
        assert {k: getattr(cfg.agent, k) for k in GUIDED_AGENT} == {
            **GUIDED_AGENT,
            "rule_guard": False,
        }
        assert cfg.env.rule_hint == default.env.rule_hint
    assert resolved(line, "guided").agent == default.agent.model_copy(update={"rule_guard": False})
    assert not resolved(line, "study").agent.guided
