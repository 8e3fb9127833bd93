"""Sweeps over seeds, hyperparameters and lines on Ray Tune (``gantry-sb3 sweep``).

A sweep is a grid: every combination of the ``--grid`` values, each trained with ``--seeds``
seeds. A trial is one ordinary training (:class:`~gantry_sb3.learning.trainer.Trainer`)
followed by a greedy, masked validation of its best and final models::

    runs/<sweep>/
        sweep.json                the trials (grid values, seeds, resolved configs), validation
        <trial>/                  a run directory as `train` writes it, plus
        <trial>/evaluation.json   validation of the best and the final models
        <trial>/stopped.json      only if ASHA stopped the trial early
        trials.csv                one row per trial
        results.csv, results.md   one row per grid point, aggregated over the seeds
        .tune/                    Ray Tune's own logs (tracebacks of failed trials)

Resuming is our own bookkeeping, not Tune's experiment restore: ``--resume`` skips trials that
are validated or were stopped by ASHA, continues interrupted ones from their last checkpoint and
runs failed and unstarted ones again.

Ray is an optional dependency (``pip install 'gantry-sb3[ray]'``), imported only when a sweep
runs; the CLI imports this module at start-up.
"""

from __future__ import annotations

import copy
import csv
import importlib.util
import io
import json
import logging
import os
import re
import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
import yaml

from gantry_sb3.config.files import ConfigError
from gantry_sb3.sim.stats import Summary, summarize

if TYPE_CHECKING:
    from gantry_sb3.config.run import RunConfig
    from gantry_sb3.learning.rundir import RunDirectory

SECTIONS = ("line", "env", "agent", "training")
PRESET_KEY = "line.preset"  # grid key that switches the base preset
EVALUATION_FILE = "evaluation.json"
STOPPED_FILE = "stopped.json"
SWEEP_FILE = "sweep.json"
TUNE_DIR = ".tune"
# Tune's metric: the moving average "best" is chosen by, steadier than single episodes.
TUNE_METRIC = "moving_average"
# Test hook: the trial of this name crashes in its first training step (tests/test_sweep.py).
FAULT_ENV = "GANTRY_SB3_SWEEP_FAULT"


# ---- the grid ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class GridAxis:
    """One ``--grid KEY=V1,V2`` option."""

    key: str  # as given, e.g. "rewards.function"
    path: tuple[str, ...]  # into the config, e.g. ("env", "rewards", "function")
    labels: tuple[str, ...]  # the values as typed, for names and tables
    values: tuple[Any, ...]  # the values parsed as YAML scalars


_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def parse_scalar(text: str) -> Any:
    """A YAML scalar; also ``1e-3`` as a float (PyYAML's YAML 1.1 reads it as a string)."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"grid value {text!r} is not valid YAML") from exc
    if isinstance(value, str) and _FLOAT.match(value):
        return float(value)
    return value


def split_values(text: str) -> list[str]:
    """Split at commas outside brackets, so ``[64,64],[32,32]`` gives two lists."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i].strip())
            start = i + 1
    parts.append(text[start:].strip())
    return parts


def _section_fields() -> dict[str, set[str]]:
    from gantry_sb3.config.env import EnvConfig
    from gantry_sb3.config.line import LineConfig
    from gantry_sb3.config.run import AgentConfig, TrainingConfig

    models = {
        "line": LineConfig,
        "env": EnvConfig,
        "agent": AgentConfig,
        "training": TrainingConfig,
    }
    return {name: set(model.model_fields) for name, model in models.items()}


def resolve_key(key: str) -> tuple[str, ...]:
    """``agent.learning_rate`` as is; ``rewards.function`` into the one section that has it."""
    parts = tuple(key.split("."))
    if not all(parts):
        raise ConfigError(f"grid key {key!r}: empty part")
    if parts[0] in SECTIONS:
        if len(parts) < 2:
            raise ConfigError(f"grid key {key!r}: name a field of the {parts[0]} section")
        return parts
    owners = [s for s, fields in _section_fields().items() if parts[0] in fields]
    if len(owners) != 1:
        why = f"in {' and '.join(owners)}" if owners else "in no section"
        raise ConfigError(
            f"grid key {key!r}: {parts[0]} is {why}; write it as SECTION.{key} "
            f"(sections {', '.join(SECTIONS)})"
        )
    return (owners[0], *parts)


def parse_axis(spec: str) -> GridAxis:
    key, sep, text = spec.partition("=")
    key = key.strip()
    if not sep or not key or not text.strip():
        raise ConfigError(f"--grid {spec!r}: expected KEY=VALUE[,VALUE...]")
    labels = split_values(text)
    if not all(labels):
        raise ConfigError(f"--grid {spec!r}: empty value")
    if len(set(labels)) != len(labels):
        raise ConfigError(f"--grid {spec!r}: a value is repeated")
    if key == PRESET_KEY:
        return GridAxis(key, (), tuple(labels), tuple(labels))
    path = resolve_key(key)
    if path == ("training", "seed"):
        raise ConfigError("--grid training.seed: the seeds come from --seeds")
    return GridAxis(key, path, tuple(labels), tuple(parse_scalar(v) for v in labels))


def parse_grid(specs: Sequence[str]) -> list[GridAxis]:
    axes = [parse_axis(s) for s in specs]
    paths = [a.path or ("preset",) for a in axes]
    for i, p in enumerate(paths):
        for q in paths[:i]:
            if p[: len(q)] == q or q[: len(p)] == p:
                raise ConfigError(f"--grid {'.'.join(p)} overlaps another --grid key")
    return axes


# ---- the trials -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trial:
    name: str  # also its run directory's name
    point: tuple[tuple[str, str], ...]  # (key, value label) of every grid axis
    seed: int
    config: RunConfig


def _deep_set(section: dict[str, Any], path: Sequence[str], value: Any, key: str) -> None:
    node = section
    for part in path[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"grid key {key!r}: {part} is not a mapping in the base config")
        node = child
    node[path[-1]] = value


def trial_config(
    preset: str | None,
    config: Path | None,
    point: Sequence[tuple[GridAxis, int]],
    seed_offset: int,
    episodes: int | None,
) -> RunConfig:
    """The base config with one grid point's values (nested keys merged, not replaced)."""
    from gantry_sb3.config.files import load_raw
    from gantry_sb3.config.run import load_run_config

    for axis, i in point:
        if axis.key == PRESET_KEY:
            preset, config = str(axis.values[i]), None
    raw, origin = load_raw(preset, config)
    sections: dict[str, dict[str, Any]] = {}
    for axis, i in point:
        if axis.key == PRESET_KEY:
            continue
        name = axis.path[0]
        if name not in sections:
            base = raw.get(name) or {}
            if not isinstance(base, dict):
                raise ConfigError(f"{origin}: {name}: expected a mapping")
            sections[name] = copy.deepcopy(base)
        _deep_set(sections[name], axis.path[1:], axis.values[i], axis.key)
    training = sections.setdefault("training", copy.deepcopy(raw.get("training") or {}))
    if episodes is not None:
        training["episodes"] = episodes
    cfg = load_run_config(preset, config, sections)
    seed = cfg.training.seed + seed_offset
    return cfg.model_copy(update={"training": cfg.training.model_copy(update={"seed": seed})})


def _safe(text: str) -> str:
    """A directory name: brackets and quotes dropped, other odd characters as '-'."""
    text = re.sub(r"[\[\]{}'\" ]", "", text)
    return re.sub(r"[^A-Za-z0-9._=+-]+", "-", text).strip("-")


def build_trials(
    preset: str | None,
    config: Path | None,
    axes: Sequence[GridAxis],
    *,
    seeds: int,
    episodes: int | None = None,
) -> list[Trial]:
    """Every grid point times every seed, validated now: a bad value fails before any training."""
    if preset is not None and config is not None:
        raise ConfigError("give either --preset or --config, not both")
    if config is not None and any(a.key == PRESET_KEY for a in axes):
        raise ConfigError(f"--grid {PRESET_KEY} switches the base preset; use it with --preset")
    if episodes is not None and any(a.path == ("training", "episodes") for a in axes):
        raise ConfigError("give --episodes or --grid training.episodes, not both")
    points: list[list[tuple[GridAxis, int]]] = [[]]
    for axis in axes:
        points = [[*p, (axis, i)] for p in points for i in range(len(axis.values))]
    trials = []
    for point in points:
        varying = [f"{a.key}={a.labels[i]}" for a, i in point if len(a.values) > 1]
        base = trial_config(preset, config, point, 0, episodes)  # load and validate once
        for k in range(seeds):
            seed = base.training.seed + k
            cfg = base.model_copy(
                update={"training": base.training.model_copy(update={"seed": seed})}
            )
            name = _safe("_".join([*varying, f"s{cfg.training.seed}"]))
            labels = tuple((a.key, a.labels[i]) for a, i in point)
            trials.append(Trial(name, labels, cfg.training.seed, cfg))
    names = [t.name for t in trials]
    if len(set(names)) != len(names):
        raise ConfigError("two grid points give the same trial name; use plainer values")
    return trials


# ---- one trial (runs in a Ray worker) ---------------------------------------------------------
@dataclass(frozen=True)
class Validation:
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


def _injected_fault(name: str) -> Fault | None:
    if os.environ.get(FAULT_ENV) != name:
        return None

    def fault(agent: int, step: int) -> None:
        raise RuntimeError(f"fault injected by {FAULT_ENV}")

    return fault


def _tune_trial(params: dict[str, Any], trials: dict[str, dict[str, Any]]) -> None:
    """The Tune trainable: ``params["trial"]`` names one of ``trials``."""
    from gantry_sb3.config.run import RunConfig

    report, _, _ = _tune_api()
    spec = trials[params["trial"]]
    run_trial(
        RunConfig.model_validate(spec["config"]),
        Path(spec["run_dir"]),
        Validation(**spec["validation"]),
        report=report,
        fault=_injected_fault(params["trial"]),
    )


def _tune_api() -> tuple[Any, Any, Any]:
    """report, RunConfig and FailureConfig: in ray.tune since Ray 2.41, in ray.train before."""
    from ray import tune

    if hasattr(tune, "report") and hasattr(tune, "RunConfig"):
        return tune.report, tune.RunConfig, tune.FailureConfig
    from ray import train

    return train.report, train.RunConfig, train.FailureConfig


# ---- the sweep (driver) -----------------------------------------------------------------------
@dataclass(frozen=True)
class Cluster:
    """Where and how many trials run."""

    address: str | None = None  # None: a local Ray runtime sized to this machine
    trials_parallel: int | None = None  # None: as many as the CPUs allow
    cpus_per_trial: float = 1.0
    asha: bool = False


def _definition(trials: Sequence[Trial], validation: Validation) -> dict[str, Any]:
    return {
        "validation": asdict(validation),
        "trials": [
            {
                "name": t.name,
                "point": [list(kv) for kv in t.point],
                "seed": t.seed,
                "config": t.config.model_dump(mode="json"),
            }
            for t in trials
        ],
    }


def prepare_sweep(
    root: Path, trials: Sequence[Trial], validation: Validation, resume: bool
) -> None:
    """A new sweep writes sweep.json; ``--resume`` must describe the same trials."""
    from gantry_sb3.learning.rundir import atomic_write_text

    definition = _definition(trials, validation)
    saved = root / SWEEP_FILE
    if resume:
        if not saved.is_file():
            raise ConfigError(f"{root} has no {SWEEP_FILE} to resume; drop --resume to start it")
        if json.loads(saved.read_text()) != definition:
            raise ConfigError(
                f"{root} was started with other trials or validation settings; "
                "give the same options to --resume it, or another --name"
            )
        return
    # A sweep.json alone means nothing ran (say, Ray did not start): start afresh.
    if root.exists() and any(p.name != SWEEP_FILE for p in root.iterdir()):
        raise ConfigError(f"sweep directory {root} exists; --resume it or choose another --name")
    atomic_write_text(saved, json.dumps(definition, indent=1))


def trial_status(run_dir: Path) -> str | None:
    """done or stopped (both final), or None: still to run."""
    if (run_dir / EVALUATION_FILE).is_file():
        return "done"
    if (run_dir / STOPPED_FILE).is_file():
        return "stopped"
    return None


def _one_line(error: BaseException) -> str:
    """The innermost ``Type: message`` line of a (remote) traceback."""
    lines = [ln.strip() for ln in str(error).splitlines() if ln.strip()]
    return lines[-1] if lines else type(error).__name__


def _trial_name(trial: Any) -> str:
    return str(trial.config["trial"])


def local_cpus() -> int:
    """CPUs this process may use (a container's share, not the host's)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _init_ray(cluster: Cluster) -> None:
    import ray

    quiet = {"logging_level": logging.WARNING, "log_to_driver": False}
    try:
        if cluster.address is not None:
            ray.init(address=cluster.address, **quiet)
        else:
            # "local": a new runtime even where `ray start` left a cluster to join
            ray.init(address="local", num_cpus=local_cpus(), include_dashboard=False, **quiet)
    except Exception as exc:  # Ray raises many kinds (connection, auth, resources)
        where = f"join the Ray cluster at {cluster.address}" if cluster.address else "start Ray"
        raise ConfigError(f"cannot {where}: {_one_line(exc)}") from exc


def _progress(echo: Callable[[str], None], episodes: dict[str, int]) -> Any:
    from ray import tune

    class Progress(tune.Callback):
        """One line per finished trial, as Tune reports it."""

        def __init__(self) -> None:
            self.finished = 0
            self.total = len(episodes)

        def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            self.finished += 1
            name = _trial_name(trial)
            reached = int((trial.last_result or {}).get("episode", 0))
            what = "finished" if reached >= episodes[name] else f"stopped at episode {reached}"
            echo(f"[{self.finished}/{self.total}] {name} {what}")

        def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            self.finished += 1
            echo(f"[{self.finished}/{self.total}] {_trial_name(trial)} FAILED")

    return Progress()


@contextmanager
def _environ(**values: str) -> Iterator[None]:
    """Environment variables set for the duration of the block."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _tuner(
    trials: Sequence[Trial],
    specs: dict[str, dict[str, Any]],
    root: Path,
    scheduler: Any,
    cluster: Cluster,
    echo: Callable[[str], None],
) -> Any:
    from ray import tune

    _, RunConfig, FailureConfig = _tune_api()
    return tune.Tuner(
        tune.with_resources(
            tune.with_parameters(_tune_trial, trials=specs), {"cpu": cluster.cpus_per_trial}
        ),
        param_space={"trial": tune.grid_search([t.name for t in trials])},
        tune_config=tune.TuneConfig(
            metric=TUNE_METRIC,
            mode="max",
            scheduler=scheduler,
            max_concurrent_trials=cluster.trials_parallel,
            trial_name_creator=_trial_name,
            trial_dirname_creator=_trial_name,
        ),
        run_config=RunConfig(
            name=TUNE_DIR,
            storage_path=str(root),
            failure_config=FailureConfig(max_failures=0),
            verbose=0,
            callbacks=[_progress(echo, {t.name: t.config.training.episodes for t in trials})],
        ),
    )


def _run_on_tune(
    trials: Sequence[Trial],
    root: Path,
    validation: Validation,
    cluster: Cluster,
    echo: Callable[[str], None],
) -> dict[str, str]:
    """Run the trials as one Tune experiment; the one-line error of each failed trial."""
    import ray
    from ray.tune.schedulers import ASHAScheduler

    from gantry_sb3.learning.rundir import atomic_write_text

    root = root.resolve()  # Ray workers do not share our working directory
    specs = {
        t.name: {
            "config": t.config.model_dump(mode="json"),
            "run_dir": str(root / t.name),
            "validation": asdict(validation),
        }
        for t in trials
    }
    scheduler = None
    if cluster.asha:
        max_t = max(t.config.training.episodes for t in trials)
        window = max(t.config.training.best_window for t in trials)
        scheduler = ASHAScheduler(
            time_attr="episode",
            max_t=max_t,
            grace_period=min(max_t, max(window, max_t // 10)),
            stop_last_trials=False,  # a trial that reaches max_t must still validate
        )
    shutil.rmtree(root / TUNE_DIR, ignore_errors=True)  # logs of an earlier attempt
    started = not ray.is_initialized()
    if started:
        _init_ray(cluster)
    # Ctrl-C raises KeyboardInterrupt in fit() instead of Tune's own experiment-restore path;
    # Tune's legacy reporter at verbose=0 prints nothing (our callback reports the trials).
    try:
        with _environ(TUNE_DISABLE_SIGINT_HANDLER="1", RAY_AIR_NEW_OUTPUT="0"):
            results = _tuner(trials, specs, root, scheduler, cluster, echo).fit()
    finally:
        if started:
            ray.shutdown()
    failures = {}
    for result in results:
        name = Path(result.path).name
        if result.error is not None:
            failures[name] = _one_line(result.error)
        elif cluster.asha and trial_status(root / name) is None:
            # Finished without validation: the scheduler stopped it.
            episode = int((result.metrics or {}).get("episode", 0))
            stopped = {"stopped_by": "ASHA", "episode": episode}
            atomic_write_text(root / name / STOPPED_FILE, json.dumps(stopped))
    return failures


# ---- results ----------------------------------------------------------------------------------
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


def run_sweep(
    trials: Sequence[Trial],
    root: Path,
    validation: Validation,
    cluster: Cluster,
    *,
    resume: bool = False,
    echo: Callable[[str], None] = typer.echo,
) -> list[TrialRecord]:
    """Run the trials still to run, then write and print the tables."""
    if cluster.address is None and cluster.cpus_per_trial > local_cpus():
        # Tune would wait forever for a trial that never fits this machine.
        raise ConfigError(
            f"--cpus-per-trial {cluster.cpus_per_trial:g} but this machine has {local_cpus()} CPUs"
        )
    prepare_sweep(root, trials, validation, resume)
    pending = [t for t in trials if trial_status(root / t.name) is None]
    if resume:
        echo(f"{len(trials) - len(pending)} of {len(trials)} trials finished already")
    failures: dict[str, str] = {}
    if pending:
        where = cluster.address or "a local Ray runtime"
        echo(f"sweep {root}: {len(pending)} trial(s) on {where}")
        failures = _run_on_tune(pending, root, validation, cluster, echo)
    records = [read_record(t, root, failures.get(t.name)) for t in trials]
    echo(write_results(root, records, validation).rstrip())
    return records


# ---- the command ------------------------------------------------------------------------------
# Own option types: cli.py imports this module, so importing cli here would be circular.
PresetOpt = Annotated[
    str | None, typer.Option("--preset", "-p", help="base preset (see `presets`)")
]
ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="base YAML config file")]


def sweep_command(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    seeds: Annotated[
        int, typer.Option(min=1, help="seeds per grid point: the config's seed, seed+1, ...")
    ] = 8,
    grid: Annotated[
        list[str] | None,
        typer.Option(
            "--grid",
            help="KEY=V1,V2,... (repeatable; values as YAML), e.g. agent.learning_rate=1e-3,5e-4 "
            "or line.preset=exp1-all-stations,exp2-restricted",
        ),
    ] = None,
    trials_parallel: Annotated[
        int | None, typer.Option(min=1, help="trials at once (default: as many as the CPUs allow)")
    ] = None,
    address: Annotated[
        str | None,
        typer.Option(
            help="join a Ray cluster: auto, HOST:6379 or ray://HOST:10001 (default: a local runtime)"
        ),
    ] = None,
    cpus_per_trial: Annotated[
        float, typer.Option(min=0.01, help="CPUs Ray reserves per trial")
    ] = 1.0,
    name: Annotated[
        str | None, typer.Option(help="sweep directory (default: <base>-sweep)")
    ] = None,
    episodes: Annotated[
        int | None, typer.Option(min=1, help="training episodes per trial (default: the config's)")
    ] = None,
    val_episodes: Annotated[int, typer.Option(min=1, help="validation episodes per model")] = 20,
    val_hours: Annotated[float, typer.Option(min=0.001, help="hours per validation episode")] = 2.0,
    asha: Annotated[
        bool, typer.Option("--asha", help="stop poor trials early (ASHA on the moving average)")
    ] = False,
    resume: Annotated[
        bool, typer.Option("--resume", help="go on with an interrupted sweep of the same options")
    ] = False,
    out: Annotated[Path, typer.Option(help="parent directory of the sweep")] = Path("runs"),
) -> None:
    """Train and validate a grid of configs x seeds on Ray Tune; a table per grid point."""
    from gantry_sb3.cli.app import fail  # here: cli.py imports this module

    if importlib.util.find_spec("ray") is None:
        fail("the sweep command needs Ray Tune: pip install 'gantry-sb3[ray]'")
    validation = Validation(episodes=val_episodes, hours=val_hours)
    cluster = Cluster(address, trials_parallel, cpus_per_trial, asha)
    try:
        trials = build_trials(
            preset, config, parse_grid(grid or []), seeds=seeds, episodes=episodes
        )
        base = preset or (config.stem if config is not None else "exp2-restricted")
        root = out / (name or f"{base}-sweep")
        records = run_sweep(trials, root, validation, cluster, resume=resume)
    except ConfigError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        typer.echo(
            "interrupted: rerun the same command with --resume (validated trials are kept, "
            "the others go on from their last checkpoint)",
            err=True,
        )
        raise typer.Exit(130) from None
    failed = sum(r.status == "failed" for r in records)
    if failed:
        fail(f"{failed} trial(s) failed (see {root / 'results.md'}); --resume reruns them", code=1)
