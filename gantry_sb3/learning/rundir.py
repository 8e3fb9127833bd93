"""The run directory: config, metrics, checkpoint, models, TensorBoard logs.

Layout of ``runs/NAME``::

    .gantry-sb3-run          marker: `gantry-sb3 train` made this directory (--overwrite checks it)
    config.yaml              resolved configuration of the run
    metrics.csv              one row per training episode
    checkpoint/              the last complete checkpoint, one unit:
        state.json             progress (episode, ε, best score), size and SHA-256 of each file
        agent_<i>.zip          each agent's model (an SB3 zip)
        agent_<i>_replay.pkl   its replay buffer (with --save-replay)
        agent_<i>_best.zip     copy of agent_<i>/best.zip, put back on resume
    agent_<i>/best.zip       model with the best moving-average throughput
    agent_<i>/final.zip      model at the end of training
    tensorboard/             agent_<i>_1/ per agent, line/ for the line's own curves

A checkpoint is written into ``.checkpoint.new/`` and renamed to ``checkpoint/`` once complete;
the previous one is renamed to ``.checkpoint.old/`` just before and deleted just after. So at every
moment one complete checkpoint is on disk (``checkpoint/``, or ``.checkpoint.old/`` between the
two renames), and a kill, a full disk or a second Ctrl-C can never mix two. Every other file is
written to a temporary name and renamed. Runs of the earlier layout (``state.json`` and
``agent_<i>/checkpoint.zip``) are still read and resumed.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import hashlib
import json
import os
import re
import shutil
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gantry_sb3.config.files import ConfigError

METRIC_FIELDS = (
    "episode", "throughput_per_hour", "finished", "destroyed", "epsilon", "wall_seconds",
)  # fmt: skip

MARKER = ".gantry-sb3-run"
CHECKPOINT = "checkpoint"
STATE = "state.json"
_NEW_CHECKPOINT = ".checkpoint.new"
_OLD_CHECKPOINT = ".checkpoint.old"
# What a run directory of this project holds (the marker aside): recognises runs written before
# the marker existed, for --overwrite.
_RUN_ENTRY = re.compile(
    r"config\.yaml|metrics\.csv|state\.json|checkpoint|tensorboard|plots|agent_\d+"
    r"|evaluation.*\.json|stopped\.json|\.checkpoint\.(new|old)|\..*\.tmp(\.\w+)?"
)


def _fsync(path: Path) -> None:
    """Flush a file, or a directory's entries, to disk: a rename is durable only after this."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        if path.is_dir():  # some platforms cannot open directories; the data is still written
            return
        raise
    try:
        os.fsync(fd)
    except OSError:
        if not path.is_dir():
            raise
    finally:
        os.close(fd)


def _unlink_quietly(path: Path) -> None:
    # Cleanup after a failure must not hide that failure.
    with contextlib.suppress(OSError):
        path.unlink(missing_ok=True)


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` and rename the temporary file onto ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        _fsync(tmp)
        os.replace(tmp, path)
    finally:
        _unlink_quietly(tmp)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def _model_tmp(path: Path) -> Path:
    # SB3's ``save`` appends .zip to names without it: give it a .zip temporary name.
    return path.with_name(f".{path.stem}.tmp.zip")


def save_models_atomic(saves: Sequence[tuple[Any, Path]]) -> None:
    """Save every ``(model, path)`` to a temporary name first, then rename them all.

    A failed save (a full disk) leaves every old file in place, so the agents' models of one
    kind (best, final) never come from different episodes.
    """
    tmps = [_model_tmp(path) for _, path in saves]
    try:
        for (model, path), tmp in zip(saves, tmps, strict=True):
            path.parent.mkdir(parents=True, exist_ok=True)
            model.save(tmp)
            _fsync(tmp)
        for (_, path), tmp in zip(saves, tmps, strict=True):
            os.replace(tmp, path)
    finally:
        for tmp in tmps:
            _unlink_quietly(tmp)


def _digest(path: Path) -> dict[str, Any]:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"bytes": path.stat().st_size, "sha256": h.hexdigest()}


def describe_os_error(exc: OSError) -> str:
    """``path: reason`` in one line (no errno number, no traceback)."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    return f"{exc.filename}: {reason}" if exc.filename else reason


@dataclass(frozen=True)
class Checkpoint:
    """A complete checkpoint on disk: where its files are, and its state."""

    directory: Path
    state: dict[str, Any]
    legacy: bool = False  # the earlier layout: agent_<i>/checkpoint.zip and state.json in the run

    @property
    def episode(self) -> int:
        return int(self.state.get("episode", 0))

    @property
    def state_path(self) -> Path:
        return self.directory / STATE

    def model_path(self, i: int) -> Path:
        if self.legacy:
            return self.directory / f"agent_{i}" / "checkpoint.zip"
        return self.directory / f"agent_{i}.zip"

    def replay_path(self, i: int) -> Path:
        if self.legacy:
            return self.directory / f"agent_{i}" / "replay.pkl"
        return self.directory / f"agent_{i}_replay.pkl"

    def best_path(self, i: int) -> Path | None:
        """The copy of the best model taken with this checkpoint (none in the earlier layout)."""
        return None if self.legacy else self.directory / f"agent_{i}_best.zip"


def _read_state_file(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"{path} is missing")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is damaged (not UTF-8 text)") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {describe_os_error(exc)}") from None
    if not text.strip():
        raise ConfigError(f"{path} is empty")
    try:
        state = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(
            f"{path} is truncated or damaged (not JSON: {exc.msg} at line {exc.lineno})"
        ) from None
    if not isinstance(state, dict):
        raise ConfigError(f"{path} is damaged (not a JSON object)")
    episode = state.get("episode")
    if isinstance(episode, bool) or not isinstance(episode, int) or episode < 0:
        raise ConfigError(f"{path} is damaged (no episode count)")
    return state


def _zip_timesteps(path: Path) -> int:
    """The step count saved in an SB3 zip; ConfigError if the zip is incomplete or damaged."""
    problem = None
    data: Any = None
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
            if bad is not None:
                problem = f"{bad} fails its CRC check"
            else:
                data = json.loads(zf.read("data"))
    except (zipfile.BadZipFile, KeyError, ValueError, EOFError, OSError) as exc:
        problem = str(exc) or type(exc).__name__
    steps = data.get("num_timesteps") if isinstance(data, dict) else None
    if problem is None and not isinstance(steps, int):
        problem = "no step count in its data"
    if problem is not None:
        raise ConfigError(f"{path} is truncated or damaged (not a complete SB3 zip: {problem})")
    assert isinstance(steps, int)
    return steps


def _metric_lines(path: Path) -> tuple[list[str], list[list[str]]]:
    """Header and well-formed rows of metrics.csv.

    A last line without its newline is a row cut off by a kill or a full disk: left out.
    """
    with path.open(newline="", encoding="utf-8") as f:
        lines = f.read().splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines.pop()
    parsed = list(csv.reader(lines))
    if not parsed:
        return [], []
    header, rows = parsed[0], parsed[1:]
    return header, [r for r in rows if len(r) == len(header) and r[0].isdigit()]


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
    def marker_path(self) -> Path:
        return self.root / MARKER

    @property
    def tensorboard(self) -> Path:
        return self.root / "tensorboard"

    def agent_dir(self, i: int) -> Path:
        return self.root / f"agent_{i}"

    def _current(self) -> Checkpoint | None:
        """Where the last complete checkpoint is (its state not read yet), or None."""
        for name in (CHECKPOINT, _OLD_CHECKPOINT):  # .old: between the two renames
            if (self.root / name).is_dir():
                return Checkpoint(self.root / name, {})
        if (self.root / STATE).is_file():
            return Checkpoint(self.root, {}, legacy=True)
        return None

    def _where(self) -> Checkpoint:
        return self._current() or Checkpoint(self.root / CHECKPOINT, {})

    @property
    def state_path(self) -> Path:
        """state.json of the last complete checkpoint (where it would be, if there is none)."""
        return self._where().state_path

    def model_path(self, i: int, which: str) -> Path:
        """``which``: best, final, or checkpoint (the last complete checkpoint's model)."""
        if which == "checkpoint":
            return self._where().model_path(i)
        return self.agent_dir(i) / f"{which}.zip"

    def replay_path(self, i: int) -> Path:
        return self._where().replay_path(i)

    def agent_indices(self) -> list[int]:
        return sorted(
            int(p.name.removeprefix("agent_"))
            for p in self.root.glob("agent_*")
            if p.is_dir() and p.name.removeprefix("agent_").isdigit()
        )

    # ---- life cycle -------------------------------------------------------------------------
    def is_run_directory(self) -> bool:
        """Made by `gantry-sb3 train`: the marker, or (older runs) config.yaml and only run files."""
        if self.marker_path.is_file():
            return True
        return self.config_path.is_file() and all(
            _RUN_ENTRY.fullmatch(p.name) for p in self.root.iterdir()
        )

    def create(self, overwrite: bool = False, config_text: str | None = None) -> None:
        """Make the directory (with its marker, and ``config_text`` as config.yaml).

        An existing non-empty directory is an error, or with ``overwrite`` emptied first, but only
        if it is a run directory and holds neither the working directory nor one of its parents.
        """
        root = self.root
        try:
            if root.exists():
                if not root.is_dir():
                    raise ConfigError(f"run directory {root} is a file, not a directory")
                if any(root.iterdir()):
                    if not overwrite:
                        raise ConfigError(self._exists_message())
                    self._empty()
            root.mkdir(parents=True, exist_ok=True)
            atomic_write_text(
                self.marker_path, "a run directory of gantry-sb3 (gantry-sb3 train)\n"
            )
            if config_text is not None:
                atomic_write_text(self.config_path, config_text)
        except OSError as exc:
            raise ConfigError(f"cannot create run directory {root}: {self._why(exc)}") from None

    def _why(self, exc: OSError) -> str:
        if exc.errno in (errno.ENOTDIR, errno.EEXIST):
            for parent in (self.root, *self.root.parents):
                if parent.exists() and not parent.is_dir():
                    return f"{parent} is a file, not a directory"
        return exc.strerror or str(exc)

    def _exists_message(self) -> str:
        root = self.root
        if not self.is_run_directory():
            return (
                f"{root} exists and is not a run directory of gantry-sb3; choose another --run-dir"
            )
        try:
            current = self.read_checkpoint_state()
        except ConfigError as exc:
            return (
                f"run directory {root} exists and its checkpoint cannot be used ({exc}); "
                "pass --overwrite to start it again, or choose another --run-dir"
            )
        if current is None:
            return (
                f"run directory {root} exists and holds no checkpoint to resume; "
                "pass --overwrite to start it again, or choose another --run-dir"
            )
        return (
            f"run directory {root} exists (checkpoint at episode {current['episode']}); "
            f"continue it with --resume {root}, pass --overwrite to start it again, "
            "or choose another --run-dir"
        )

    def _empty(self) -> None:
        root = self.root
        here = Path.cwd().resolve()
        target = root.resolve()
        if target == here or target in here.parents:
            what = "is" if target == here else "contains"
            raise ConfigError(f"refusing to overwrite {root}: it {what} the working directory")
        if not self.is_run_directory():
            raise ConfigError(
                f"refusing to overwrite {root}: it is not a run directory of gantry-sb3 "
                f"(no {MARKER}, and files a run does not write); choose another --run-dir"
            )
        # The marker goes last, so a removal cut short still leaves a recognisable run.
        if not self.marker_path.is_file():
            atomic_write_text(
                self.marker_path, "a run directory of gantry-sb3 (gantry-sb3 train)\n"
            )
        for child in root.iterdir():
            if child.name == MARKER:
                continue
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()

    # ---- checkpoint -------------------------------------------------------------------------
    def read_state(self) -> dict[str, Any]:
        """The state of the last complete checkpoint; ConfigError if there is none or it is damaged."""
        state = self.read_checkpoint_state()
        if state is None:
            raise ConfigError(f"{self.root} has no checkpoint to resume from")
        return state

    def read_checkpoint_state(self) -> dict[str, Any] | None:
        current = self._current()
        return None if current is None else _read_state_file(current.state_path)

    def checkpoint_episode(self) -> int | None:
        """Episode of the last complete checkpoint; None if there is none or it is unreadable."""
        try:
            state = self.read_checkpoint_state()
        except ConfigError:
            return None
        return None if state is None else int(state["episode"])

    def verify_checkpoint(self, n_agents: int) -> Checkpoint | None:
        """The last complete checkpoint, checked whole; None if the run has none and no episodes.

        ConfigError names what is damaged: a missing or truncated model, replay buffer or
        state.json, files of different checkpoints, metrics.csv without the checkpoint's rows.
        Reads only: nothing on disk changes.
        """
        current = self._current()
        if current is None:
            recorded = self.metric_episodes()
            legacy = Checkpoint(self.root, {}, legacy=True)
            if any(legacy.model_path(i).is_file() for i in self.agent_indices()):
                raise ConfigError(f"{legacy.state_path} is missing")
            if recorded:
                raise ConfigError(
                    f"{self.root} has {len(recorded)} episode(s) in metrics.csv but no "
                    f"checkpoint ({CHECKPOINT}/ is missing)"
                )
            return None
        state = _read_state_file(current.state_path)
        cp = Checkpoint(current.directory, state, current.legacy)
        if not cp.legacy:
            self._verify_files(cp)
        steps = state.get("num_timesteps")
        if not isinstance(steps, list) or not all(isinstance(s, int) for s in steps):
            raise ConfigError(f"{cp.state_path} is damaged (no step count per agent)")
        if len(steps) != n_agents:
            raise ConfigError(
                f"{cp.state_path} is a checkpoint of {len(steps)} agent(s); the run has {n_agents}"
            )
        for i in range(n_agents):
            path = cp.model_path(i)
            if not path.is_file():
                raise ConfigError(f"{path} is missing")
            saved = _zip_timesteps(path)
            if saved != steps[i]:
                raise ConfigError(
                    f"{path} and {cp.state_path} are of different checkpoints (the model is at "
                    f"step {saved}, state.json says {steps[i]})"
                )
            replay = cp.replay_path(i)
            if state.get("save_replay"):
                if not replay.is_file():
                    raise ConfigError(f"{replay} is missing")
                if cp.legacy and not _ends_like_pickle(replay):
                    raise ConfigError(f"{replay} is truncated or damaged")
        self._verify_metrics(cp.episode)
        return cp

    def _verify_files(self, cp: Checkpoint) -> None:
        files = cp.state.get("files")
        if not isinstance(files, dict) or not files:
            raise ConfigError(f"{cp.state_path} is damaged (no list of the checkpoint's files)")
        for name, meta in files.items():
            path = cp.directory / name
            if not path.is_file():
                raise ConfigError(f"{path} is missing")
            found = _digest(path)
            if not isinstance(meta, dict) or found["bytes"] != meta.get("bytes"):
                raise ConfigError(
                    f"{path} is truncated or damaged ({found['bytes']} bytes, state.json says "
                    f"{meta.get('bytes') if isinstance(meta, dict) else '?'})"
                )
            if found["sha256"] != meta.get("sha256"):
                raise ConfigError(f"{path} is damaged (its SHA-256 differs from state.json's)")

    def _verify_metrics(self, episode: int) -> None:
        if episode == 0:
            return
        if not self.metrics_path.is_file():
            raise ConfigError(
                f"{self.metrics_path} is missing (the checkpoint is at episode {episode})"
            )
        kept = [e for e in self.metric_episodes() if e <= episode]
        if kept != list(range(1, episode + 1)):
            missing = sorted(set(range(1, episode + 1)) - set(kept))
            twice = sorted({e for e in kept if kept.count(e) > 1})
            what = (
                f"episode {missing[0]} is missing"
                if missing
                else f"episode {twice[0]} is there twice"
            )
            raise ConfigError(
                f"{self.metrics_path} does not hold episodes 1..{episode} of the checkpoint "
                f"once each ({what})"
            )

    def metric_episodes(self) -> list[int]:
        """Episode numbers of metrics.csv's complete rows, in file order."""
        if not self.metrics_path.is_file():
            return []
        try:
            _, rows = _metric_lines(self.metrics_path)
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise ConfigError(f"{self.metrics_path} cannot be read ({exc})") from None
        return [int(r[0]) for r in rows]

    def write_checkpoint(
        self, state: dict[str, Any], write_files: Callable[[Checkpoint], None]
    ) -> None:
        """Write one checkpoint as a unit: ``write_files`` fills a fresh directory, state.json
        (with every file's size and SHA-256) goes last, then the directory is renamed into place.

        On any failure, a full disk or a second Ctrl-C, the previous checkpoint stays whole.
        """
        new = self.root / _NEW_CHECKPOINT
        current = self.root / CHECKPOINT
        old = self.root / _OLD_CHECKPOINT
        if new.exists():  # a write cut short earlier: never part of a checkpoint
            shutil.rmtree(new)
        new.mkdir(parents=True)
        try:
            write_files(Checkpoint(new, {}))
            files = {}
            for p in sorted(new.iterdir()):
                _fsync(p)
                files[p.name] = _digest(p)
            atomic_write_text(new / STATE, json.dumps({**state, "files": files}, indent=2))
            _fsync(new)
        except BaseException:
            shutil.rmtree(new, ignore_errors=True)
            raise
        if current.is_dir():
            if old.exists():  # left by an earlier swap that was cut short after its second rename
                shutil.rmtree(old)
            os.rename(current, old)
        os.rename(new, current)
        _fsync(self.root)
        shutil.rmtree(old, ignore_errors=True)
        self._remove_legacy_checkpoint()

    def _remove_legacy_checkpoint(self) -> None:
        # The earlier layout's files are stale once a checkpoint/ exists; a legacy state.json
        # would otherwise still be read by tools that look for it.
        legacy = Checkpoint(self.root, {}, legacy=True)
        _unlink_quietly(legacy.state_path)
        for i in self.agent_indices():
            _unlink_quietly(legacy.model_path(i))
            _unlink_quietly(legacy.replay_path(i))


def _ends_like_pickle(path: Path) -> bool:
    """Every pickle ends with the STOP opcode; a cut-off one almost never does."""
    with path.open("rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() == 0:
            return False
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"."


class MetricsWriter:
    """Appends one row per episode to metrics.csv (flushed, so a crash loses no row).

    ``keep_episodes``: rows up to this episode are kept (a resumed run); rows after it are
    dropped, since those episodes are trained again. None: a new file.
    """

    def __init__(self, path: Path, n_agents: int, keep_episodes: int | None = None) -> None:
        self.fields = [
            *METRIC_FIELDS,
            *(f"actions_{i}" for i in range(n_agents)),
            *(f"blocked_seconds_{i}" for i in range(n_agents)),
            *(f"invalid_{i}" for i in range(n_agents)),
            *(f"loss_{i}" for i in range(n_agents)),
        ]
        self.path = path
        rows: list[dict[str, str]] = []
        if keep_episodes and path.is_file():
            header, lines = _metric_lines(path)
            rows = [dict(zip(header, r, strict=True)) for r in lines]
            rows = [r for r in rows if int(r["episode"]) <= keep_episodes]
        atomic_write(path, lambda p: self._write_rows(p, rows))
        self._file = path.open("a", newline="", encoding="utf-8")
        self._writer = self._dict_writer(self._file)

    def _dict_writer(self, f: Any) -> csv.DictWriter[str]:
        # "\n", not csv's default "\r\n": metrics.csv is a text file for Unix tools too.
        return csv.DictWriter(
            f, fieldnames=self.fields, lineterminator="\n", restval="", extrasaction="ignore"
        )

    def _write_rows(self, p: Path, rows: Sequence[dict[str, Any]]) -> None:
        with p.open("w", newline="", encoding="utf-8") as f:
            w = self._dict_writer(f)
            w.writeheader()
            w.writerows(rows)

    def write(self, row: dict[str, Any]) -> None:
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def read_metrics(path: Path) -> list[dict[str, float]]:
    header, rows = _metric_lines(path)
    return [
        {k: float(v) if v != "" else float("nan") for k, v in zip(header, r, strict=True)}
        for r in rows
    ]
