"""``gantry-sb3 guard``: give a trained run's models the rule guard (``agent.rule_guard``) after
the fact, calibrated as training would have done it."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from gantry_sb3.cli.options import fail


class GuardRule(str, Enum):
    run = "run"
    fifo = "fifo"
    heuristic = "heuristic"


def guard_command(
    run_dir: Annotated[Path, typer.Argument(help="a run directory written by `train`")],
    rule: Annotated[
        GuardRule,
        typer.Option(help="the rule to guard with; run: the run's guide_rule (auto resolved)"),
    ] = GuardRule.run,
) -> None:
    """Guard a run's best and final models by a rule: they follow its advice unless their Q-values
    lead it by more than a threshold chosen on calibration episodes of training.guard_minutes
    (models saved in place)."""
    from gantry_sb3.cli.train import guard_summary
    from gantry_sb3.config.files import ConfigError
    from gantry_sb3.config.run import run_config_from_file
    from gantry_sb3.learning.guard_calibration import guard_run
    from gantry_sb3.learning.rundir import RunDirectory
    from gantry_sb3.learning.trainer import VALIDATION_SEED

    run = RunDirectory(run_dir)
    if not run.config_path.is_file():
        fail(f"{run_dir} is not a run directory (no config.yaml)")
    try:
        cfg = run_config_from_file(run.config_path)
        if cfg.agent.algo != "dqn":
            fail(f"the rule guard needs dqn models, not {cfg.agent.algo}")
        name = rule.value if rule is not GuardRule.run else cfg.agent.guide_rule
        if name == "none":
            fail(f"{run_dir} was trained without a guide_rule: give --rule fifo or heuristic")
        choices = guard_run(cfg, run, name, VALIDATION_SEED)
    except (ConfigError, ValueError) as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"cannot write in {run_dir}: {exc.strerror or exc}", code=1)
    if not choices:
        fail(f"{run_dir} has no best or final models")
    typer.echo(guard_summary({k: c.as_dict() for k, c in choices.items()}))
