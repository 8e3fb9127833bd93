"""``gantry-sb3 export``: a run's models as ONNX files, checked against torch before being kept."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from gantry_sb3.cli.options import JsonOpt, Which, check_seed, choice_enum, fail
from gantry_sb3.config.files import ConfigError

MaskType = choice_enum("MaskType", ("bool", "float"))


def export_command(
    run_dir: Annotated[Path, typer.Argument(help="a run directory written by `train`")],
    onnx: Annotated[
        Path,
        typer.Option(
            "--onnx",
            help="directory to write agent_<i>.onnx and export.json into (new, empty, or an "
            "earlier export with --overwrite)",
        ),
    ],
    model: Annotated[Which, typer.Option(help="which saved model of the run")] = Which.best,
    states: Annotated[
        int,
        typer.Option(
            min=1,
            help="distinct simulated states per agent to check the ONNX models on (as many "
            "random ones too)",
        ),
    ] = 1000,
    seed: Annotated[int, typer.Option(help="seed of the simulated episodes and random states")] = 0,
    mask_dtype: Annotated[
        MaskType,
        typer.Option(
            "--mask-dtype", help="type of the action_mask input: bool, or float32 (1.0 = allowed)"
        ),
    ] = MaskType.bool,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="replace an earlier export in that directory")
    ] = False,
    json_out: JsonOpt = False,
) -> None:
    """One ONNX model per agent (observation and action mask in; masked scores and the greedy
    action out), for controllers that cannot run Python; nothing is written unless every model
    matches its torch model."""
    check_seed(seed)
    from gantry_sb3.learning.export import export_run
    from gantry_sb3.learning.rundir import describe_os_error

    try:
        result = export_run(
            run_dir,
            onnx,
            which=model.value,
            n_states=states,
            seed=seed,
            mask_dtype=mask_dtype.value,
            overwrite=overwrite,
        )
    except ConfigError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"cannot write the export: {describe_os_error(exc)}")
    if json_out:
        typer.echo(json.dumps({"directory": str(result.directory), **result.manifest}))
        return
    for a in result.agents:
        v = a.verification
        typer.echo(
            f"agent {a.agent}: {a.source} -> {result.directory / a.file} "
            f"({len(a.observation_features)} features, {len(a.actions)} actions, {a.algo})"
        )
        typer.echo(
            f"  checked on {v.simulated_states} simulated states ({v.simulated_episodes} "
            f"episodes) and {v.random_states} random ones: max |ONNX - torch| "
            f"{v.max_abs_diff:.3g}, same action on {100 * v.agreement:.1f}% "
            f"({v.near_ties} near ties)"
        )
    typer.echo(f"wrote {result.directory / 'export.json'} (inputs, outputs, features, actions)")
