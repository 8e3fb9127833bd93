"""A sweep's results: what each trial's run directory says, aggregated per grid point into
``trials.csv``, ``results.csv`` and ``results.md``."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gantry_sb3.cli.sweep_trial import EVALUATION_FILE, TUNE_DIR, Validation, trial_status
from gantry_sb3.config.grid import Trial
from gantry_sb3.sim.stats import Summary, summarize


@dataclass(frozen=True)
class TrialRecord:
    trial: Trial
    status: str  # done | failed | stopped | not run
    error: str = ""
    episodes: int = 0  # training episodes recorded
    best_episode: int | None = None  # where "best" was saved
    episodes_to_95: int | None = None  # first episode whose moving average reached 95% of its best
    best_throughput: float | None = None  # validated, parts/h
    final_throughput: float | None = None
    best_actions: tuple[float, ...] = ()  # validated actions/h per loader
    final_actions: tuple[float, ...] = ()
    wall_seconds: float | None = None


def episodes_to_fraction(
    throughput: Sequence[float], window: int, fraction: float = 0.95
) -> int | None:
    """First episode whose ``window``-episode moving average reaches ``fraction`` of the best one."""
    w = min(window, len(throughput))
    if w == 0:
        return None
    averages = [sum(throughput[e - w : e]) / w for e in range(w, len(throughput) + 1)]
    if max(averages) <= 0:
        return None  # nothing finished: no level to reach
    target = fraction * max(averages)
    return next(
        e for e, a in zip(range(w, len(throughput) + 1), averages, strict=True) if a >= target
    )


def read_record(trial: Trial, root: Path, error: str | None = None) -> TrialRecord:
    """What a trial's run directory says (``error``: it failed in this sweep run)."""
    from gantry_sb3.learning.rundir import RunDirectory, read_metrics

    run = RunDirectory(root / trial.name)
    status = "failed" if error else (trial_status(run.root) or "not run")
    kw: dict[str, Any] = {}
    if run.metrics_path.is_file():
        rows = read_metrics(run.metrics_path)
        tput = [r["throughput_per_hour"] for r in rows]
        kw["episodes"] = len(rows)
        kw["episodes_to_95"] = episodes_to_fraction(tput, trial.config.training.best_window)
        kw["wall_seconds"] = rows[-1]["wall_seconds"] if rows else None
    if run.state_path.is_file():
        best = int(run.read_state().get("best_episode", -1))
        kw["best_episode"] = best if best > 0 else None
    if status == "done":
        ev = json.loads((run.root / EVALUATION_FILE).read_text())
        kw["best_throughput"] = ev["best"]["throughput_per_hour"]["mean"]
        kw["final_throughput"] = ev["final"]["throughput_per_hour"]["mean"]
        kw["best_actions"] = tuple(ev["best"]["actions_per_hour"])
        kw["final_actions"] = tuple(ev["final"]["actions_per_hour"])
    return TrialRecord(trial, status, error or "", **kw)


@dataclass(frozen=True)
class PointResult:
    """One grid point over its seeds (validated figures from the finished trials only)."""

    point: tuple[tuple[str, str], ...]
    records: tuple[TrialRecord, ...]

    def _done(self) -> list[TrialRecord]:
        return [r for r in self.records if r.status == "done"]

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.records)

    def summary(self, field: str) -> Summary | None:
        values = [getattr(r, field) for r in self._done() if getattr(r, field) is not None]
        return summarize(values) if values else None

    def actions(self, field: str) -> list[float]:
        per_trial = [getattr(r, field) for r in self._done()]
        if not per_trial:
            return []
        return [sum(a[i] for a in per_trial) / len(per_trial) for i in range(len(per_trial[0]))]


def aggregate(records: Sequence[TrialRecord]) -> list[PointResult]:
    groups: dict[tuple[tuple[str, str], ...], list[TrialRecord]] = {}
    for r in records:
        groups.setdefault(r.trial.point, []).append(r)
    return [PointResult(p, tuple(rs)) for p, rs in groups.items()]


def _round(v: float | None, digits: int = 2) -> float | None:
    return None if v is None else round(v, digits)


def _stat(s: Summary | None, name: str, digits: int = 2) -> float | None:
    return None if s is None else round(getattr(s, name), digits)


def _total(actions: Sequence[float]) -> float | None:
    return round(sum(actions), 1) if actions else None


def trial_row(r: TrialRecord) -> dict[str, Any]:
    return {
        "trial": r.trial.name,
        **dict(r.trial.point),
        "seed": r.trial.seed,
        "status": r.status,
        "episodes": r.episodes,
        "best_episode": r.best_episode,
        "episodes_to_95": r.episodes_to_95,
        "best_throughput_per_hour": _round(r.best_throughput),
        "final_throughput_per_hour": _round(r.final_throughput),
        "best_actions_per_hour": _total(r.best_actions),
        "final_actions_per_hour": _total(r.final_actions),
        "wall_seconds": _round(r.wall_seconds, 1),
        "error": r.error,
    }


def point_row(p: PointResult) -> dict[str, Any]:
    best, final = p.summary("best_throughput"), p.summary("final_throughput")
    e95, at = p.summary("episodes_to_95"), p.summary("best_episode")
    return {
        **dict(p.point),
        "seeds": len(p.records),
        "done": p.count("done"),
        "failed": p.count("failed"),
        "stopped": p.count("stopped"),
        "best_mean": _stat(best, "mean"),
        "best_ci95": _stat(best, "ci95"),
        "final_mean": _stat(final, "mean"),
        "final_ci95": _stat(final, "ci95"),
        "best_actions_per_hour": _total(p.actions("best_actions")),
        "final_actions_per_hour": _total(p.actions("final_actions")),
        "episodes_to_95": _stat(e95, "mean", 1),
        "best_episode": _stat(at, "mean", 1),
        "errors": "; ".join(f"{r.trial.name}: {r.error}" for r in p.records if r.error),
    }


def to_csv(rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return buf.getvalue()


def _pm(s: Summary | None) -> str:
    return "–" if s is None else f"{s.mean:.1f} ± {s.ci95:.1f}"


def _mean_cell(s: Summary | None) -> str:
    return "–" if s is None else f"{s.mean:.0f}"


def _per_loader(actions: Sequence[float]) -> str:
    return " + ".join(f"{a:.0f}" for a in actions) if actions else "–"


# Columns of the markdown table after the grid keys.
_MD_COLUMNS: tuple[tuple[str, Callable[[PointResult], str]], ...] = (
    ("seeds done", lambda p: f"{p.count('done')}/{len(p.records)}"),
    ("best (parts/h)", lambda p: _pm(p.summary("best_throughput"))),
    ("final (parts/h)", lambda p: _pm(p.summary("final_throughput"))),
    ("actions/h (best)", lambda p: _per_loader(p.actions("best_actions"))),
    ("actions/h (final)", lambda p: _per_loader(p.actions("final_actions"))),
    ("episodes to 95%", lambda p: _mean_cell(p.summary("episodes_to_95"))),
    ("best saved at", lambda p: _mean_cell(p.summary("best_episode"))),
)


def results_markdown(name: str, points: Sequence[PointResult], validation: Validation) -> str:
    records = [r for p in points for r in p.records]
    counts = [
        (s, sum(r.status == s for r in records)) for s in ("done", "failed", "stopped", "not run")
    ]
    keys = [k for k, _ in points[0].point] if points and points[0].point else ["grid point"]
    header = [*keys, *(title for title, _ in _MD_COLUMNS)]
    lines = [
        f"# Sweep {name}",
        "",
        f"{len(records)} trials: {', '.join(f'{n} {s}' for s, n in counts if n)}. Validation: "
        f"{validation.episodes} greedy episodes of {validation.hours:g} h (seeds "
        f"{validation.seed}, ...); mean ± 95% CI over the seeds of each grid point. Episodes "
        "to 95%: first episode whose moving average (training.best_window) reached 95% of "
        "its best.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for p in points:
        cells = [v for _, v in p.point] or ["all"]
        cells += [cell(p) for _, cell in _MD_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    failed = [r for r in records if r.status == "failed"]
    if failed:
        lines += ["", "Failed trials (`--resume` runs them again):", ""]
        lines += [
            f"- `{r.trial.name}`: {r.error} (traceback: {TUNE_DIR}/{r.trial.name}/error.txt)"
            for r in failed
        ]
    stopped = [r for r in records if r.status == "stopped"]
    if stopped:
        lines += ["", "Stopped early by ASHA:", ""]
        lines += [f"- `{r.trial.name}` after {r.episodes} episodes" for r in stopped]
    return "\n".join(lines) + "\n"


def write_results(root: Path, records: Sequence[TrialRecord], validation: Validation) -> str:
    """trials.csv, results.csv and results.md; returns the markdown."""
    from gantry_sb3.learning.rundir import atomic_write_text

    points = aggregate(records)
    md = results_markdown(root.name, points, validation)
    atomic_write_text(root / "trials.csv", to_csv([trial_row(r) for r in records]))
    atomic_write_text(root / "results.csv", to_csv([point_row(p) for p in points]))
    atomic_write_text(root / "results.md", md)
    return md
