"""Training through the HTTP bridge: the built-in line as an external simulator must give the
same run as in-process training with the same seed (metrics.csv, wall-clock aside), in both
modes and on resume; an abandoned episode is dropped without a trace in the metrics; and the
``train --listen`` command serves the contract end to end.
"""

from __future__ import annotations

import csv
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from gantry_sb3.bridge.app import create_app
from gantry_sb3.bridge.client import BuiltinLineClient, ClientError
from gantry_sb3.bridge.server import HttpServer, bind
from gantry_sb3.config.run import RunConfig, load_run_config
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.learning.trainer import Trainer
from gantry_sb3.sim.external import ExternalLink

# Small, but with gradient steps, ε decay, validations, checkpoints and (alternating) several
# turns, so that every path the bridge touches is compared.
SMALL = {
    "env": {"episode_minutes": 1.0},
    "agent": {"learning_starts": 120, "buffer_size": 5000, "epsilon_decay": 0.9},
    "training": {
        "episodes": 20,
        "seed": 5,
        "alternate_episodes": 3,
        "validate_every": 10,
        "validation_episodes": 1,
        "validation_minutes": 1,
        "checkpoint_every": 10,
    },
}


def small(mode: str, **training: Any) -> RunConfig:
    over = {**SMALL, "training": {**SMALL["training"], "mode": mode, **training}}
    return load_run_config("exp2-restricted", None, over)


def rows(run: RunDirectory) -> list[dict[str, str]]:
    with open(run.metrics_path) as f:
        return [{k: v for k, v in r.items() if k != "wall_seconds"} for r in csv.DictReader(f)]


def in_process(cfg: RunConfig, root: Path, resume: bool = False) -> RunDirectory:
    run = RunDirectory(root)
    if not resume:
        run.create(overwrite=False, config_text=cfg.to_yaml())
    Trainer(cfg, run, resume=resume).run()
    return run


def over_http(
    cfg: RunConfig,
    root: Path,
    resume: bool = False,
    twin: Callable[[str], None] | None = None,
    timeout: float = 30.0,
) -> RunDirectory:
    """Train with the built-in line as the HTTP client (``twin(url)``, default: the whole
    budget), in its own thread."""
    run = RunDirectory(root)
    if not resume:
        run.create(overwrite=False, config_text=cfg.to_yaml())
    link = ExternalLink(cfg.line, timeout=timeout, episode_seconds=cfg.env.episode_seconds)
    trainer = Trainer(cfg, run, resume=resume, external=link)
    http = HttpServer(create_app(link), bind("127.0.0.1", 0)).start()
    errors: list[BaseException] = []

    def drive() -> None:
        try:
            if twin is not None:
                twin(http.url)
            else:
                with BuiltinLineClient(http.url, cfg.line) as client:
                    client.run()
        except BaseException as exc:
            errors.append(exc)
            trainer.request_stop()  # else the trainer would wait for the twin forever

    thread = threading.Thread(target=drive, daemon=True)
    thread.start()
    try:
        trainer.run()
    except KeyboardInterrupt:  # stopped, by request_stop above: the twin's error says why
        assert errors
    finally:
        link.close()
        http.stop()
    thread.join(10)
    assert not errors, errors
    return run


@pytest.mark.parametrize("mode", ["threaded", "alternating"])
def test_http_training_gives_the_in_process_metrics(tmp_path: Path, mode: str) -> None:
    cfg = small(mode)
    expected = rows(in_process(cfg, tmp_path / "in"))
    run = over_http(cfg, tmp_path / "http")
    got = rows(run)
    assert len(got) == 20
    assert any(r["loss_0"] for r in got) and any(r["loss_1"] for r in got)  # it learned
    assert got == expected
    for i in range(2):
        assert run.model_path(i, "final").is_file() and run.model_path(i, "best").is_file()
    assert (run.root / "checkpoint" / "state.json").is_file()
    assert any(run.tensorboard.rglob("events.out.tfevents.*"))


def guided_small() -> RunConfig:
    over = {**SMALL, "agent": {**SMALL["agent"], "defaults": "guided", "pretrain_steps": 20}}
    over["training"] = {**SMALL["training"], "guard_minutes": 1.0}
    cfg = load_run_config("exp2-restricted", None, over)
    assert cfg.agent.guided and cfg.agent.rule_guard and cfg.env.rule_hint
    return cfg


def test_the_guided_default_trains_over_http_and_guards_its_models(tmp_path: Path) -> None:
    # The default learner asks the rules at every decision, on the mirrored state, and
    # calibrates its guard after training on the built-in line, as the validations do
    run = over_http(guided_small(), tmp_path / "http")
    assert len(rows(run)) == 20
    guard = json.loads((run.root / "guard.json").read_text())
    assert set(guard) == {"best", "final"}
    for i in range(2):
        assert run.model_path(i, "final").is_file() and run.model_path(i, "best").is_file()


def test_the_guided_default_learns_over_http_as_in_process(tmp_path: Path) -> None:
    # The rules read the mirrored state (a driving loader's occupancy among it): their advice,
    # hence the warm-up, the margin loss and the hint, must be the built-in line's
    cfg = guided_small()
    run = over_http(cfg, tmp_path / "http")
    assert rows(run) == rows(in_process(cfg, tmp_path / "in"))
    assert (run.root / "guard.json").read_text() == (tmp_path / "in" / "guard.json").read_text()


def test_http_training_resumes_like_in_process(tmp_path: Path) -> None:
    first, more = small("threaded", episodes=6, checkpoint_every=3), {"episodes": 9}
    a = in_process(first, tmp_path / "in")
    in_process(first.model_copy(update={"training": first.training.model_copy(update=more)}),
               a.root, resume=True)  # fmt: skip
    b = over_http(first, tmp_path / "http")
    over_http(first.model_copy(update={"training": first.training.model_copy(update=more)}),
              b.root, resume=True)  # fmt: skip
    assert len(rows(b)) == 9
    assert rows(b) == rows(a)


class Vanishing(BuiltinLineClient):
    """A twin that disappears after ``after`` queries of its first episode."""

    def __init__(self, *args: Any, after: int, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.after = after

    def post(self, route: str, body: dict[str, Any]) -> dict[str, Any]:
        if route == "/v1/query_agent":
            if self.after == 0:
                raise ConnectionAbortedError("the twin crashed")
            self.after -= 1
        return super().post(route, body)


def test_an_abandoned_episode_is_dropped_and_training_goes_on(tmp_path: Path) -> None:
    cfg = small("threaded", episodes=4)

    def twin(url: str) -> None:
        with Vanishing(url, cfg.line, after=30) as crashed, pytest.raises(ConnectionAbortedError):
            crashed.run()
        with BuiltinLineClient(url, cfg.line) as client:
            # Restarted at once, the twin finds its old episode still running.
            with pytest.raises(ClientError, match=r"409 .*is running"):
                client.run_episode()
            time.sleep(2.5)  # the timeout (2 s) passes: it is dropped
            done = client.run()
            assert len(done) == 4 and not done[-1].next_episode
            with pytest.raises(ClientError, match=r"409 .*no more episodes"):
                client.run_episode()

    run = over_http(cfg, tmp_path / "http", twin=twin, timeout=2.0)
    got = rows(run)
    # Four rows for the four ended episodes; the dropped one is not among them.
    assert [r["episode"] for r in got] == ["1", "2", "3", "4"]
    assert all(int(r["actions_0"]) + int(r["actions_1"]) > 30 for r in got)


def test_train_listen_from_the_command_line(tmp_path: Path) -> None:
    """`train --listen` serves the contract; the client entry (`python -m ...bridge.client`)
    trains it to the end. The command runs in a thread here (torch is loaded already)."""
    import socket

    from typer.testing import CliRunner

    from gantry_sb3.bridge.client import main as client_main
    from gantry_sb3.cli.app import app

    with socket.socket() as s:  # a free port for the command to bind
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = ["train", "--agents", "2", "--episodes", "2", "--episode-minutes", "1", "--no-progress",
           "--run-dir", str(tmp_path / "run"), "--listen", f"127.0.0.1:{port}"]  # fmt: skip
    result: list[Any] = []
    command = threading.Thread(target=lambda: result.append(CliRunner().invoke(app, cmd)))
    command.start()
    code = client_main(["--url", f"http://127.0.0.1:{port}", "--wait", "60"])
    command.join(120)
    assert code == 0
    r = result[0]
    assert r.exit_code == 0, r.output
    assert f"listening on http://127.0.0.1:{port}" in r.output
    assert "done: 2 episodes" in r.output
    assert len(rows(RunDirectory(tmp_path / "run"))) == 2


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--listen", "0.0.0.0:0"], "error: --listen 0.0.0.0: not a loopback address"),
        (["--listen", "127.0.0.1:http"], "error: --listen '127.0.0.1:http': the port"),
        (["--token", "t"], "error: --token needs --listen"),
        (["--listen", "127.0.0.1:0", "--sarl"], "error: --listen trains per-agent views"),
        (["--listen", "127.0.0.1:0", "-p", "products-3x2"], "error: --listen: line: the bridge"),
    ],
)
def test_train_listen_refusals_are_one_line_and_write_nothing(
    tmp_path: Path, args: list[str], message: str
) -> None:
    from typer.testing import CliRunner

    from gantry_sb3.cli.app import app

    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", "--agents", "2", "--run-dir", str(run), *args])
    assert r.exit_code == 2, r.output
    assert r.output.startswith(message), r.output
    assert len(r.output.strip().splitlines()) == 1
    assert not run.exists()
