"""Choosing a rule guard's threshold (:class:`~gantry_sb3.learning.guard.RuleGuard`) on
calibration episodes (seeded like the validation, ``training.guard_minutes`` long).

:func:`calibrate` plays the models on the calibration episodes unguarded, records each model's
leads where it deviates from the rule, and tries thresholds at quantiles of those leads and inf (the
rule). A threshold that deviates must beat the rule by more than two standard errors of the
paired episode differences; among those the best mean throughput wins, a tie going to the
threshold nearer the rule. The winner must then beat the rule again on as many held-out
episodes, since the pick among several candidates favours the one the calibration episodes
flattered.

On a line that draws nothing from its seed (every episode is the one the calibration plays)
and with several models, it then goes over the loaders once, trying each other level for one
loader with the others' kept, and takes a change that beats both the current choice and the
rule. The independent learners' models often fit each other only in part, so one loader may
gain where another should follow the rule (products-three-loaders: every loader deviating loses
half the line, one following FIFO while the others deviate beats FIFO). On a line whose episodes
differ by seed the pass's many candidates picked a calibration-episode flatterer that two
standard errors and the held-out check let through: +0.3/h on 24 episodes, 0/h on some of 50
(docs/results-lines.md, twentieth), so there the common level stays.
:func:`guard_run` does so for a run's saved best and final models.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gantry_sb3.learning.forked import available_jobs, can_fork, fork_map
from gantry_sb3.learning.guard import RuleGuard

# Quantiles of the unguarded leads tried as thresholds (0: the learned policy; inf is tried too)
GUARD_QUANTILES: tuple[float, ...] = (0.0, 0.5, 0.9)
# A deviating threshold's mean gain over the rule must exceed this many standard errors of the
# paired differences. One was not enough: a model ahead by 0.4/h on 12 one-hour episodes
# stalled on 2-hour ones and lost 9% to the rule (docs/results-lines.md, 2026-12-20).
STANDARD_ERRORS = 2.0
# The winner's gain on the held-out confirmation episodes must exceed this many standard errors
# of their paired differences. Without it, a best model ahead by 1.3/h on the calibration
# episodes (picked among three) lost 2.0/h to FIFO on 50 validation episodes, one of them a
# stall at 17.5/h (g4-stoch-fail seed 1, docs/results-lines.md, 2026-12-21).
CONFIRM_STANDARD_ERRORS = 1.0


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
    # Of the unguarded leads; inf: the rule wherever it advises. The chosen level if every model
    # has it, else the lowest of the models' (the most deviating)
    quantile: float
    thresholds: list[float]  # per model
    tried: dict[str, float]  # candidate ("q0", ..., "rule"; per model "rule/q0.5") -> throughput
    deviation_share: list[float]  # per model, of the advised decisions in the chosen play
    # The calibration's winner and the rule on the confirmation episodes (mean throughput);
    # empty where the rule won the calibration or nothing was held out
    confirmed: dict[str, float] = field(default_factory=dict)
    quantiles: list[float] = field(default_factory=list)  # per model (inf: the rule)

    def as_dict(self) -> dict[str, Any]:
        return {
            "rule": self.rule,
            "quantile": None if math.isinf(self.quantile) else self.quantile,
            "quantiles": [None if math.isinf(q) else q for q in self.quantiles],
            "thresholds": [None if math.isinf(t) else t for t in self.thresholds],
            "tried": self.tried,
            "deviation_share": self.deviation_share,
            "confirmed": self.confirmed,
        }


def calibrate(
    models: Sequence[Any],
    offsets: Sequence[int],
    rule: str,
    validate: Callable[[], Sequence[float]],
    quantiles: Sequence[float] = GUARD_QUANTILES,
    confirm: Callable[[], Sequence[float]] | None = None,
    per_loader: bool = True,
) -> GuardChoice:
    """Set each model's ``rule_guard`` to the threshold that validates best.

    A threshold that deviates from the rule is taken only where it beats the rule on the same
    episodes by more than ``STANDARD_ERRORS`` standard errors of the paired differences (a gain
    the episodes' noise could explain keeps the rule); among those, the highest mean wins. With
    ``confirm``, the winner is kept only if it beats the rule on the confirmation episodes too,
    by more than ``CONFIRM_STANDARD_ERRORS`` standard errors.

    :param offsets: per model, the index of ``rule``'s advice block in its observation
    :param validate: plays the models (greedy) on the calibration episodes (the same ones at
        every call); the throughput of each episode
    :param confirm: like ``validate``, on other episodes held out from the choice
    :param per_loader: after the common level, one pass over the models changing one model's
        level at a time (see the module docstring; :func:`guard_run` makes it on unseeded lines
        only); False: one level for all
    """
    guards = [RuleGuard(offset, 0.0, leads=[]) for offset in offsets]
    for model, guard in zip(models, guards, strict=True):
        model.rule_guard = guard
    played: dict[str, np.ndarray] = {}
    shares: dict[str, list[float]] = {}
    # candidate -> (each model's level: a quantile of its own leads, or inf; its thresholds)
    levels: dict[str, tuple[list[float], list[float]]] = {}

    def set_thresholds(thresholds: list[float]) -> None:
        for guard, t in zip(guards, thresholds, strict=True):
            guard.threshold, guard.advised, guard.deviations = t, 0, 0

    def play(name: str, per_model: list[float], thresholds: list[float]) -> None:
        set_thresholds(thresholds)
        played[name] = np.asarray(validate(), dtype=float)
        shares[name] = [g.deviations / g.advised if g.advised else 0.0 for g in guards]
        levels[name] = (per_model, thresholds)

    n = len(guards)
    play("q0", [0.0] * n, [0.0] * n)  # the learned policy; records the leads
    leads = [np.asarray(g.leads) for g in guards]
    for guard in guards:
        guard.leads = None

    def threshold(i: int, q: float) -> float:
        """Model ``i``'s threshold at level ``q``. Level 0 is the learned policy (threshold 0)
        in a per-loader mix as in the common ``q0``, not its smallest recorded lead, so that
        one label means one policy wherever it is played."""
        if math.isinf(q):
            return math.inf
        if q == 0.0 or not leads[i].size:
            return 0.0
        return float(np.quantile(leads[i], q))

    for q in sorted(set(quantiles) - {0.0}):
        play(f"q{q:g}", [q] * n, [threshold(i, q) for i in range(n)])
    play("rule", [math.inf] * n, [math.inf] * n)
    name = _choose(played)
    if per_loader and n > 1:
        tiers = [*sorted(set(quantiles) | {0.0}), math.inf]
        current = list(levels[name][0])
        for i in range(n):
            for q in tiers:
                if q == current[i]:
                    continue
                trial = [*current[:i], q, *current[i + 1 :]]
                key = _label(trial)
                if key not in played:
                    play(key, trial, [threshold(k, x) for k, x in enumerate(trial)])
                scores = played[key]
                if (
                    key != name
                    and _beats(scores, played[name], STANDARD_ERRORS)
                    and _beats(scores, played["rule"], STANDARD_ERRORS)
                ):
                    name, current = key, trial
    confirmed: dict[str, float] = {}
    if name != "rule" and confirm is not None:
        set_thresholds(levels[name][1])
        winner = np.asarray(confirm(), dtype=float)
        set_thresholds(levels["rule"][1])
        held_out = np.asarray(confirm(), dtype=float)
        confirmed = {name: float(winner.mean()), "rule": float(held_out.mean())}
        if not _beats(winner, held_out, CONFIRM_STANDARD_ERRORS):
            name = "rule"
    per_model, thresholds = levels[name]
    set_thresholds(thresholds)
    tried = {k: float(v.mean()) for k, v in played.items()}
    return GuardChoice(
        rule, min(per_model), thresholds, tried, shares[name], confirmed, list(per_model)
    )


def _label(per_model: Sequence[float]) -> str:
    """A candidate's name in ``tried``: the common one (``q0.5``, ``rule``) where every model
    has the level, else the models' levels joined by ``/``."""
    names = ["rule" if math.isinf(q) else f"q{q:g}" for q in per_model]
    return names[0] if len(set(names)) == 1 else "/".join(names)


def _beats(scores: np.ndarray, rule: np.ndarray, standard_errors: float) -> bool:
    """Whether ``scores`` beat ``rule`` on the same episodes by more than ``standard_errors``
    standard errors of the paired differences."""
    diff = scores - rule
    se = diff.std(ddof=1) / math.sqrt(diff.size) if diff.size > 1 else 0.0
    return bool(diff.mean() > standard_errors * se)


def _choose(played: dict[str, np.ndarray]) -> str:
    """The candidate of the highest mean among those that beat ``rule`` by more than
    ``STANDARD_ERRORS`` standard errors of the paired differences; ``rule`` if none does. A tie
    goes to the candidate tried later (nearer the rule)."""
    rule = played["rule"]
    beats = [
        name
        for name, scores in played.items()
        if name != "rule" and _beats(scores, rule, STANDARD_ERRORS)
    ]
    return max(reversed(beats), key=lambda k: played[k].mean()) if beats else "rule"


def play_calibration(
    models: Sequence[Any], cfg: Any, episodes: int, hours: float, seed: int, jobs: int = 1
) -> list[float]:
    """The throughput of each calibration episode, the models playing greedy with their guards.

    On a line that draws nothing from its seed the first episode is played once and counted
    for every one (the models are greedy, so each episode repeats it).
    With ``jobs`` > 1 (and fork available) the episodes are split into consecutive runs played
    in forked workers; each episode depends on its seed alone, so the throughputs are those of
    one process, and the workers' guard counters (and leads, while recorded) are added to the
    models' guards as if played here.
    """
    from gantry_sb3.learning.evaluation import episodes_to_play, evaluate_agents

    guards = [m.rule_guard for m in models if m.rule_guard is not None]

    def play(part: tuple[int, int]) -> tuple[list[float], list[tuple[int, int, list[float]]]]:
        """One run of episodes: its throughputs and what it added to each guard's counters (a
        worker may play several runs on the same copies)."""
        start, n = part
        before = [(g.advised, g.deviations, len(g.leads or ())) for g in guards]
        result = evaluate_agents(
            models,
            cfg.line,
            cfg.env,
            cfg.training.sarl,
            episodes=n,
            hours=hours,
            seed=seed + start,
        )
        added = [
            (g.advised - a, g.deviations - d, list(g.leads[k:]) if g.leads is not None else [])
            for g, (a, d, k) in zip(guards, before, strict=True)
        ]
        return [e.throughput_per_hour for e in result.episodes], added

    def count(added: list[tuple[int, int, list[float]]], times: int) -> None:
        """Add what a run added to each guard's counters (and leads), ``times`` over."""
        for g, (advised, deviations, leads) in zip(guards, added, strict=True):
            g.advised += advised * times
            g.deviations += deviations * times
            if g.leads is not None:
                g.leads.extend(leads * times)

    played = episodes_to_play(cfg.line, episodes)
    if played < episodes:
        # Every episode is the first: count its throughput, counters and leads for each of them
        scores, added = play((0, played))
        count(added, episodes - played)
        return scores * episodes
    jobs = min(jobs, episodes)
    if jobs <= 1 or not can_fork():
        return play((0, episodes))[0]
    bounds = [round(k * episodes / jobs) for k in range(jobs + 1)]
    parts = [(a, b - a) for a, b in itertools.pairwise(bounds)]
    throughputs: list[float] = []
    for scores, added in fork_map(play, parts, jobs):
        throughputs.extend(scores)
        count(added, 1)
    return throughputs


def _same_policy(a: Any, b: Any) -> bool:
    """Whether two loaded models decide alike: their policies hold the same parameters."""
    import torch as th

    pa, pb = a.policy.state_dict(), b.policy.state_dict()
    return pa.keys() == pb.keys() and all(th.equal(pa[k], pb[k]) for k in pa)


def guard_run(cfg: Any, run_dir: Any, rule: str, seed: int) -> dict[str, GuardChoice]:
    """Calibrate the guard of a run's saved final and best models and save them again; what
    was tried goes to the run's ``guard.json``.

    The calibration plays ``4 × training.validation_episodes`` episodes of
    ``training.guard_minutes`` from ``seed``, and the confirmation as many from the next seed
    (on a line whose episodes draw from their seed, ``LineConfig.seeded``). A best model that
    is the final one (the same parameters, as when the last validation was the best) takes the
    final model's guard without playing again.

    :param cfg: the run's :class:`~gantry_sb3.config.run.RunConfig`
    :param run_dir: its :class:`~gantry_sb3.learning.rundir.RunDirectory`
    :param rule: the guide rule, ``fifo`` or ``heuristic``; ``auto``, the one of higher
        throughput on the calibration episodes (both must be in ``env.rule_hint``)
    """
    import copy

    from gantry_sb3.learning.evaluation import better_rule
    from gantry_sb3.learning.models import load_model
    from gantry_sb3.learning.rundir import atomic_write_text, save_models_atomic

    t = cfg.training
    episodes, hours = 4 * t.validation_episodes, t.guard_minutes / 60.0
    jobs = available_jobs()
    if rule == "auto":  # judged as the guard is: the rule of the training may differ
        hinted = list(cfg.env.rule_hint)
        if len(hinted) > 1:
            rule = better_rule(cfg.line, episodes, hours, seed, jobs=jobs)
        else:  # one hinted rule; none: the advice check below says env.rule_hint must name it
            rule = hinted[0] if hinted else "fifo"
    offsets = advice_offsets(cfg.line, cfg.env, t.sarl, rule)
    choices: dict[str, GuardChoice] = {}
    loaded: dict[str, list[tuple[Any, Any]]] = {}  # which -> [(model, path)], final first
    for which in ("final", "best"):
        paths = [run_dir.model_path(i, which) for i in range(cfg.n_agents)]
        if all(p.is_file() for p in paths):
            loaded[which] = [(load_model(cfg.agent.algo, p), p) for p in paths]
    for which, saves in loaded.items():
        models = [m for m, _ in saves]
        final = [m for m, _ in loaded.get("final", [])] if which == "best" else []
        if final and all(_same_policy(f, b) for f, b in zip(final, models, strict=True)):
            # Best is the final model (saved apart: the files differ, the parameters do not)
            for model, done in zip(models, final, strict=True):
                model.rule_guard = copy.deepcopy(done.rule_guard)
            choices[which] = choices["final"]
        else:

            def validate(models: list[Any] = models, start: int = seed) -> list[float]:
                return play_calibration(models, cfg, episodes, hours, start, jobs)

            # Where every seed gives the same episode, held-out ones would only repeat these
            confirm = (
                functools.partial(validate, models, seed + episodes) if cfg.line.seeded else None
            )
            choices[which] = calibrate(
                models, offsets, rule, validate, confirm=confirm, per_loader=not cfg.line.seeded
            )
        save_models_atomic(saves)
    text = json.dumps({k: c.as_dict() for k, c in choices.items()}, indent=2) + "\n"
    atomic_write_text(run_dir.root / "guard.json", text)
    return choices


__all__ = [
    "CONFIRM_STANDARD_ERRORS",
    "GUARD_QUANTILES",
    "STANDARD_ERRORS",
    "GuardChoice",
    "advice_offset",
    "advice_offsets",
    "calibrate",
    "guard_run",
    "play_calibration",
]
