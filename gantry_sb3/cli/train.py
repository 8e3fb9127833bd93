"""``gantry-sb3 train``: one model per loader, into a run directory; Ctrl-C checkpoints.

The options become a run config and a run directory in :mod:`gantry_sb3.config.train_options`
(defaults, budgets, names, the resume rules); this module runs the trainer and turns signals
and errors into one line and an exit code. ``--listen HOST:PORT`` trains from an external
simulator speaking the contract of ``docs/bridge.md`` instead of the built-in line.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, get_args

import typer

from gantry_sb3.cli.options import ConfigOpt, PresetOpt, choice_enum, fail, listen_address
from gantry_sb3.config.files import ConfigError
from gantry_sb3.config.run import AgentConfig, TrainingConfig
from gantry_sb3.config.train_options import TrainOptions

if TYPE_CHECKING:
    import socket

    from gantry_sb3.config.run import RunConfig
    from gantry_sb3.learning.rundir import RunDirectory

Mode = choice_enum("Mode", get_args(TrainingConfig.model_fields["mode"].annotation))
Algo = choice_enum("Algo", get_args(AgentConfig.model_fields["algo"].annotation))


def guard_summary(choices: dict[str, Any]) -> str:
    """One line per guarded model set of guard.json: what the calibration chose."""
    lines = []
    for which, c in choices.items():
        tried = ", ".join(f"{k} {v:.1f}" for k, v in c["tried"].items())
        levels = c.get("quantiles") or [c["quantile"]]
        if c["quantile"] is None:
            chose = f"follows {c['rule']} wherever it advises"
        elif len(set(levels)) > 1:  # chosen per loader
            each = ", ".join(
                f"loader {i} " + ("follows it" if q is None else f"q{q:g} ({100 * d:.1f}%)")
                for i, (q, d) in enumerate(zip(levels, c["deviation_share"], strict=True))
            )
            chose = f"deviates from {c['rule']} per loader (threshold, share deviating): {each}"
        else:
            share = max(c["deviation_share"]) * 100
            chose = (
                f"deviates from {c['rule']} where its Q leads by more than the q{c['quantile']:g}"
                f" threshold (up to {share:.1f}% of advised decisions)"
            )
        held_out = ", ".join(f"{k} {v:.1f}" for k, v in c.get("confirmed", {}).items())
        confirmed = f"; held out /h: {held_out}" if held_out else ""
        lines.append(f"rule guard, {which}: {chose}; validated /h: {tried}{confirmed}")
    return "\n".join(lines)


def train_command(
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
    listen: Annotated[
        str | None,
        typer.Option(
            help="learn from an external simulator that calls this HOST:PORT (docs/bridge.md)"
        ),
    ] = None,
    token: Annotated[
        str | None, typer.Option(help="with --listen: bearer token every request must carry")
    ] = None,
    timeout: Annotated[
        float,
        typer.Option(
            min=0.1, help="with --listen: seconds without a request before an episode is dropped"
        ),
    ] = 60.0,
) -> None:
    """Train one model per loader (independent learners) and write a run directory."""
    from gantry_sb3.config.train_options import plan_training
    from gantry_sb3.learning.rundir import RunDirectory

    options = TrainOptions(
        agents=agents,
        preset=preset,
        config=config,
        mode=mode.value if mode is not None else None,
        episodes=episodes,
        budget=budget,
        episode_minutes=episode_minutes,
        seed=seed,
        run_dir=run_dir,
        sarl=sarl,
        algo=algo.value if algo is not None else None,
        save_replay=save_replay,
        overwrite=overwrite,
    )
    address = listen_address(listen, token, "--listen") if listen is not None else None
    if listen is None and token is not None:
        fail("--token needs --listen")
    try:
        if resume is not None:
            cfg, run = _stopped_run(resume, options)
        else:
            plan = plan_training(options)
            cfg, run = plan.config, RunDirectory(plan.run_dir)
        if address is not None:
            from gantry_sb3.sim.external import BridgeError, check_supported

            if cfg.training.sarl:
                fail("--listen trains per-agent views (threaded or alternating), not --sarl")
            try:
                check_supported(cfg.line)
            except BridgeError as exc:
                fail(f"--listen: {exc}")
        sock = _bind(*address) if address is not None else None
        if resume is None:
            for note in plan.notes:
                typer.echo(note)
            run.create(overwrite=overwrite, config_text=cfg.to_yaml())
    except ConfigError as exc:
        fail(str(exc))
    listening = (sock, token, timeout) if sock is not None else None
    _train(cfg, run, resume=resume is not None, progress=progress, listening=listening)


def _bind(host: str, port: int) -> socket.socket:
    from gantry_sb3.bridge.server import ListenError, bind

    try:
        return bind(host, port)
    except ListenError as exc:
        fail(str(exc))


def _stopped_run(root: Path, options: TrainOptions) -> tuple[RunConfig, RunDirectory]:
    """The config and directory of a run to resume, checked whole before anything is written."""
    from gantry_sb3.config.run import run_config_from_file
    from gantry_sb3.config.train_options import check_resume_options, resumed_config
    from gantry_sb3.learning.rundir import RunDirectory

    check_resume_options(options)
    run = RunDirectory(root)
    if not root.is_dir():
        raise ConfigError(f"{root} is {'a file, not a directory' if root.exists() else 'missing'}")
    if not run.config_path.is_file():
        raise ConfigError(f"{root} is not a run directory (no config.yaml)")
    saved = run_config_from_file(run.config_path)
    # Checked here, before the trainer is built (which checks it again).
    checkpoint = run.verify_checkpoint(saved.n_agents)
    state = checkpoint.state if checkpoint is not None else {}
    return resumed_config(saved, state, options.episodes, root), run


def _train(
    cfg: RunConfig,
    run: RunDirectory,
    resume: bool,
    progress: bool,
    listening: tuple[socket.socket, str | None, float] | None = None,
) -> None:
    """Run the trainer; Ctrl-C and SIGTERM checkpoint and exit 130 and 143 with one line.

    ``listening`` (a bound socket, the token, the drop timeout): the trainer learns from the
    external simulator that calls that socket.
    """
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

        link = http = None
        if listening is not None:
            from gantry_sb3.bridge.app import create_app
            from gantry_sb3.bridge.server import HttpServer
            from gantry_sb3.sim.external import ExternalLink

            sock, token, timeout = listening
            link = ExternalLink(cfg.line, timeout=timeout, episode_seconds=cfg.env.episode_seconds)
        try:
            trainer = Trainer(cfg, run, resume=resume, on_episode=on_episode, external=link)
        except ConfigError as exc:
            fail(str(exc))
        if link is not None:
            http = HttpServer(create_app(link, token), sock).start()
            typer.echo(
                f"listening on {http.url} (docs at {http.url}/docs); the budget counts sim_end "
                f"calls; an episode without a request for {timeout:g} s is dropped"
            )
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
        if cfg.agent.guide_rule == "auto":
            typer.echo(f"guide_rule auto: {trainer.guide_rule} (the better rule on validation)")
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
        finally:
            if link is not None:
                link.close("training is over")
            if http is not None:
                http.stop()
        what = "validated" if rec.validate is not None else "moving average"
        best = (
            f"best {what} {rec.best_score:.1f}/h at episode {rec.best_episode}"
            if rec.best_episode > 0
            else "no best (too few episodes)"
        )
        typer.echo(
            f"done: {rec.episode} episodes in {rec.wall_seconds:.0f} s; {best}; models in {run.root}"
        )
        guard = run.root / "guard.json"
        if cfg.agent.rule_guard and guard.is_file():
            typer.echo(guard_summary(json.loads(guard.read_text(encoding="utf-8"))))
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
