"""One trial of a sweep: an ordinary training, then a greedy, masked validation of its best and
final models (it runs in a Ray worker). Also the names of a sweep directory's files::

    runs/<sweep>/
        sweep.json                the trials (grid values, seeds, resolved configs), validation
        <trial>/                  a run directory as `train` writes it, plus
        <trial>/evaluation.json   validation of the best and the final models
        <trial>/stopped.json      only if ASHA stopped the trial early
        trials.csv                one row per trial
        results.csv, results.md   one row per grid point, aggregated over the seeds
        .tune/                    Ray Tune's own logs (tracebacks of failed trials)
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from gantry_sb3.config.run import RunConfig
    from gantry_sb3.learning.rundir import RunDirectory

EVALUATION_FILE = "evaluation.json"
STOPPED_FILE = "stopped.json"
SWEEP_FILE = "sweep.json"
TUNE_DIR = ".tune"
# Tune's metric: the moving average "best" is chosen by, steadier than single episodes.
TUNE_METRIC = "moving_average"
# Test hook: the trial of this name crashes in its first training step (tests/test_sweep.py).
FAULT_ENV = "GANTRY_SB3_SWEEP_FAULT"


@dataclass(frozen=True)
class Validation:
    """How each trial's best and final models are validated (greedy, masked)."""

    episodes: int = 20
    hours: float = 2.0
    seed: int = 10_000  # as `evaluate`: episode seeds apart from training's


Report = Callable[[dict[str, float]], None]
Fault = Callable[[int, int], None]


def _trained(run: RunDirectory, cfg: RunConfig) -> bool:
    if not run.state_path.is_file():
        return False
    state = run.read_state()
    indices = run.agent_indices()
    return (
        not state.get("interrupted", True)
        and int(state.get("episode", 0)) >= cfg.training.episodes
        and bool(indices)
        and all(run.model_path(i, "final").is_file() for i in indices)
    )


def _train(cfg: RunConfig, run: RunDirectory, report: Report | None, fault: Fault | None) -> None:
    from collections import deque

    from gantry_sb3.learning.rundir import read_metrics
    from gantry_sb3.learning.trainer import Trainer

    resume = run.state_path.is_file()  # an interrupted trial goes on from its checkpoint
    recent: deque[float] = deque(maxlen=cfg.training.best_window)
    if resume:
        done = int(run.read_state().get("episode", 0))
        recent.extend(
            r["throughput_per_hour"] for r in read_metrics(run.metrics_path) if r["episode"] <= done
        )
    else:
        run.create(overwrite=True)  # leftovers of a trial that died before its first checkpoint

    def on_episode(e: int, row: dict[str, Any]) -> None:
        recent.append(float(row["throughput_per_hour"]))
        if report is not None:
            report(
                {
                    "episode": e,
                    "throughput_per_hour": recent[-1],
                    TUNE_METRIC: sum(recent) / len(recent),
                }
            )

    Trainer(cfg, run, resume=resume, on_episode=on_episode, fault=fault).run()


def run_trial(
    cfg: RunConfig,
    root: Path,
    validation: Validation,
    *,
    report: Report | None = None,
    fault: Fault | None = None,
) -> dict[str, Any]:
    """Train (or finish training) one run, validate its best and final models, save the JSON."""
    import torch

    from gantry_sb3.learning.evaluation import evaluate_agents, load_agent
    from gantry_sb3.learning.rundir import RunDirectory, atomic_write_text

    torch.set_num_threads(1)  # trials run side by side, one core each
    run = RunDirectory(root)
    if not _trained(run, cfg):
        _train(cfg, run, report, fault)
    out: dict[str, Any] = asdict(validation)
    for which in ("best", "final"):
        paths = [run.model_path(i, which) for i in run.agent_indices()]
        ev = evaluate_agents(
            [load_agent(p) for p in paths],
            cfg.line,
            cfg.env,
            cfg.training.sarl,
            episodes=validation.episodes,
            hours=validation.hours,
            seed=validation.seed,
        )
        out[which] = {"models": [str(p) for p in paths], **ev.as_dict()}
    atomic_write_text(run.root / EVALUATION_FILE, json.dumps(out, indent=2))
    return out


def injected_fault(name: str) -> Fault | None:
    """The test hook: a fault in the first training step of the trial ``FAULT_ENV`` names."""
    if os.environ.get(FAULT_ENV) != name:
        return None

    def fault(agent: int, step: int) -> None:
        raise RuntimeError(f"fault injected by {FAULT_ENV}")

    return fault


def trial_status(run_dir: Path) -> str | None:
    """done or stopped (both final), or None: still to run."""
    if (run_dir / EVALUATION_FILE).is_file():
        return "done"
    if (run_dir / STOPPED_FILE).is_file():
        return "stopped"
    return None
