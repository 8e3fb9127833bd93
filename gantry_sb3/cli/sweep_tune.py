"""Running a sweep's trials as one Ray Tune experiment, locally or on a cluster.

Resuming is our own bookkeeping, not Tune's experiment restore: ``--resume`` skips trials that
are validated or were stopped by ASHA, continues interrupted ones from their last checkpoint and
runs failed and unstarted ones again. Ray is an optional dependency (``pip install
'gantry-sb3[ray]'``), imported only when a sweep runs.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import typer

from gantry_sb3.cli.sweep_results import TrialRecord, read_record, write_results
from gantry_sb3.cli.sweep_trial import (
    STOPPED_FILE,
    SWEEP_FILE,
    TUNE_DIR,
    TUNE_METRIC,
    Validation,
    injected_fault,
    run_trial,
    trial_status,
)
from gantry_sb3.config.files import ConfigError
from gantry_sb3.config.grid import Trial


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
        fault=injected_fault(params["trial"]),
    )


def _tune_api() -> tuple[Any, Any, Any]:
    """report, RunConfig and FailureConfig: in ray.tune since Ray 2.41, in ray.train before."""
    from ray import tune

    if hasattr(tune, "report") and hasattr(tune, "RunConfig"):
        return tune.report, tune.RunConfig, tune.FailureConfig
    from ray import train

    return train.report, train.RunConfig, train.FailureConfig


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
