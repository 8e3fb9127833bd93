"""Run directories and checkpoints under faults: --overwrite, interrupts, kills, damage, I/O errors.

Each test reproduces a failure of issue 17 (items 1, 2, 3, 4, 8 and metrics.csv's CRLF endings);
the last ones kill training with SIGKILL at random moments and resume it each time.
"""

from __future__ import annotations

import csv
import errno
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
import traceback
import zipfile
from pathlib import Path

import pytest
import yaml
from stable_baselines3.common.base_class import BaseAlgorithm
from typer.testing import CliRunner

import gantry_sb3.presets
from gantry_sb3.cli.app import app
from gantry_sb3.config.run import RunConfig, load_run_config
from gantry_sb3.learning.recorder import EpisodeRecorder
from gantry_sb3.learning.rundir import MetricsWriter, RunDirectory
from gantry_sb3.learning.trainer import Trainer

TINY = {
    "env": {"episode_minutes": 2.0},
    "agent": {"learning_starts": 100, "buffer_size": 5_000, "epsilon_decay": 0.9},
    "training": {"episodes": 4, "checkpoint_every": 2, "best_window": 2},
}
PRESET = Path(gantry_sb3.presets.__file__).parent / "exp2-restricted.yaml"
runner = CliRunner()


def tiny(**training: object) -> RunConfig:
    over = {k: dict(v) for k, v in TINY.items()}
    over["training"].update(training)
    return load_run_config("exp2-restricted", overrides=over)


def tiny_file(path: Path, env: dict[str, object] | None = None, **training: object) -> Path:
    data = yaml.safe_load(PRESET.read_text())
    for section, values in TINY.items():
        data[section] = {**(data.get(section) or {}), **values}
    data["training"].update(training)
    data["env"].update(env or {})
    path.write_text(yaml.safe_dump(data))
    return path


def invoke(*args: str | Path) -> tuple[int, str, str]:
    """Exit code, stdout, stderr; an escaped exception shows as its traceback in stderr."""
    res = runner.invoke(app, [str(a) for a in args])
    err = res.stderr
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        err += "".join(traceback.format_exception(res.exception))
    return res.exit_code, res.stdout, err


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def episodes(run: RunDirectory) -> list[int]:
    with run.metrics_path.open(newline="") as f:
        return [int(r["episode"]) for r in csv.DictReader(f)]


def zip_steps(path: Path) -> int:
    with zipfile.ZipFile(path) as zf:
        return int(json.loads(zf.read("data"))["num_timesteps"])


def assert_checkpoint_consistent(run: RunDirectory, n: int = 2) -> int:
    """Every agent's checkpoint model belongs to the checkpoint's state; its episode."""
    state = run.read_state()
    steps = [zip_steps(run.model_path(i, "checkpoint")) for i in range(n)]
    assert steps == state["num_timesteps"], (steps, state["num_timesteps"])
    return int(state["episode"])


def tree(root: Path) -> dict[str, tuple[int, int, str]]:
    """Every file under root: size, mtime and SHA-256, to show that nothing changed."""
    return {
        str(p.relative_to(root)): (
            p.stat().st_size,
            p.stat().st_mtime_ns,
            hashlib.sha256(p.read_bytes()).hexdigest(),
        )
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def train_api(cfg: RunConfig, root: Path, resume: bool = False) -> RunDirectory:
    run = RunDirectory(root)
    if not resume:
        run.create()
    Trainer(cfg, run, resume=resume).run()
    return run


# ---- item 1: --overwrite ----------------------------------------------------------------------
def test_overwrite_keeps_a_directory_that_is_not_a_run(tmp_path: Path) -> None:
    cfg = tiny_file(tmp_path / "tiny.yaml", episodes=1)
    mine = tmp_path / "mine"
    (mine / "sub").mkdir(parents=True)
    (mine / "thesis.tex").write_text("years of work")
    (mine / "sub" / "data.csv").write_text("1,2\n")
    (mine / "config.yaml").write_text("not a run's\n")  # even with a config.yaml
    before = tree(mine)
    code, _, err = invoke("train", "-c", cfg, "--run-dir", mine, "--overwrite", "--no-progress")
    assert code == 2
    assert "refusing to overwrite" in one_error_line(err)
    assert "not a run directory" in err
    assert tree(mine) == before


def test_overwrite_never_removes_the_working_directory_or_its_parents(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run = train_api(tiny(episodes=1), tmp_path / "run")
    (run.root / "notes.txt").write_text("kept")
    cfg = tiny_file(tmp_path / "tiny.yaml", episodes=1)
    before = tree(tmp_path)
    monkeypatch.chdir(run.root)
    code, _, err = invoke("train", "-c", cfg, "--run-dir", ".", "--overwrite", "--no-progress")
    assert code == 2
    assert "it is the working directory" in one_error_line(err)
    monkeypatch.chdir(run.root / "agent_0")
    code, _, err = invoke("train", "-c", cfg, "--run-dir", "..", "--overwrite", "--no-progress")
    assert code == 2
    assert "it contains the working directory" in one_error_line(err)
    assert tree(tmp_path) == before


@pytest.mark.parametrize("legacy", [False, True])
def test_overwrite_replaces_a_run_directory(tmp_path: Path, legacy: bool) -> None:
    run = train_api(tiny(episodes=1), tmp_path / "run")
    if legacy:  # a run written before the marker and checkpoint/ existed
        to_legacy(run)
    (run.root / "evaluation_best.json").write_text("{}")
    cfg = tiny_file(tmp_path / "tiny.yaml", episodes=2)
    code, out, err = invoke(
        "train", "-c", cfg, "--run-dir", run.root, "--overwrite", "--no-progress"
    )
    assert code == 0, err
    assert "done: 2 episodes" in out
    assert episodes(run) == [1, 2]
    assert not (run.root / "evaluation_best.json").exists()
    assert not (run.root / "state.json").exists()
    assert assert_checkpoint_consistent(run) == 2


def test_train_into_a_run_suggests_resume_only_with_a_checkpoint(tmp_path: Path) -> None:
    cfg_file = tiny_file(tmp_path / "tiny.yaml", episodes=2)
    # A run killed before its first checkpoint: config.yaml, nothing else.
    empty = RunDirectory(tmp_path / "empty")
    empty.root.mkdir()
    empty.config_path.write_text(load_run_config(config=cfg_file).to_yaml())
    code, _, err = invoke("train", "-c", cfg_file, "--run-dir", empty.root, "--no-progress")
    assert code == 2
    line = one_error_line(err)
    assert "no checkpoint" in line and "--resume" not in line and "--overwrite" in line
    # --resume still works on it: there is nothing to lose, it starts from episode 0.
    code, out, err = invoke("train", "--resume", empty.root, "--no-progress")
    assert code == 0, err
    assert "starts from episode 0" in out
    assert episodes(empty) == [1, 2]
    # A run with a checkpoint: --resume is the way on.
    run = train_api(tiny(episodes=1), tmp_path / "run")
    code, _, err = invoke("train", "-c", cfg_file, "--run-dir", run.root, "--no-progress")
    assert code == 2
    assert f"--resume {run.root}" in one_error_line(err)


# ---- item 2: a checkpoint is one unit ---------------------------------------------------------
def test_interrupt_during_a_checkpoint_keeps_the_previous_one_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C after agent 0's model of a checkpoint is written, before agent 1's."""
    saves = {"agent_1": 0}
    original = BaseAlgorithm.save

    def save(self: BaseAlgorithm, path: str | Path, *args: object, **kw: object) -> None:
        p = str(path)
        if "checkpoint" in p and "agent_1" in p:
            saves["agent_1"] += 1
            if saves["agent_1"] >= 2:
                raise KeyboardInterrupt
        original(self, path, *args, **kw)

    monkeypatch.setattr(BaseAlgorithm, "save", save)
    run = RunDirectory(tmp_path / "run")
    run.create()
    with pytest.raises(KeyboardInterrupt):
        Trainer(tiny(mode="alternating", episodes=6), run).run()
    done = assert_checkpoint_consistent(run)
    monkeypatch.setattr(BaseAlgorithm, "save", original)
    Trainer(tiny(mode="alternating", episodes=6), run, resume=True).run()
    assert episodes(run) == list(range(1, 7))
    assert done < 6


def test_second_ctrl_c_while_checkpointing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C, then Ctrl-C again while the interrupt's checkpoint is being written."""
    sent: list[str] = []
    write = MetricsWriter.write
    save = BaseAlgorithm.save

    def write_row(self: MetricsWriter, row: dict[str, object]) -> None:
        write(self, row)
        if row["episode"] == 3 and not sent:
            sent.append("first")
            os.kill(os.getpid(), signal.SIGINT)

    def save_model(self: BaseAlgorithm, path: str | Path, *args: object, **kw: object) -> None:
        if sent == ["first"] and "agent_1" in str(path) and "checkpoint" in str(path):
            sent.append("second")
            os.kill(os.getpid(), signal.SIGINT)
        save(self, path, *args, **kw)

    monkeypatch.setattr(MetricsWriter, "write", write_row)
    monkeypatch.setattr(BaseAlgorithm, "save", save_model)
    cfg = tiny_file(tmp_path / "tiny.yaml", mode="alternating", episodes=1000, checkpoint_every=2)
    root = tmp_path / "run"
    code, _, err = invoke("train", "-c", cfg, "--run-dir", root, "--no-progress")
    assert sent == ["first", "second"]
    assert code == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted again" in lines[0], err
    assert f"--resume {root}" in lines[0]
    run = RunDirectory(root)
    assert f"episode {assert_checkpoint_consistent(run)})" in lines[0]
    monkeypatch.setattr(MetricsWriter, "write", write)
    monkeypatch.setattr(BaseAlgorithm, "save", save)
    code, _, err = invoke("train", "--resume", root, "--episodes", "5", "--no-progress")
    assert code == 0, err
    assert episodes(run) == [1, 2, 3, 4, 5]


# ---- item 3: SIGTERM, and SIGKILL before the first checkpoint ---------------------------------
def _cli(*args: str | Path) -> list[str]:
    return [sys.executable, "-m", "gantry_sb3", *map(str, args)]


def _start(*args: str | Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        _cli(*args),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        # A test run started with `&` inherits SIGINT ignored; the child gets the default back.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _wait_rows(run: RunDirectory, n: int, proc: subprocess.Popen[str]) -> None:
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if run.metrics_path.is_file() and len(run.metrics_path.read_text().splitlines()) > n:
            return
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"no {n} rows: {proc.communicate()}")


def _communicate(proc: subprocess.Popen[str]) -> tuple[str, str]:
    try:
        return proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise


def test_sigterm_checkpoints_like_ctrl_c(tmp_path: Path) -> None:
    # No periodic checkpoint before the signal: everything since comes from the SIGTERM one.
    cfg = tiny_file(tmp_path / "tiny.yaml", episodes=100_000, checkpoint_every=10_000)
    root = tmp_path / "run"
    run = RunDirectory(root)
    proc = _start("train", "-c", cfg, "--run-dir", root, "--no-progress")
    _wait_rows(run, 3, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = _communicate(proc)
    assert proc.returncode == 143, f"stdout: {out}\nstderr: {err}"
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"resume with `gantry-sb3 train --resume {root}`" in lines[0], err
    state = run.read_state()
    stopped = assert_checkpoint_consistent(run)
    assert state["interrupted"] and stopped >= 3
    assert episodes(run)[:stopped] == list(range(1, stopped + 1))
    res = subprocess.run(
        _cli("train", "--resume", root, "--episodes", stopped + 2, "--no-progress"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert f"resuming {root} from episode {stopped}" in res.stdout
    assert episodes(run) == list(range(1, stopped + 3))


def test_sigkill_before_the_first_periodic_checkpoint_can_be_resumed(tmp_path: Path) -> None:
    cfg = tiny_file(tmp_path / "tiny.yaml", episodes=100_000, checkpoint_every=10_000)
    root = tmp_path / "run"
    run = RunDirectory(root)
    proc = _start("train", "-c", cfg, "--run-dir", root, "--no-progress")
    _wait_rows(run, 2, proc)
    proc.kill()
    _communicate(proc)
    res = subprocess.run(
        _cli("train", "--resume", root, "--episodes", "3", "--no-progress"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert f"resuming {root} from episode 0" in res.stdout
    assert episodes(run) == [1, 2, 3]
    assert run.read_state()["episode"] == 3 and not run.read_state()["interrupted"]


# ---- item 4: --resume on a damaged run --------------------------------------------------------
def to_legacy(run: RunDirectory) -> None:
    """The layout before checkpoint/: agent_<i>/checkpoint.zip, replay.pkl and state.json."""
    cp = run.root / "checkpoint"
    if not cp.is_dir():
        return  # already so
    state = json.loads((cp / "state.json").read_text())
    state.pop("files")
    (run.root / "state.json").write_text(json.dumps(state))
    for i in (0, 1):
        run.agent_dir(i).mkdir(exist_ok=True)
        shutil.move(cp / f"agent_{i}.zip", run.agent_dir(i) / "checkpoint.zip")
        if (cp / f"agent_{i}_replay.pkl").is_file():
            shutil.move(cp / f"agent_{i}_replay.pkl", run.agent_dir(i) / "replay.pkl")
    shutil.rmtree(cp)
    (run.root / ".gantry-sb3-run").unlink()


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A run at episode 2 with replay buffers, and agent 1's checkpoint model of episode 1."""
    root = tmp_path_factory.mktemp("damaged") / "run"
    train_api(tiny(episodes=1, checkpoint_every=1, save_replay=True), root)
    older = root.parent / "agent_1_episode_1.zip"
    shutil.copy(RunDirectory(root).model_path(1, "checkpoint"), older)
    train_api(tiny(episodes=2, checkpoint_every=1, save_replay=True), root, resume=True)
    return root, older


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


DAMAGE = {
    "missing model": ("agent_1.zip", lambda p, old: p.unlink()),
    "truncated model": ("agent_0.zip", lambda p, old: _truncate(p)),
    "missing state": ("state.json", lambda p, old: p.unlink()),
    "empty state": ("state.json", lambda p, old: p.write_text("")),
    "truncated state": ("state.json", lambda p, old: _truncate(p)),
    "models of two checkpoints": ("agent_1.zip", lambda p, old: shutil.copy(old, p)),
    "truncated replay": ("agent_0_replay.pkl", lambda p, old: _truncate(p)),
    "metrics without the checkpoint's rows": (
        "metrics.csv",
        lambda p, old: p.write_text("".join(p.read_text().splitlines(keepends=True)[:2])),
    ),
}
LEGACY_NAMES = {
    "agent_1.zip": "agent_1/checkpoint.zip",
    "agent_0.zip": "agent_0/checkpoint.zip",
    "agent_0_replay.pkl": "agent_0/replay.pkl",
}


@pytest.mark.parametrize("legacy", [False, True], ids=["checkpoint-dir", "earlier-layout"])
@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_run_is_refused_and_left_unchanged(
    stopped_run: tuple[Path, Path], tmp_path: Path, damage: str, legacy: bool
) -> None:
    root = tmp_path / "run"
    shutil.copytree(stopped_run[0], root)
    run = RunDirectory(root)
    name, harm = DAMAGE[damage]
    if legacy:
        to_legacy(run)
        path = root / LEGACY_NAMES.get(name, name)
    else:
        path = root / ("metrics.csv" if name == "metrics.csv" else f"checkpoint/{name}")
    harm(path, stopped_run[1])
    before = tree(root)
    code, _, err = invoke("train", "--resume", root, "--episodes", "4", "--no-progress")
    assert code == 2, err
    assert str(path) in one_error_line(err)
    assert tree(root) == before


def test_undamaged_earlier_layout_resumes(stopped_run: tuple[Path, Path], tmp_path: Path) -> None:
    root = tmp_path / "run"
    shutil.copytree(stopped_run[0], root)
    run = RunDirectory(root)
    to_legacy(run)
    code, out, err = invoke("train", "--resume", root, "--episodes", "3", "--no-progress")
    assert code == 0, err
    assert f"resuming {root} from episode 2" in out
    assert episodes(run) == [1, 2, 3]
    assert assert_checkpoint_consistent(run) == 3
    assert not (root / "state.json").exists()  # the earlier layout's files are gone
    assert not (root / "agent_0" / "checkpoint.zip").exists()


# ---- item 8: I/O errors -----------------------------------------------------------------------
@pytest.mark.parametrize("where", ["proc", "sys", "below a file", "a file"])
def test_run_dir_that_cannot_be_created(tmp_path: Path, where: str) -> None:
    (tmp_path / "file").write_text("x")
    run_dir = {
        "proc": Path("/proc/gantry-sb3-test/run"),
        "sys": Path("/sys/gantry-sb3-test"),
        "below a file": tmp_path / "file" / "run",
        "a file": tmp_path / "file",
    }[where]
    cfg = tiny_file(tmp_path / "tiny.yaml", episodes=1)
    code, _, err = invoke("train", "-c", cfg, "--run-dir", run_dir, "--no-progress")
    assert code == 2, err
    line = one_error_line(err)
    assert str(run_dir) in line
    if where in ("below a file", "a file"):
        assert f"{tmp_path / 'file'} is a file" in line
    assert (tmp_path / "file").read_text() == "x"


def test_disk_full_while_writing_metrics(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write = MetricsWriter.write

    def write_row(self: MetricsWriter, row: dict[str, object]) -> None:
        if row["episode"] == 4:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        write(self, row)

    monkeypatch.setattr(MetricsWriter, "write", write_row)
    cfg = tiny_file(tmp_path / "tiny.yaml", episodes=6, checkpoint_every=2)
    root = tmp_path / "run"
    code, _, err = invoke("train", "-c", cfg, "--run-dir", root, "--no-progress")
    assert code == 1, err
    line = one_error_line(err)
    run = RunDirectory(root)
    assert "No space left on device" in line and str(run.metrics_path) in line
    done = assert_checkpoint_consistent(run)
    assert f"checkpoint (episode {done}) is intact" in line and done == 3
    monkeypatch.setattr(MetricsWriter, "write", write)
    code, _, err = invoke("train", "--resume", root, "--no-progress")
    assert code == 0, err
    assert episodes(run) == [1, 2, 3, 4, 5, 6]


def test_disk_full_during_the_final_checkpoint_keeps_the_previous_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    checkpoint, save = EpisodeRecorder.checkpoint, BaseAlgorithm.save
    final = []

    def checkpoint_run(self: EpisodeRecorder, extra: dict[str, object] | None = None) -> None:
        if extra is not None and extra.get("interrupted") is False:
            final.append(True)
        checkpoint(self, extra)

    def save_model(self: BaseAlgorithm, path: str | Path, *args: object, **kw: object) -> None:
        if final and "agent_1" in str(path):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        save(self, path, *args, **kw)

    monkeypatch.setattr(EpisodeRecorder, "checkpoint", checkpoint_run)
    monkeypatch.setattr(BaseAlgorithm, "save", save_model)
    cfg = tiny_file(tmp_path / "tiny.yaml", episodes=4, checkpoint_every=2)
    root = tmp_path / "run"
    code, _, err = invoke("train", "-c", cfg, "--run-dir", root, "--no-progress")
    assert final, "the final checkpoint was not reached"
    assert code == 1, err
    line = one_error_line(err)
    assert "No space left on device" in line
    run = RunDirectory(root)
    assert assert_checkpoint_consistent(run) == 2
    assert "checkpoint (episode 2) is intact" in line
    monkeypatch.setattr(EpisodeRecorder, "checkpoint", checkpoint)
    monkeypatch.setattr(BaseAlgorithm, "save", save)
    code, _, err = invoke("train", "--resume", root, "--no-progress")
    assert code == 0, err
    assert episodes(run) == [1, 2, 3, 4]
    assert not run.read_state()["interrupted"]


# ---- item 11 (last part): line endings --------------------------------------------------------
def test_metrics_csv_has_unix_line_endings(stopped_run: tuple[Path, Path]) -> None:
    data = (stopped_run[0] / "metrics.csv").read_bytes()
    assert data.count(b"\n") == 3  # header and two episodes
    assert b"\r" not in data


# ---- fault injection: SIGKILL at random moments -----------------------------------------------
def _wait_training(run: RunDirectory, before: int | None, proc: subprocess.Popen[str]) -> None:
    """Until the trainer has (re)written metrics.csv: models built, training about to start."""
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if run.metrics_path.is_file() and run.metrics_path.stat().st_mtime_ns != before:
            return
        time.sleep(0.01)


def _kill_and_resume_cycles(tmp_path: Path, kills: int, seed: int) -> None:
    """Kill training (SIGKILL) at random moments, `kills` times, resuming it each time.

    After every kill, the run must hold a complete checkpoint whose models agree with its state,
    and metrics.csv episodes 1..k once each (k at least the checkpoint's episode); the next
    resume must go on from exactly that checkpoint and keep its rows as they were. At the end
    a last resume completes the run: episodes 1..E, each exactly once.
    """
    rng = random.Random(seed)
    # Short episodes, a checkpoint every two with replay buffers, best models often: kills
    # land in every kind of write. The budget is never reached while killing; the last resume sets it.
    cfg = tiny_file(
        tmp_path / "tiny.yaml",
        env={"episode_minutes": 4.0},
        episodes=1_000_000,
        checkpoint_every=2,
        best_tie_break_actions=True,
        save_replay=True,  # larger checkpoints: more kills land inside their writes
    )
    root = tmp_path / "run"
    run = RunDirectory(root)
    kept: list[str] = []  # metrics rows up to the checkpoint, as they were
    checkpoint_episode = 0
    total = 0  # the budget of the last resume
    seen = dict.fromkeys(
        ("before config.yaml", "during a checkpoint write", "between the renames",
         "rows after the checkpoint", "a cut-off row"), 0
    )  # fmt: skip
    for cycle in range(kills + 1):
        last = cycle == kills
        started = run.config_path.is_file()
        if started:  # what the resume must say it starts from
            expected = (
                f"resuming {root} from episode {checkpoint_episode}"
                if run.read_checkpoint_state() is not None
                else "has no checkpoint yet: training starts from episode 0"
            )
        if not started:  # the first start, or a kill before config.yaml was written
            args: list[str | Path] = ["train", "-c", cfg, "--run-dir", root, "--overwrite"]
        else:
            args = ["train", "--resume", root]
        if last:
            total = checkpoint_episode + 6
            args += ["--episodes", total]
        before = run.metrics_path.stat().st_mtime_ns if run.metrics_path.is_file() else None
        proc = _start(*args, "--no-progress")
        lines: list[str] = []

        def read(proc: subprocess.Popen[str] = proc, lines: list[str] = lines) -> None:
            assert proc.stdout is not None
            lines.extend(proc.stdout)

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        if not last:
            if rng.random() < 0.25:  # anywhere from launch: imports, creation, model building
                time.sleep(rng.uniform(0.0, 6.0))
            else:  # while training: episodes, metrics rows, best models, checkpoints
                _wait_training(run, before, proc)
                time.sleep(rng.uniform(0.0, 1.5))
            proc.kill()
        try:
            proc.wait(timeout=300)
        finally:
            proc.kill()
        reader.join(timeout=10)
        assert proc.stderr is not None
        err = proc.stderr.read()
        if last:
            assert proc.returncode == 0, f"cycle {cycle}: {''.join(lines)}\n{err}"
        else:
            assert proc.returncode == -signal.SIGKILL, f"cycle {cycle}: {''.join(lines)}\n{err}"
        if started and any(line.startswith("training ") for line in lines):
            assert any(expected in line for line in lines), (cycle, lines, err)
        if not run.config_path.is_file():
            seen["before config.yaml"] += 1
            continue
        seen["during a checkpoint write"] += (root / ".checkpoint.new").is_dir()
        seen["between the renames"] += (
            not (root / "checkpoint").is_dir() and (root / ".checkpoint.old").is_dir()
        )
        cp = run.verify_checkpoint(2)  # raises if anything is damaged or mixed
        episode = cp.episode if cp is not None else 0
        if cp is not None:
            assert assert_checkpoint_consistent(run) == episode
        assert episode >= checkpoint_episode or not started, (cycle, episode, checkpoint_episode)
        rows: list[str] = []
        if run.metrics_path.is_file():
            with run.metrics_path.open(newline="") as f:
                rows = f.read().splitlines(keepends=True)[1:]
        complete = [r for r in rows if r.endswith("\n")]  # a row cut off by the kill may end it
        assert [int(r.split(",")[0]) for r in complete] == list(range(1, len(complete) + 1))
        assert len(complete) >= episode
        seen["rows after the checkpoint"] += len(complete) > episode
        seen["a cut-off row"] += len(complete) < len(rows)
        assert complete[: len(kept)] == kept, f"cycle {cycle}: rows up to the checkpoint changed"
        kept, checkpoint_episode = complete[:episode], episode
    print(f"{kills} kills, state left by them: {seen}")  # shown with pytest -s
    assert total > 6, "no kill came after the first periodic checkpoint"
    assert episodes(run) == list(range(1, total + 1))
    state = run.read_state()
    assert state["episode"] == total and not state["interrupted"]
    assert assert_checkpoint_consistent(run) == total
    for i in (0, 1):
        assert run.model_path(i, "final").is_file() and run.model_path(i, "best").is_file()


def test_sigkill_at_random_moments_then_resume(tmp_path: Path) -> None:
    _kill_and_resume_cycles(tmp_path, kills=6, seed=0)


@pytest.mark.slow
def test_sigkill_at_random_moments_many_times(tmp_path: Path) -> None:
    _kill_and_resume_cycles(tmp_path, kills=60, seed=1)
