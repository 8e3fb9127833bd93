"""Choosing a rule guard's threshold (:class:`~gantry_sb3.learning.guard.RuleGuard`) on
validation episodes.

:func:`calibrate` plays the models' validation episodes unguarded, records each model's leads
where it deviates from the rule, and tries thresholds at quantiles of those leads and inf (the
rule); the best mean throughput wins, a tie going to the threshold nearer the rule.
:func:`guard_run` does so for a run's saved best and final models.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gantry_sb3.learning.guard import RuleGuard

# Quantiles of the unguarded leads tried as thresholds (0: the learned policy; inf is tried too)
GUARD_QUANTILES: tuple[float, ...] = (0.0, 0.5, 0.9)


def advice_offset(feature_names: Sequence[str], rule: str) -> int:
    """Index of ``rule``'s first advice feature; ValueError if the observation has none."""
    prefix = f"{rule} advises "
    for k, name in enumerate(feature_names):
        if name.startswith(prefix):
            return k
    raise ValueError(f"the observation holds no advice of {rule!r}: env.rule_hint must name it")


def advice_offsets(line_config: Any, env_config: Any, sarl: bool, rule: str) -> list[int]:
    """Per model of a run (one per loader, or the single agent's), the index of ``rule``'s
    advice block in its observation."""
    from gantry_sb3.sim.factory import make_line
    from gantry_sb3.wrappers.decision import GlobalDecision, LoaderDecision

    line = make_line(line_config, 0)
    if sarl:
        return [advice_offset(GlobalDecision(line, env_config).describe(), rule)]
    return [
        advice_offset(LoaderDecision(line, i, env_config).observation.describe(), rule)
        for i in range(line.n_loaders)
    ]


@dataclass(frozen=True)
class GuardChoice:
    """What :func:`calibrate` tried and chose."""

    rule: str
    quantile: float  # of the unguarded leads; inf: the rule wherever it advises
    thresholds: list[float]  # per model
    tried: dict[str, float]  # candidate ("q0", "q0.5", ..., "rule") -> validated throughput
    deviation_share: list[float]  # per model, of the advised decisions in the chosen play

    def as_dict(self) -> dict[str, Any]:
        return {
            "rule": self.rule,
            "quantile": None if math.isinf(self.quantile) else self.quantile,
            "thresholds": [None if math.isinf(t) else t for t in self.thresholds],
            "tried": self.tried,
            "deviation_share": self.deviation_share,
        }


def calibrate(
    models: Sequence[Any],
    offsets: Sequence[int],
    rule: str,
    validate: Callable[[], Sequence[float]],
    quantiles: Sequence[float] = GUARD_QUANTILES,
) -> GuardChoice:
    """Set each model's ``rule_guard`` to the threshold that validates best.

    A threshold that deviates from the rule is taken only where it beats the rule on the same
    episodes by more than one standard error of the paired differences (a gain the
    episodes' noise could explain keeps the rule); among those, the highest mean wins.

    :param offsets: per model, the index of ``rule``'s advice block in its observation
    :param validate: plays the models (greedy) on the calibration episodes (the same ones at
        every call); the throughput of each episode
    """
    guards = [RuleGuard(offset, 0.0, leads=[]) for offset in offsets]
    for model, guard in zip(models, guards, strict=True):
        model.rule_guard = guard
    played: dict[str, np.ndarray] = {}
    shares: dict[str, list[float]] = {}
    levels: dict[str, tuple[float, list[float]]] = {}

    def play(name: str, quantile: float, thresholds: list[float]) -> None:
        for guard, t in zip(guards, thresholds, strict=True):
            guard.threshold, guard.advised, guard.deviations = t, 0, 0
        played[name] = np.asarray(validate(), dtype=float)
        shares[name] = [g.deviations / g.advised if g.advised else 0.0 for g in guards]
        levels[name] = (quantile, thresholds)

    play("q0", 0.0, [0.0] * len(guards))  # the learned policy; records the leads
    leads = [np.asarray(g.leads) for g in guards]
    for guard in guards:
        guard.leads = None
    for q in sorted(set(quantiles) - {0.0}):
        play(f"q{q:g}", q, [float(np.quantile(x, q)) if x.size else 0.0 for x in leads])
    play("rule", math.inf, [math.inf] * len(guards))
    name = _choose(played)
    quantile, thresholds = levels[name]
    for guard, t in zip(guards, thresholds, strict=True):
        guard.threshold, guard.advised, guard.deviations = t, 0, 0
    tried = {k: float(v.mean()) for k, v in played.items()}
    return GuardChoice(rule, quantile, thresholds, tried, shares[name])


def _choose(played: dict[str, np.ndarray]) -> str:
    """The candidate of the highest mean among those that beat ``rule`` by more than one
    standard error of the paired differences; ``rule`` if none does. A tie goes to the
    candidate tried later (nearer the rule)."""
    rule = played["rule"]
    beats = []
    for name, scores in played.items():
        if name == "rule":
            continue
        diff = scores - rule
        se = diff.std(ddof=1) / math.sqrt(diff.size) if diff.size > 1 else 0.0
        if diff.mean() > se:
            beats.append(name)
    return max(reversed(beats), key=lambda k: played[k].mean()) if beats else "rule"


def guard_run(cfg: Any, run_dir: Any, rule: str, seed: int) -> dict[str, GuardChoice]:
    """Calibrate the guard of a run's saved final and best models and save them again; what
    was tried goes to the run's ``guard.json``.

    The calibration plays ``4 × training.validation_episodes`` episodes of the validation's
    length from ``seed`` (the validation's own seeds and as many more).

    :param cfg: the run's :class:`~gantry_sb3.config.run.RunConfig`
    :param run_dir: its :class:`~gantry_sb3.learning.rundir.RunDirectory`
    :param rule: the guide rule (resolved: ``fifo`` or ``heuristic``)
    """
    from gantry_sb3.learning.evaluation import evaluate_agents
    from gantry_sb3.learning.models import load_model
    from gantry_sb3.learning.rundir import atomic_write_text, save_models_atomic

    t = cfg.training
    offsets = advice_offsets(cfg.line, cfg.env, t.sarl, rule)
    choices: dict[str, GuardChoice] = {}
    for which in ("final", "best"):
        paths = [run_dir.model_path(i, which) for i in range(cfg.n_agents)]
        if not all(p.is_file() for p in paths):
            continue
        models = [load_model(cfg.agent.algo, p) for p in paths]

        def validate(models: list[Any] = models) -> list[float]:
            result = evaluate_agents(
                models,
                cfg.line,
                cfg.env,
                t.sarl,
                episodes=4 * t.validation_episodes,
                hours=t.validation_minutes / 60.0,
                seed=seed,
            )
            return [e.throughput_per_hour for e in result.episodes]

        choices[which] = calibrate(models, offsets, rule, validate)
        save_models_atomic(list(zip(models, paths, strict=True)))
    text = json.dumps({k: c.as_dict() for k, c in choices.items()}, indent=2) + "\n"
    atomic_write_text(run_dir.root / "guard.json", text)
    return choices


__all__ = [
    "GUARD_QUANTILES",
    "GuardChoice",
    "advice_offset",
    "advice_offsets",
    "calibrate",
    "guard_run",
]
