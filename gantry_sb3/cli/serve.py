"""``gantry-sb3 serve RUN --listen HOST:PORT``: a trained run answers an external simulator.

The contract's routes (``docs/bridge.md``), answered greedily with masks by the run's saved
models, one episode at a time, for deployment and for the twin's own validation. Each finished
episode is reported in one line; Ctrl-C stops.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from gantry_sb3.cli.options import Which, fail, listen_address
from gantry_sb3.config.files import ConfigError

if TYPE_CHECKING:
    import socket

    from gantry_sb3.config.run import RunConfig
    from gantry_sb3.sim.backend import LineStats


def serve_command(
    run_dir: Annotated[Path, typer.Argument(help="a run directory written by `train`")],
    model: Annotated[Which, typer.Option(help="which saved model of the run")] = Which.best,
    listen: Annotated[
        str, typer.Option(help="HOST:PORT (or PORT, on 127.0.0.1) the simulator calls")
    ] = "127.0.0.1:8765",
    token: Annotated[str | None, typer.Option(help="bearer token every request must carry")] = None,
    timeout: Annotated[
        float,
        typer.Option(min=0.1, help="seconds without a request before an episode is dropped"),
    ] = 60.0,
) -> None:
    """Answer an external simulator's queries with a trained run's models (greedy, masked)."""
    host, port = listen_address(listen, token, "serve")
    from gantry_sb3.bridge.server import ListenError, bind
    from gantry_sb3.config.run import run_config_from_file
    from gantry_sb3.learning.evaluation import check_spaces, load_agent
    from gantry_sb3.learning.rundir import RunDirectory
    from gantry_sb3.sim.external import BridgeError, check_supported

    try:
        run = RunDirectory(run_dir)
        if not run.config_path.is_file():
            fail(f"{run_dir} is not a run directory (no config.yaml)")
        cfg = run_config_from_file(run.config_path)
        paths = [run.model_path(i, model.value) for i in run.agent_indices()]
        if not paths or not all(p.is_file() for p in paths):
            fail(f"{run_dir} has no {model.value} models (agent_<i>/{model.value}.zip)")
        check_supported(cfg.line)
        models = [load_agent(p) for p in paths]
        check_spaces(models, cfg.line, cfg.env, cfg.training.sarl)
    except (ConfigError, BridgeError) as exc:
        fail(str(exc))
    try:
        sock = bind(host, port)
    except ListenError as exc:
        fail(str(exc))
    _serve(cfg, models, sock, token, timeout, f"{run_dir} ({model.value})")


def _serve(
    cfg: RunConfig,
    models: list[Any],
    sock: socket.socket,
    token: str | None,
    timeout: float,
    what: str,
) -> None:
    from gantry_sb3.bridge.app import create_app
    from gantry_sb3.bridge.serve import serve_episodes, serving_controller
    from gantry_sb3.bridge.server import HttpServer
    from gantry_sb3.sim.external import ExternalLink

    link = ExternalLink(cfg.line, timeout=timeout, episode_seconds=cfg.env.episode_seconds)
    http = HttpServer(create_app(link, token), sock).start()
    typer.echo(f"serving {what} on {http.url} (docs at {http.url}/docs); Ctrl-C stops")

    def report(episode: str, stats: LineStats) -> None:
        if getattr(stats, "dropped", False):
            typer.echo(f"episode {episode}: dropped (no request for {timeout:g} s)")
            return
        typer.echo(
            f"episode {episode}: {stats.finished} parts in {stats.sim_time:g} s, "
            f"{stats.throughput_per_hour:.1f}/h"
        )

    try:
        serve_episodes(link, serving_controller(models, cfg.env, cfg.training.sarl), report)
    except KeyboardInterrupt:
        typer.echo("stopped")
    finally:
        link.close()
        http.stop()
