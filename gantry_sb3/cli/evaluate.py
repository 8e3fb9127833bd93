"""``gantry-sb3 evaluate``: saved models validated greedily next to FIFO, the heuristic, a
random masked policy and the upper bound, on the same seeds."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from gantry_sb3.cli.options import (
    ConfigOpt,
    JsonOpt,
    PresetOpt,
    Which,
    check_hours,
    check_seed,
    check_trace_path,
    fail,
    of_bound,
    of_bound_text,
    write_trace,
)
from gantry_sb3.config.files import ConfigError

if TYPE_CHECKING:
    from gantry_sb3.config.run import RunConfig
    from gantry_sb3.learning.rundir import RunDirectory


def evaluate_command(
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
    rollout: Annotated[
        bool,
        typer.Option(
            "--rollout",
            help="also the look-ahead planner as a baseline (default horizon; ~10-60 s per 2 h episode)",
        ),
    ] = False,
    json_out: JsonOpt = False,
    trace: Annotated[
        Path | None,
        typer.Option(
            help="write the event trace (JSON Lines, docs/trace.md) of the models' first episode "
            "(seed --seed) to this file"
        ),
    ] = None,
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
    from gantry_sb3.sim.ceiling import expected_ceiling

    check_hours(hours)
    check_seed(seed)
    if trace is not None:
        check_trace_path(trace)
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
    if trace is not None:
        _trace_models(trace, models, paths, cfg, sarl, hours, seed, line_source)
    fifo = run_episodes(cfg.line, FifoController(), deterministic=True, **kw)
    heuristic = run_episodes(cfg.line, HeuristicController(), deterministic=True, **kw)
    random = run_episodes(cfg.line, MaskedRandom(cfg.env, seed), **kw)
    planner = None
    if rollout:
        from gantry_sb3.sim.planner import RolloutPlanner

        planner = run_episodes(cfg.line, RolloutPlanner(seed=seed), **kw)
    bound = throughput_bound(cfg.line, hours * 3600.0)
    ceiling = expected_ceiling(cfg.line, hours * 3600.0, bound=bound)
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
        "expected_ceiling_per_hour": ceiling.limit_per_hour,
        "percent_of_bound": {
            "learned": of_bound(bound, learned.throughput_per_hour.mean),
            "fifo": of_bound(bound, fifo.throughput_per_hour.mean),
            "heuristic": of_bound(bound, heuristic.throughput_per_hour.mean),
        },
    }
    if planner is not None:
        out["rollout_throughput_per_hour"] = planner.throughput_per_hour.as_dict()
        out["percent_of_bound"]["rollout"] = of_bound(bound, planner.throughput_per_hour.mean)
    if cfg.line.products:  # per product, only on lines with products
        from gantry_sb3.sim.stats import by_product

        names = cfg.line.product_names
        runs = {"learned": learned, "fifo": fifo, "heuristic": heuristic}
        if planner is not None:
            runs["rollout"] = planner
        out["products"] = {who: by_product(e.episodes, names) for who, e in runs.items()}
    saved = _save_evaluation(run, model.value, out) if run is not None else None
    if json_out:
        trace_path = str(trace) if trace is not None else None
        typer.echo(
            json.dumps({**out, "saved_to": saved[0] if saved else None, "trace": trace_path})
        )
        return
    typer.echo(
        f"{len(models)} model(s), {episodes} episode(s) of {hours:g} h, seeds {seed}..{seed + episodes - 1}"
    )

    def of_bound_line(summary: Any) -> str:
        return f"  {of_bound_text(bound, summary.mean)}"

    typer.echo(
        f"learned    {learned.throughput_per_hour} parts/h{of_bound_line(learned.throughput_per_hour)}"
    )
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
    typer.echo(f"fifo       {fifo.throughput_per_hour}{of_bound_line(fifo.throughput_per_hour)}")
    typer.echo(
        f"heuristic  {heuristic.throughput_per_hour}{of_bound_line(heuristic.throughput_per_hour)}"
    )
    if planner is not None:
        typer.echo(
            f"rollout    {planner.throughput_per_hour}{of_bound_line(planner.throughput_per_hour)}"
        )
    typer.echo(f"random     {random.throughput_per_hour} (masked)")
    for who, per_product in out.get("products", {}).items():
        typer.echo(
            f"{who:<10} "
            + ", ".join(
                f"{name} {f['throughput_per_hour']['mean']:.1f}/h"
                for name, f in per_product.items()
            )
        )
    typer.echo(f"bound      {bound.per_hour:.1f} ({bound.binding})")
    typer.echo(f"ceiling    {ceiling.limit_per_hour:.1f} on average ({ceiling.binding})")
    if trace is not None:
        typer.echo(f"trace of the models' episode of seed {seed}: {trace}")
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


def _trace_models(
    trace: Path,
    models: list[Any],
    paths: list[Path],
    cfg: RunConfig,
    sarl: bool,
    hours: float,
    seed: int,
    source: str,
) -> None:
    """The models' first evaluation episode once more (greedy play repeats it), traced."""
    from gantry_sb3.learning.players import GlobalModelController, ModelCoPlayer, PerLoader
    from gantry_sb3.sim import make_line
    from gantry_sb3.sim.trace import record_episode

    if sarl:
        controller: Any = GlobalModelController(models[0], cfg.env)
    else:
        controller = PerLoader(
            [ModelCoPlayer(m, i, cfg.env, deterministic=True) for i, m in enumerate(models)]
        )
    line = make_line(cfg.line, seed)
    write_trace(
        trace, record_episode, line, controller, hours * 3600.0, trace, seed,
        policy="learned", source=source, models=[str(p) for p in paths], hours=hours,
    )  # fmt: skip
