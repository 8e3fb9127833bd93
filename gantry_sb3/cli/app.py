"""The ``gantry-sb3`` command line."""

from __future__ import annotations

import json
import math
import sys
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer

from gantry_sb3.config.files import ConfigError

if TYPE_CHECKING:  # the CLI imports heavy modules lazily, inside the commands
    from gantry_sb3.config.run import RunConfig
    from gantry_sb3.learning.rundir import RunDirectory
    from gantry_sb3.sim import LineConfig

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    help="Cooperative multi-agent RL for gantry loaders in production lines, on Stable-Baselines3.",
)


def fail(message: str, code: int = 2) -> NoReturn:
    """A one-line error on stderr and a non-zero exit, instead of a traceback."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


PresetOpt = Annotated[
    str | None, typer.Option("--preset", "-p", help="preset name (see `presets`)")
]
ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="YAML config file")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON object")]


def _line_config(preset: str | None, config: Path | None) -> LineConfig:
    """The line of a preset or file, validated with the file's other sections, as `train` does."""
    from gantry_sb3.config.run import load_run_config

    try:
        return load_run_config(preset, config).line
    except ConfigError as exc:
        fail(str(exc))


def _check_hours(hours: float) -> None:
    if not math.isfinite(hours):
        fail(f"--hours must be a finite number of hours, got {hours}")


def _check_seed(seed: int) -> None:
    if seed < 0:  # numpy's seed sequences take no negative entropy
        fail(f"--seed must be 0 or more, got {seed}")


class Policy(str, Enum):
    fifo = "fifo"
    heuristic = "heuristic"
    random = "random"


@app.command()
def presets() -> None:
    """List the shipped presets."""
    from gantry_sb3.config.files import preset_description, preset_names

    for name in preset_names():
        typer.echo(f"{name:32s} {preset_description(name)}")


@app.command()
def simulate(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    policy: Annotated[Policy, typer.Option(help="controller for every loader")] = Policy.fifo,
    hours: Annotated[float, typer.Option(min=0.001, help="simulated hours per episode")] = 2.0,
    episodes: Annotated[int, typer.Option(min=1)] = 10,
    seed: int = 0,
    json_out: JsonOpt = False,
) -> None:
    """Run a hand-written controller on a line and report throughput."""
    from gantry_sb3.sim import FifoController, HeuristicController, Line, RandomController
    from gantry_sb3.sim.stats import summarize

    _check_hours(hours)
    _check_seed(seed)
    cfg = _line_config(preset, config)
    line = Line(cfg, seed=seed)
    results = []
    for ep in range(episodes):
        line.reset(seed + ep)
        controller = {
            Policy.fifo: FifoController,
            Policy.heuristic: HeuristicController,
            Policy.random: lambda: RandomController(seed + ep),  # noqa: B023 - built right here
        }[policy]()
        results.append(line.run(controller, until=hours * 3600.0))
    tput = summarize([r.throughput_per_hour for r in results])
    finished = summarize([float(r.finished) for r in results])
    per_loader = [
        summarize([r.actions_per_hour[i] for r in results]).mean for i in range(line.n_loaders)
    ]
    if json_out:
        out = {
            "policy": policy.value,
            "episodes": episodes,
            "hours": hours,
            "seed": seed,
            "throughput_per_hour": tput.as_dict(),
            "finished": finished.as_dict(),
            "actions_per_hour": per_loader,
            "destroyed": sum(r.destroyed for r in results) / episodes,
            "invalid_per_episode": [
                sum(r.invalid[i] for r in results) / episodes for i in range(line.n_loaders)
            ],
            "blocked_seconds_per_episode": [
                sum(r.blocked_time[i] for r in results) / episodes for i in range(line.n_loaders)
            ],
        }
        typer.echo(json.dumps(out))
        return
    typer.echo(
        f"policy {policy.value}, {episodes} episode(s) of {hours:g} h, seeds {seed}..{seed + episodes - 1}"
    )
    typer.echo(f"throughput/h   {tput}")
    typer.echo(f"finished parts {finished}")
    for i, a in enumerate(per_loader):
        typer.echo(f"loader {i + 1}: {a:.0f} actions/h")


@app.command()
def bound(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    hours: Annotated[float, typer.Option(help="episode length the bound is for")] = 2.0,
    json_out: JsonOpt = False,
) -> None:
    """Upper bound on the parts any controller can finish in an episode; each term, see docs/bound.md."""
    import math

    from gantry_sb3.sim.bound import throughput_bound

    if not (math.isfinite(hours) and hours > 0):
        fail(f"--hours must be a positive finite number of hours, got {hours}")
    cfg = _line_config(preset, config)
    b = throughput_bound(cfg, hours * 3600.0)
    if json_out:
        typer.echo(json.dumps({"hours": hours, **b.as_dict()}))
        return
    typer.echo(
        f"upper bound: {b.per_hour:.1f} parts/h, at most {b.max_finished} parts in {hours:g} h, "
        f"for every controller in every episode (binding: {b.binding})"
    )
    first = b.first_delivery_seconds
    typer.echo(
        f"no part can be finished before {first:.2f} s; long-run rate {b.long_run_per_hour:.1f}/h"
        if math.isfinite(first)
        else "no route from Conveyor_In to Conveyor_Out: nothing can be finished"
    )
    typer.echo(f"  {'term':32s} {'parts':>6s} {'/h':>8s}")
    for t in b.terms:
        mark = "*" if t.name == b.binding else " "
        typer.echo(f"{mark} {t.name:32s} {t.max_finished:6d} {t.per_hour:8.1f}  {t.note}")


@app.command()
def generate(
    seed: Annotated[int, typer.Option(help="the line is a function of the seed and the options")],
    loaders: Annotated[int | None, typer.Option(help="1-4 loaders (default: drawn)")] = None,
    steps: Annotated[int | None, typer.Option(help="2-5 work steps (default: drawn)")] = None,
    stochastic: Annotated[
        bool | None,
        typer.Option(
            "--stochastic/--deterministic", help="uniform arrivals and processing, or fixed"
        ),
    ] = None,
    failures: Annotated[bool | None, typer.Option("--failures/--no-failures")] = None,
    overlap: Annotated[
        bool | None,
        typer.Option("--overlap/--disjoint", help="neighbours share transfers, or only a step"),
    ] = None,
    overhead: Annotated[
        bool | None, typer.Option("--overhead/--no-overhead", help="a drive overhead or none")
    ] = None,
    arrival_load: Annotated[
        float | None,
        typer.Option(help="arrival rate / estimated capacity (default: drawn in 0.6-1.15)"),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="write the config file here")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="replace an existing --out")
    ] = False,
) -> None:
    """Draw a line from the seeded family and print (or write) it as a config file for `train -c`."""
    import yaml

    from gantry_sb3.sim.generator import describe, generate_line, line_file_mapping

    if seed < 0:
        fail(f"--seed must be 0 or more, got {seed}")
    if out is not None:
        if out.exists() and (out.is_dir() or not overwrite):
            fail(f"{out} exists; give another --out" + ("" if out.is_dir() else " or --overwrite"))
        if not out.parent.is_dir():
            fail(f"{out.parent} is not a directory")
    try:
        cfg = generate_line(
            seed,
            loaders=loaders,
            steps=steps,
            stochastic=stochastic,
            failures=failures,
            overlap=overlap,
            drive_overhead=overhead,
            arrival_load=arrival_load,
        )
    except ValueError as exc:
        fail(str(exc))
    text = yaml.safe_dump(
        line_file_mapping(cfg, f"generated line, seed {seed}: {describe(cfg)}"),
        sort_keys=False,
        default_flow_style=None,
        width=100,
    )
    if out is None:
        typer.echo(text, nl=False)
        return
    import os
    import tempfile

    tmp = None
    try:  # a temporary file renamed into place: a failed write leaves nothing behind
        fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, out)
    except OSError as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        fail(f"cannot write {out}: {exc.strerror or exc}")
    typer.echo(f"wrote {out}: {describe(cfg)}")


AGENT_PRESETS = {1: "sarl-1-loader", 2: "exp2-restricted", 3: "three-loaders-4x2"}
DEFAULT_EPISODES = 1200  # `train --agents N`: minutes on a laptop; ε reaches its floor by ~1000


def scale_budget(cfg: RunConfig, budget: float, episodes: int) -> RunConfig:
    """Scale the episode count, and the ε decay with it (ε reaches its floor at the same point)."""
    n = max(1, round(episodes * budget))
    agent = cfg.agent
    note = ""
    if agent.epsilon_decay is not None:
        decay = agent.epsilon_decay ** (1.0 / budget) if budget < 1 else agent.epsilon_decay
        agent = agent.model_copy(update={"epsilon_decay": min(decay, 0.999999)})
        note = f", ε decay {cfg.agent.epsilon_decay:g} -> {agent.epsilon_decay:.5f}"
    typer.echo(f"budget {budget:g}: {n} episodes instead of {episodes}{note}")
    return cfg.model_copy(
        update={"agent": agent, "training": cfg.training.model_copy(update={"episodes": n})}
    )


class Mode(str, Enum):
    threaded = "threaded"
    alternating = "alternating"


class Algo(str, Enum):
    dqn = "dqn"
    maskable_ppo = "maskable-ppo"
    sb3_dqn = "sb3-dqn"


@app.command()
def train(
    agents: Annotated[
        int | None, typer.Option(min=1, help="loaders; picks the default line for 1, 2 or 3")
    ] = None,
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    mode: Annotated[Mode | None, typer.Option(help="threaded (study) or alternating")] = None,
    episodes: Annotated[int | None, typer.Option(min=1, help="training episodes")] = None,
    budget: Annotated[
        float | None,
        typer.Option(
            min=0.0001, help="scale the config's episode count (e.g. 0.1 for a quick run)"
        ),
    ] = None,
    episode_minutes: Annotated[float | None, typer.Option(min=0.01)] = None,
    seed: int | None = None,
    run_dir: Annotated[
        Path | None, typer.Option(help="default: runs/<preset>-<mode>-s<seed>")
    ] = None,
    sarl: Annotated[
        bool, typer.Option("--sarl", help="single-agent reference on the global view")
    ] = False,
    algo: Annotated[Algo | None, typer.Option(help="learner of every agent")] = None,
    save_replay: Annotated[
        bool, typer.Option("--save-replay", help="also checkpoint replay buffers")
    ] = False,
    resume: Annotated[
        Path | None, typer.Option(help="continue a stopped run from its checkpoint")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="replace an existing run directory")
    ] = False,
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
) -> None:
    """Train one model per loader (independent learners) and write a run directory."""
    from gantry_sb3.config.run import load_run_config, run_config_from_file
    from gantry_sb3.learning.rundir import RunDirectory

    try:
        if resume is not None:
            given = {
                "--agents": agents is not None, "--preset": preset is not None,
                "--config": config is not None, "--mode": mode is not None,
                "--budget": budget is not None, "--episode-minutes": episode_minutes is not None,
                "--seed": seed is not None, "--run-dir": run_dir is not None, "--sarl": sarl,
                "--algo": algo is not None, "--save-replay": save_replay, "--overwrite": overwrite,
            }  # fmt: skip
            if any(given.values()):
                dropped = " ".join(k for k, v in given.items() if v)
                fail(
                    f"--resume takes the run's own config (only --episodes may change); drop {dropped}"
                )
            run = RunDirectory(resume)
            if not resume.is_dir():
                fail(f"{resume} is {'a file, not a directory' if resume.exists() else 'missing'}")
            if not run.config_path.is_file():
                fail(f"{resume} is not a run directory (no config.yaml)")
            cfg = run_config_from_file(run.config_path)
            # Checked whole here, before anything is written; the trainer checks it again.
            checkpoint = run.verify_checkpoint(1 if cfg.training.sarl else len(cfg.line.loaders))
            state = checkpoint.state if checkpoint is not None else {}
            if episodes is not None:
                cfg = cfg.model_copy(
                    update={"training": cfg.training.model_copy(update={"episodes": episodes})}
                )
            if (
                not state.get("interrupted", True)
                and state.get("episode", 0) >= cfg.training.episodes
            ):
                fail(
                    f"{resume} is complete ({state['episode']} episodes); raise --episodes to go on"
                )
            if state and episodes is not None and episodes < state["episode"]:
                fail(f"--episodes {episodes} is below the checkpoint's episode {state['episode']}")
        else:
            if agents is not None and preset is None and config is None:
                if agents not in AGENT_PRESETS:
                    fail(f"no default line for {agents} loaders; give --preset or --config")
                preset = AGENT_PRESETS[agents]
            overrides: dict[str, dict[str, object]] = {"training": {}, "env": {}, "agent": {}}
            if mode is not None:
                overrides["training"]["mode"] = mode.value
            if seed is not None:
                overrides["training"]["seed"] = seed
            if sarl:
                overrides["training"]["sarl"] = True
            if save_replay:
                overrides["training"]["save_replay"] = True
            if episode_minutes is not None:
                overrides["env"]["episode_minutes"] = episode_minutes
            if algo is not None:
                overrides["agent"]["algo"] = algo.value
            if episodes is not None:
                overrides["training"]["episodes"] = episodes
            default_line = agents is not None and preset == AGENT_PRESETS.get(agents)
            if default_line and episodes is None and budget is None:
                overrides["training"]["episodes"] = DEFAULT_EPISODES
            cfg = load_run_config(preset, config, overrides)
            if agents is not None and len(cfg.line.loaders) != agents:
                fail(f"--agents {agents} but the line has {len(cfg.line.loaders)} loaders")
            if default_line and episodes is None and budget is None:
                study = load_run_config(preset).training.episodes
                typer.echo(
                    f"default budget: {DEFAULT_EPISODES} episodes (the study: {study}; "
                    f"--episodes {study} for the full run)"
                )
            if budget is not None:
                cfg = scale_budget(cfg, budget, cfg.training.episodes)
            if run_dir is None:
                name = preset or (config.stem if config else "run")
                kind = "sarl" if cfg.training.sarl else cfg.training.mode
                run_dir = Path("runs") / f"{name}-{kind}-s{cfg.training.seed}"
            run = RunDirectory(run_dir)
            run.create(overwrite=overwrite, config_text=cfg.to_yaml())
    except ConfigError as exc:
        fail(str(exc))
    _train(cfg, run, resume=resume is not None, progress=progress)


def _train(cfg: RunConfig, run: RunDirectory, resume: bool, progress: bool) -> None:
    """Run the trainer; Ctrl-C and SIGTERM checkpoint and exit 130 and 143 with one line."""
    import signal
    import threading
    from collections.abc import Callable

    received: list[int] = []
    stop_trainer: list[Callable[[], None]] = []

    def on_signal(signum: int, frame: object) -> None:
        received.append(signum)
        if len(received) > 1:
            # A second signal stops at once; a checkpoint being written is dropped whole.
            raise KeyboardInterrupt
        for stop in stop_trainer:
            stop()  # every agent stops at its next decision, then the run is checkpointed

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            # A job started with `&` inherits SIGINT ignored: it stays so.
            if signal.getsignal(sig) is not signal.SIG_IGN:
                previous[sig] = signal.signal(sig, on_signal)
    try:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        from gantry_sb3.learning.rundir import describe_os_error
        from gantry_sb3.learning.trainer import (
            Trainer,
            TrainingError,
            TrainingInterrupted,
            TrainingIOError,
        )

        def exit_code() -> int:
            return 128 + int(received[0]) if received else 130  # as shells report a signal

        def resume_hint() -> str:
            episode = run.checkpoint_episode()
            if episode is None:
                return (
                    f"no checkpoint was written yet: `gantry-sb3 train --resume {run.root}` "
                    "starts it from episode 0"
                )
            return (
                f"the last complete checkpoint (episode {episode}) is intact; resume with "
                f"`gantry-sb3 train --resume {run.root}`"
            )

        t = cfg.training
        what = (
            "single agent (global view)" if t.sarl else f"{len(cfg.line.loaders)} agents, {t.mode}"
        )
        bar = Progress(
            TextColumn("episode"),
            MofNCompleteColumn(),
            BarColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            disable=not progress,
        )
        task = bar.add_task("train", total=t.episodes, info="")

        def on_episode(e: int, row: dict[str, object]) -> None:
            bar.update(
                task,
                completed=e,
                info=f"{row['throughput_per_hour']:.0f}/h  ε {row['epsilon']:.3f}",
            )

        try:
            trainer = Trainer(cfg, run, resume=resume, on_episode=on_episode)
        except ConfigError as exc:
            fail(str(exc))
        stop_trainer.append(trainer.request_stop)
        if received:
            trainer.request_stop()
        if resume:
            typer.echo(
                f"resuming {run.root} from episode {trainer.start_episode}"
                if trainer.checkpoint is not None
                else f"{run.root} has no checkpoint yet: training starts from episode 0"
            )
        typer.echo(
            f"training {what}, {cfg.agent.algo}, {t.episodes} episodes of "
            f"{cfg.env.episode_minutes:g} min -> {run.root}"
        )
        try:
            with bar:
                bar.update(task, completed=trainer.start_episode)
                rec = trainer.run()
        except TrainingInterrupted as exc:
            how = "terminated (SIGTERM)" if received[:1] == [signal.SIGTERM] else "interrupted"
            typer.echo(f"{how}: {exc}", err=True)
            raise typer.Exit(exit_code()) from None
        except KeyboardInterrupt:
            typer.echo(f"interrupted again while stopping; {resume_hint()}", err=True)
            raise typer.Exit(exit_code()) from None
        except TrainingIOError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
        except TrainingError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
        except ConfigError as exc:  # a checkpoint's model that SB3 cannot load
            fail(str(exc))
        except OSError as exc:
            fail(f"cannot write {describe_os_error(exc)}; {resume_hint()}", code=1)
        best = (
            f"best moving average {rec.best_score:.1f}/h at episode {rec.best_episode}"
            if rec.best_episode > 0
            else "no best (too few episodes)"
        )
        typer.echo(
            f"done: {rec.episode} episodes in {rec.wall_seconds:.0f} s; {best}; models in {run.root}"
        )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class Which(str, Enum):
    best = "best"
    final = "final"


@app.command()
def evaluate(
    run_dir: Annotated[
        Path | None, typer.Argument(help="a run directory written by `train`")
    ] = None,
    agent: Annotated[
        list[Path] | None,
        typer.Option("--agent", help="a model zip, once per loader (left to right)"),
    ] = None,
    model: Annotated[Which, typer.Option(help="which saved model of the run")] = Which.best,
    episodes: Annotated[int, typer.Option(min=1)] = 100,
    hours: Annotated[float, typer.Option(min=0.001, help="simulated hours per episode")] = 2.0,
    seed: Annotated[int, typer.Option(help="episodes use seeds seed, seed+1, ...")] = 10_000,
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Validate saved models greedily (masks applied) against FIFO, heuristic, random and the bound."""
    from gantry_sb3.config.files import DEFAULT_PRESET
    from gantry_sb3.config.run import load_run_config, run_config_from_file
    from gantry_sb3.learning.evaluation import (
        MaskedRandom,
        check_spaces,
        evaluate_agents,
        load_agent,
        run_episodes,
    )
    from gantry_sb3.learning.rundir import RunDirectory
    from gantry_sb3.sim import FifoController, HeuristicController
    from gantry_sb3.sim.bound import throughput_bound

    _check_hours(hours)
    _check_seed(seed)
    try:
        if run_dir is None and not agent:
            fail("give a run directory or --agent zips (one per loader)")
        if run_dir is not None and agent:
            fail("give a run directory or --agent zips (one per loader), not both")
        run = None
        line_source = str(config) if config is not None else f"preset {preset or DEFAULT_PRESET}"
        own_line = False
        if run_dir is not None:
            run = RunDirectory(run_dir)
            if not run.config_path.is_file():
                fail(f"{run_dir} is not a run directory (no config.yaml)")
            cfg = run_config_from_file(run.config_path)
            indices = run.agent_indices()
            paths = [run.model_path(i, model.value) for i in indices]
            if not paths or not any(p.is_file() for p in paths):
                fail(f"{run_dir} has no {model.value} models (agent_<i>/{model.value}.zip)")
            sarl = cfg.training.sarl
            own_line = True
            if preset is not None or config is not None:  # the run's agents on another line
                other = load_run_config(preset, config).line
                own_line = other == cfg.line
                cfg = cfg.model_copy(update={"line": other})
            else:
                line_source = str(run.config_path)
        else:
            paths = list(agent or [])
            sarl = False
            cfg = load_run_config(preset, config)
        models = [load_agent(p) for p in paths]
        if run_dir is None and len(models) == 1 and len(cfg.line.loaders) > 1:
            sarl = True  # one zip for several loaders: a single-agent (global view) model
        check_spaces(models, cfg.line, cfg.env, sarl)
    except ConfigError as exc:
        fail(str(exc))
    kw = {"episodes": episodes, "hours": hours, "seed": seed}
    learned = evaluate_agents(models, cfg.line, cfg.env, sarl, **kw)
    fifo = run_episodes(cfg.line, FifoController(), **kw)
    heuristic = run_episodes(cfg.line, HeuristicController(), **kw)
    random = run_episodes(cfg.line, MaskedRandom(cfg.env, seed), **kw)
    bound = throughput_bound(cfg.line, hours * 3600.0)
    out = {
        "models": [str(p) for p in paths],
        "model": model.value if run_dir is not None else "given",
        "line": line_source,
        "own_line": own_line,
        "episodes": episodes,
        "hours": hours,
        "seed": seed,
        **learned.as_dict(),
        "fifo_throughput_per_hour": fifo.throughput_per_hour.as_dict(),
        "heuristic_throughput_per_hour": heuristic.throughput_per_hour.as_dict(),
        "random_throughput_per_hour": random.throughput_per_hour.as_dict(),
        "upper_bound_per_hour": bound.per_hour,
    }
    saved = _save_evaluation(run, model.value, out) if run is not None else None
    if json_out:
        typer.echo(json.dumps({**out, "saved_to": saved[0] if saved else None}))
        return
    typer.echo(
        f"{len(models)} model(s), {episodes} episode(s) of {hours:g} h, seeds {seed}..{seed + episodes - 1}"
    )
    typer.echo(f"learned    {learned.throughput_per_hour} parts/h")
    for i, (a, inv, blk) in enumerate(
        zip(
            learned.actions_per_hour,
            learned.invalid_per_hour,
            learned.blocked_fraction,
            strict=True,
        )
    ):
        typer.echo(
            f"  loader {i + 1}: {a:.0f} actions/h, {inv:.1f} invalid/h, blocked {100 * blk:.1f}% of the time"
        )
    typer.echo(f"fifo       {fifo.throughput_per_hour}")
    typer.echo(f"heuristic  {heuristic.throughput_per_hour}")
    typer.echo(f"random     {random.throughput_per_hour} (masked)")
    typer.echo(f"bound      {bound.per_hour:.1f} ({bound.binding})")
    if saved is not None:
        typer.echo(saved[1])


def _save_evaluation(run: RunDirectory, model: str, out: dict[str, Any]) -> tuple[str | None, str]:
    """Keep the run's validation: ``evaluation_<model>.json`` holds its own-line evaluation
    covering the most simulated time (episodes x hours; the newest among equals).

    Evaluations on another line, and shorter ones, are reported but not saved. A file without
    ``own_line`` (older versions wrote every evaluation there, on any line) is replaced.
    Returns the path written (or None) and a sentence saying what happened.
    """
    from gantry_sb3.learning.rundir import atomic_write_text

    path = run.root / f"evaluation_{model}.json"
    if not out["own_line"]:
        return None, f"not saved into the run: {out['line']} is not the run's line"
    try:
        old = json.loads(path.read_text())
        old_hours = float(old["episodes"]) * float(old["hours"]) if old["own_line"] else 0.0
    except (OSError, ValueError, KeyError, TypeError):  # none yet, or unreadable: replace it
        old_hours = 0.0
    if out["episodes"] * out["hours"] < old_hours:
        return None, (
            f"not saved: {path} holds a longer validation "
            f"({old['episodes']} episodes of {old['hours']:g} h)"
        )
    atomic_write_text(path, json.dumps(out, indent=2))
    return str(path), f"saved {path}"


def _register_optional_commands() -> None:
    # Defined in their own modules, which import this one lazily (no import cycle).
    from gantry_sb3.cli.plots import plot_command
    from gantry_sb3.cli.sweep import sweep_command

    app.command("plot", help="Write PNG figures of runs: training curve, deliveries, actions.")(
        plot_command
    )
    app.command("sweep", help="Grid over seeds and config keys on Ray Tune; aggregated table.")(
        sweep_command
    )


_register_optional_commands()


def main() -> None:  # pragma: no cover - console entry
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)
