"""The run directory: config, metrics, models, checkpoints, TensorBoard logs.

Layout of ``runs/NAME``::

    config.yaml            resolved configuration of the run
    metrics.csv            one row per training episode
    state.json             progress of the last checkpoint (episode, ε, best score)
    agent_<i>/best.zip     model with the best moving-average throughput
    agent_<i>/final.zip    model at the end of training
    agent_<i>/checkpoint.zip (+ replay.pkl with --save-replay)
    tensorboard/           agent_<i>_1/ per agent, line/ for the line's own curves

Every file is written to a temporary name and renamed, so a crash or Ctrl-C never leaves a
half-written file behind, and nothing written before is lost.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from gantry_sb3.presets import ConfigError

METRIC_FIELDS = (
    "episode", "throughput_per_hour", "finished", "destroyed", "epsilon", "wall_seconds",
)  # fmt: skip


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` and rename the temporary file onto ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda p: p.write_text(text))


def save_model_atomic(model: Any, path: Path) -> None:
    """SB3's ``save`` appends .zip to names without it: give it a .zip temporary name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.zip")
    try:
        model.save(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


class RunDirectory:
    """Paths and writers of one run."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    # ---- paths ----------------------------------------------------------------------------
    @property
    def config_path(self) -> Path:
        return self.root / "config.yaml"

    @property
    def metrics_path(self) -> Path:
        return self.root / "metrics.csv"

    @property
    def state_path(self) -> Path:
        return self.root / "state.json"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tensorboard"

    def agent_dir(self, i: int) -> Path:
        return self.root / f"agent_{i}"

    def model_path(self, i: int, which: str) -> Path:
        return self.agent_dir(i) / f"{which}.zip"

    def replay_path(self, i: int) -> Path:
        return self.agent_dir(i) / "replay.pkl"

    # ---- life cycle -------------------------------------------------------------------------
    def create(self, overwrite: bool = False) -> None:
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise ConfigError(
                    f"run directory {self.root} exists; choose another --run-dir, "
                    "--resume it, or pass --overwrite"
                )
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True, exist_ok=True)

    def agent_indices(self) -> list[int]:
        return sorted(
            int(p.name.removeprefix("agent_"))
            for p in self.root.glob("agent_*")
            if p.is_dir() and p.name.removeprefix("agent_").isdigit()
        )

    # ---- state ------------------------------------------------------------------------------
    def write_state(self, state: dict[str, Any]) -> None:
        atomic_write_text(self.state_path, json.dumps(state, indent=2))

    def read_state(self) -> dict[str, Any]:
        if not self.state_path.is_file():
            raise ConfigError(f"{self.root} has no checkpoint (state.json) to resume from")
        return json.loads(self.state_path.read_text())


class MetricsWriter:
    """Appends one row per episode to metrics.csv (flushed, so a crash loses no row)."""

    def __init__(self, path: Path, n_agents: int, resume_episode: int = 0) -> None:
        self.fields = [
            *METRIC_FIELDS,
            *(f"actions_{i}" for i in range(n_agents)),
            *(f"blocked_seconds_{i}" for i in range(n_agents)),
            *(f"invalid_{i}" for i in range(n_agents)),
            *(f"loss_{i}" for i in range(n_agents)),
        ]
        self.path = path
        if resume_episode and path.is_file():
            # Drop rows past the checkpoint: those episodes are trained again.
            with path.open() as f:
                rows = [r for r in csv.DictReader(f) if int(r["episode"]) <= resume_episode]
            atomic_write(path, lambda p: self._write_rows(p, rows))
        elif not path.is_file():
            atomic_write(path, lambda p: self._write_rows(p, []))
        self._file = path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self.fields)

    def _write_rows(self, p: Path, rows: Sequence[dict[str, Any]]) -> None:
        with p.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields)
            w.writeheader()
            w.writerows(rows)

    def write(self, row: dict[str, Any]) -> None:
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def read_metrics(path: Path) -> list[dict[str, float]]:
    with path.open() as f:
        return [
            {k: float(v) if v not in ("", None) else float("nan") for k, v in r.items()}
            for r in csv.DictReader(f)
        ]
