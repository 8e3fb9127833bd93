"""Issue 17, input validation: bad input is refused with one line (exit 2) and leaves no trace.

Each test reproduces one of the reported failures (a hang, a traceback, a silent default, an
overwritten file, a wrong message) and fails on the code before the fix.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.files import ConfigError, load_line_config
from gantry_sb3.config.line import MIN_ACTION_SECONDS
from gantry_sb3.config.run import MAX_SEED, load_run_config
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.learning.trainer import Trainer
from gantry_sb3.sim import Line, LineConfig, LoaderConfig
from gantry_sb3.wrappers import AgentView, EnvConfig, GlobalView, SharedLine

runner = CliRunner()


def invoke(*args: str, timeout: float = 120.0) -> tuple[int, str, str]:
    """Run the CLI in a thread, so that a command that hangs fails the test instead of hanging it."""
    box: dict[str, Any] = {}
    worker = threading.Thread(
        target=lambda: box.update(res=runner.invoke(app, list(args))), daemon=True
    )
    worker.start()
    worker.join(timeout)
    if worker.is_alive():
        pytest.fail(f"`gantry-sb3 {' '.join(args)}` still running after {timeout} s")
    res = box["res"]
    return res.exit_code, res.stdout, res.stderr


def one_line_error(result: tuple[int, str, str], *needles: str) -> str:
    code, _out, err = result
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (code, err)
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# ---------------------------------------------------------------------------- a trained run
TINY = {
    "env": {"episode_minutes": 2.0},
    "agent": {"learning_starts": 100, "buffer_size": 5_000},
    "training": {"episodes": 2, "best_window": 1},
}


@pytest.fixture(scope="module")
def run_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = RunDirectory(tmp_path_factory.mktemp("rel") / "run")
    run.create()
    Trainer(load_run_config("exp2-restricted", overrides=TINY), run).run()
    return run.root


# ---------------------------------------------------------------------------- item 5
def test_evaluation_file_keeps_the_runs_own_longest_validation(
    run_root: Path, tmp_path: Path
) -> None:
    saved = run_root / "evaluation_best.json"
    saved.unlink(missing_ok=True)
    code, out, err = invoke("evaluate", str(run_root), "--episodes", "2", "--hours", "0.2")
    assert code == 0, err
    assert f"saved {saved}" in out
    first = json.loads(saved.read_text())
    assert (first["line"], first["own_line"]) == (str(run_root / "config.yaml"), True)
    assert (first["episodes"], first["hours"], first["seed"]) == (2, 0.2, 10_000)

    # Another line (same layout, slower machines): reported, not saved over the validation.
    line = load_run_config("exp2-restricted").line.model_dump(mode="json")
    slower = write(
        tmp_path / "slower.yaml", yaml.safe_dump({"line": {**line, "processing_times": 12.0}})
    )
    code, out, err = invoke(
        "evaluate", str(run_root), "-c", str(slower), "--episodes", "1", "--hours", "0.1", "--json"
    )
    assert code == 0, err
    other = json.loads(out)
    assert other["line"] == str(slower) and not other["own_line"]
    assert other["saved_to"] is None
    assert json.loads(saved.read_text()) == first

    # A shorter check on the run's own line does not replace the longer validation either.
    code, out, err = invoke("evaluate", str(run_root), "--episodes", "1", "--hours", "0.1")
    assert code == 0, err
    assert "not saved" in out and "longer validation (2 episodes of 0.2 h)" in out
    assert json.loads(saved.read_text()) == first

    # The run's own line named as a preset counts as its own; a longer one replaces the file.
    code, out, err = invoke(
        "evaluate", str(run_root), "-p", "exp2-restricted", "--episodes", "3", "--hours", "0.2",
        "--seed", "5", "--json",
    )  # fmt: skip
    assert code == 0, err
    assert json.loads(out)["saved_to"] == str(saved)
    now = json.loads(saved.read_text())
    assert (now["line"], now["own_line"], now["episodes"], now["seed"]) == (
        "preset exp2-restricted", True, 3, 5,
    )  # fmt: skip


# ---------------------------------------------------------------------------- item 6
def test_simulate_infinite_hours_is_refused_not_a_hang() -> None:
    one_line_error(invoke("simulate", "--hours", "inf", timeout=30), "--hours", "finite")


def test_infinite_episode_minutes_is_refused_before_a_run_exists(tmp_path: Path) -> None:
    run_dir = tmp_path / "r"
    err = one_line_error(
        invoke("train", "--episodes", "1", "--episode-minutes", "inf", "--run-dir", str(run_dir), timeout=60),
        "env.episode_minutes", "finite",
    )  # fmt: skip
    assert "\n" not in err and not run_dir.exists()
    cfg = write(tmp_path / "inf.yaml", "line: {}\nenv:\n  episode_minutes: .inf\n")
    one_line_error(
        invoke("train", "-c", str(cfg), "--episodes", "1", "--run-dir", str(run_dir), timeout=60),
        str(cfg), "env.episode_minutes",
    )  # fmt: skip
    assert not run_dir.exists()
    with pytest.raises(ConfigError, match=r"env\.rewards\.deliver: must be a finite number"):
        load_run_config(overrides={"env": {"rewards": {"deliver": float("inf")}}})


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("line:\n  wait_timeout: 1.0e-9\n", "line.wait_timeout"),
        ("line:\n  idle_time: 1.0e-4\n", "line.idle_time"),
        ("line:\n  travel_times: [.inf, 1, 1, 1, 1, 1, 1]\n", "line.travel_times.0"),
        ("line:\n  arrival_interval: .inf\n", "line.arrival_interval"),
        ("line:\n  arrival_interval: [5, .inf]\n", "line.arrival_interval"),
        ("line:\n  processing_times: .nan\n", "line.processing_times"),
    ],
)
def test_stalling_and_infinite_line_values_are_refused(
    tmp_path: Path, text: str, field: str
) -> None:
    cfg = write(tmp_path / "line.yaml", text)
    one_line_error(
        invoke("simulate", "-c", str(cfg), "--hours", "0.1", timeout=60), str(cfg), field
    )


def test_action_durations_have_a_floor() -> None:
    for name in ("wait_timeout", "idle_time", "load_time", "unload_time"):
        with pytest.raises(ValueError, match=name):
            LineConfig(**{name: MIN_ACTION_SECONDS / 10})
        LineConfig(**{name: MIN_ACTION_SECONDS})
    # At the floor FIFO still crosses an episode in a bounded number of decisions.
    line = Line(LineConfig(wait_timeout=MIN_ACTION_SECONDS), 0)
    from gantry_sb3.sim import FifoController

    stats = line.run(FifoController(), until=60.0)
    assert stats.sim_time == 60.0
    assert sum(sum(a.values()) for a in stats.actions) <= 2 * 60.0 / MIN_ACTION_SECONDS + 100


# ---------------------------------------------------------------------------- item 7
def test_negative_seeds_are_refused(tmp_path: Path, run_root: Path) -> None:
    one_line_error(invoke("simulate", "--seed", "-1", "--hours", "0.1"), "--seed", "-1")
    before = sorted(p.name for p in run_root.iterdir())
    one_line_error(invoke("evaluate", str(run_root), "--seed", "-3", "--episodes", "1"), "--seed")
    one_line_error(invoke("evaluate", str(run_root), "--hours", "inf", timeout=60), "--hours")
    assert sorted(p.name for p in run_root.iterdir()) == before
    run_dir = tmp_path / "neg"
    one_line_error(
        invoke("train", "--episodes", "1", "--seed", "-1", "--run-dir", str(run_dir)),
        "training.seed",
    )
    assert not run_dir.exists()
    for bad in (-1, MAX_SEED + 1):
        with pytest.raises(ConfigError, match=r"training\.seed"):
            load_run_config(overrides={"training": {"seed": bad}})
    cfg = write(tmp_path / "seed.yaml", "line: {}\ntraining:\n  seed: -1\n")
    with pytest.raises(ConfigError, match=r"seed\.yaml: training\.seed"):
        load_run_config(config=cfg)
    assert load_run_config(overrides={"training": {"seed": MAX_SEED}}).training.seed == MAX_SEED


# ---------------------------------------------------------------------------- item 9
def test_config_that_is_not_utf8(tmp_path: Path) -> None:
    cfg = tmp_path / "latin1.yaml"
    cfg.write_bytes("description: Förderband\nline: {}\n".encode("latin-1"))
    for cmd in ("simulate", "bound"):
        one_line_error(invoke(cmd, "-c", str(cfg)), str(cfg), "not UTF-8", "0xf6")
    run_dir = tmp_path / "r"
    one_line_error(invoke("train", "-c", str(cfg), "--run-dir", str(run_dir)), "not UTF-8")
    assert not run_dir.exists()


def test_broken_yaml_is_one_line(tmp_path: Path) -> None:
    cfg = write(tmp_path / "broken.yaml", "line:\n  steps: [1,\n  wait: 2\n")
    one_line_error(invoke("simulate", "-c", str(cfg)), str(cfg), "not valid YAML")


@pytest.mark.parametrize("data", [b"[1, 2, 3]", b'"text"', b'{"policy_class": 3}', b"\xff\xfe"])
def test_zip_whose_data_is_not_an_object(tmp_path: Path, data: bytes) -> None:
    bad = tmp_path / "odd.zip"
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("data", data)
    one_line_error(
        invoke("evaluate", "--agent", str(bad), "--agent", str(bad)),
        str(bad),
        "not a readable SB3 zip",
    )


# ---------------------------------------------------------------------------- item 10
SCRIPT_LINE = LineConfig(
    loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))],
    arrival_interval=1000.0,
    wait_timeout=3.0,
    load_time=3.0,
)


def test_line_apply_refuses_bad_ids_without_changing_anything() -> None:
    line = Line(load_line_config("exp2-restricted"), 0)
    i = line.next_request()
    wait = line.actions.wait
    for loader, action, exc, needle in [
        (i, 3.0, TypeError, "float 3.0"),
        (i, True, TypeError, "bool"),
        (i, -1, ValueError, "action -1 out of range"),
        (i, wait + 1, ValueError, f"action {wait + 1} out of range"),
        (-1, wait, ValueError, "loader -1 out of range"),
        (2, wait, ValueError, "loader 2 out of range"),
        (1.0, wait, TypeError, "loader must be an integer"),
        (i, np.array([1, 2]), ValueError, "shape"),
    ]:
        with pytest.raises(exc, match=needle):
            line.apply(loader, action)
    assert line.loader_target(i) == line.loader_pos(i) and type(line.loader_target(i)) is int
    line.apply(np.int64(i), np.int32(wait))  # numpy integers are fine
    assert line.next_request() == 1 - i


def test_agent_view_step_refuses_bad_actions() -> None:
    view = AgentView(
        SharedLine(load_line_config("exp2-restricted"), EnvConfig(episode_minutes=1), 0), 0
    )
    view.reset()
    n = view.action_space.n
    for bad, exc in [
        (-1, ValueError), (-8, ValueError), (n, ValueError), (1.9, TypeError), (True, TypeError),
        (np.bool_(True), TypeError), (np.array([1.0]), TypeError), (np.array([1, 2]), ValueError),
        ("1", TypeError),
    ]:  # fmt: skip
        with pytest.raises(exc, match="action"):
            view.step(bad)
    assert view._line.time == 0.0  # nothing happened
    # What SB3 passes: numpy integers and 0-d or one-element integer arrays.
    for good in (np.int64(view.actions.wait), np.array(view.actions.wait), np.array([1])):
        _, _, _, trunc, info = view.step(good)
        assert not trunc and info["sim_time"] > 0


def test_global_and_pettingzoo_steps_refuse_bad_actions() -> None:
    env = GlobalView(load_line_config("exp2-restricted"), EnvConfig(episode_minutes=1), seed=0)
    env.reset()
    for bad, exc in [(2.5, TypeError), (-1, ValueError), (False, TypeError)]:
        with pytest.raises(exc, match="action"):
            env.step(bad)
    assert env.line.time == 0.0
    pz = pytest.importorskip("gantry_sb3.wrappers.pettingzoo_env")
    aec = pz.GantryAECEnv(load_line_config("exp2-restricted"), EnvConfig(episode_minutes=1), seed=0)
    aec.reset()
    for bad, exc in [(-1, ValueError), (1.5, TypeError)]:
        with pytest.raises(exc, match="action"):
            aec.step(bad)
    assert aec.line.time == 0.0


def test_second_reset_and_a_dead_thread_do_not_hang_the_other_view() -> None:
    """View 0 resets twice; view 1's naive loop steps on after its cut episode and dies.

    Before: view 0 waited forever at the reset barrier for a view whose thread had ended.
    """
    shared = SharedLine(load_line_config("exp2-restricted"), EnvConfig(episode_minutes=1), 0)
    views = [AgentView(shared, i) for i in range(2)]
    errors: dict[int, BaseException] = {}

    def agent(i: int) -> None:
        view = views[i]
        try:
            view.reset()
            if i == 0:
                view.reset()  # ends the episode for both views
            for _ in range(20):
                view.step(view.actions.wait)
        except BaseException as exc:
            errors[i] = exc

    threads = [threading.Thread(target=agent, args=(i,), daemon=True) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert not any(t.is_alive() for t in threads), "a view waits forever"
    assert isinstance(errors[1], RuntimeError) and "reset" in str(errors[1])
    assert isinstance(errors[0], RuntimeError) and "wait forever" in str(errors[0])
    assert "loader 1's view" in str(errors[0]) and "without close()" in str(errors[0])


def test_other_view_raises_when_the_resetting_thread_ends() -> None:
    """View 0 resets twice and its thread ends without close(); view 1 plays on, resetting
    after every episode end. Before: view 1 blocked forever waiting for view 0."""
    shared = SharedLine(load_line_config("exp2-restricted"), EnvConfig(episode_minutes=1), 0)
    views = [AgentView(shared, i) for i in range(2)]
    errors: list[BaseException] = []

    def agent_0() -> None:
        views[0].reset()
        views[0].reset()

    def agent_1() -> None:
        try:
            views[1].reset()
            for _ in range(100):
                if views[1].step(views[1].actions.wait)[3]:
                    views[1].reset()
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=f, daemon=True) for f in (agent_0, agent_1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert not any(t.is_alive() for t in threads), "view 1 waits forever"
    assert len(errors) == 1 and isinstance(errors[0], RuntimeError)
    assert "loader 0's view" in str(errors[0]) and "ended without close()" in str(errors[0])


# ---------------------------------------------------------------------------- item 11
def test_directory_as_config_or_agent(tmp_path: Path, run_root: Path) -> None:
    one_line_error(invoke("simulate", "-c", str(tmp_path)), str(tmp_path), "is a directory")
    one_line_error(
        invoke("evaluate", "--agent", str(run_root), "--agent", str(run_root)),
        "is a directory", "evaluate RUN",
    )  # fmt: skip


def test_evaluate_without_arguments() -> None:
    err = one_line_error(invoke("evaluate"), "run directory or --agent")
    assert "not both" not in err


def test_one_per_agent_zip_for_two_loaders(run_root: Path) -> None:
    line = Line(load_line_config("exp2-restricted"), 0)
    from gantry_sb3.wrappers import global_observation

    err = one_line_error(
        invoke("evaluate", "--agent", str(run_root / "agent_0/best.zip"), "-p", "exp2-restricted"),
        "single-agent", "loader 1's per-agent model", "one zip per loader",
    )  # fmt: skip
    need = f"needs {global_observation(line).size + 2} observations and {line.actions.n} actions"
    assert need in err


def test_empty_config_is_an_error(tmp_path: Path) -> None:
    for text in ("", "# nothing here\n"):
        cfg = write(tmp_path / "empty.yaml", text)
        for cmd in ("simulate", "bound"):
            one_line_error(invoke(cmd, "-c", str(cfg)), str(cfg), "empty")
    with pytest.raises(ConfigError, match="empty"):
        load_run_config(config=cfg)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("line: {}\nagent:\n  learning_rate: -1\n", "agent.learning_rate"),
        ("line: {}\ntraining:\n  mode: sideways\n", "training.mode"),
        ("line: {}\nenv:\n  episode_minutes: 0\n", "env.episode_minutes"),
        ("line: {}\nenvv: {}\n", "unknown top-level key"),
    ],
)
def test_simulate_and_bound_validate_the_whole_file(tmp_path: Path, text: str, field: str) -> None:
    cfg = write(tmp_path / "c.yaml", text)
    for cmd in ("simulate", "bound"):
        one_line_error(invoke(cmd, "-c", str(cfg), "--hours", "0.1"), str(cfg), field)


# ---------------------------------------------------------------------------- the horizon
HORIZON_ENV = EnvConfig(episode_minutes=0.1)  # 6 s: wait 0 -> 3, load 3 -> 6 = the horizon


class Waiter:
    def reset(self, line: Line) -> None:
        pass

    def decide(self, line: Line, loader: int) -> int:
        return line.actions.wait


def test_line_serves_no_request_at_the_horizon() -> None:
    line = Line(SCRIPT_LINE, 0)
    stats = line.run(Waiter(), until=6.0)  # waits end at 3 and 6
    assert stats.sim_time == 6.0 and stats.actions[0]["wait"] == 2  # before: 3 (one at t=6)
    done = line.pending_completion(0)
    assert done is not None and done.kind.name == "WAIT" and done.action_seconds == 3.0
    # The episode can go on: the request at 6 is served first, with the same report.
    assert line.next_request() == 0 and line.time == 6.0 and line.completion[0] == done
    assert line.pending_completion(0) is None


def test_agent_view_ends_on_a_request_at_the_horizon_and_keeps_its_reward() -> None:
    view = AgentView(SharedLine(SCRIPT_LINE, HORIZON_ENV, seed=0), 0)
    view.reset()
    _, r, _, trunc, info = view.step(view.actions.wait)
    assert (r, trunc, info["sim_time"], info["duration"]) == (0.0, False, 3.0, 3.0)
    _, r, _, trunc, info = view.step(view.actions.load)  # completes exactly at 6 s
    assert (r, trunc, info["sim_time"], info["duration"]) == (1.0, True, 6.0, 3.0)
    assert (info["reward_type"], info["valid"]) == ("LOAD", True)
    assert info["episode_stats"].sim_time == 6.0
    with pytest.raises(RuntimeError, match="reset"):
        view.step(view.actions.wait)  # no zero-length step after the horizon


def test_global_view_ends_on_a_request_at_the_horizon() -> None:
    env = GlobalView(SCRIPT_LINE, HORIZON_ENV, seed=0)
    env.reset()
    acts = env.line.actions
    _, r, _, trunc, info = env.step(acts.wait)
    assert (r, trunc, info["duration"]) == (0.0, False, 3.0)
    _, r, _, trunc, info = env.step(acts.load)
    assert (r, trunc, info["sim_time"], info["duration"]) == (1.0, True, 6.0, 3.0)
    assert info["reward_type"] == "LOAD" and info["loader"] == -1


def test_pettingzoo_ends_on_a_request_at_the_horizon() -> None:
    pz = pytest.importorskip("gantry_sb3.wrappers.pettingzoo_env")
    env = pz.GantryAECEnv(SCRIPT_LINE, HORIZON_ENV, seed=0)
    env.reset()
    actions = env.decisions[0].actions
    env.step(actions.to_local(env.line.actions.wait))
    assert env.line.time == 3.0 and not env.truncations["loader_0"]
    env.step(actions.to_local(env.line.actions.load))
    assert env.truncations["loader_0"] and env.line.time == 6.0
    assert env._cumulative_rewards["loader_0"] == 1.0
    assert env.infos["loader_0"]["reward_type"] == "LOAD"
    assert env.infos["loader_0"]["duration"] == 3.0


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["simulate", "--episodes", "0"], "--episodes"),
        (["simulate", "--hours", "nan"], "--hours"),
        (["simulate", "--bogus"], "--bogus"),
        (["train", "--mode", "sideways"], "--mode"),
    ],
)
def test_bad_options_are_one_line_from_the_console_entry(args: list[str], names: str) -> None:
    # Click's own refusals (ranges, unknown options, choices) used to print a usage line and a
    # framed box; through the console entry they are one line like every other refusal.
    done = subprocess.run(
        [sys.executable, "-m", "gantry_sb3", *args], capture_output=True, text=True, timeout=120
    )
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert lines[0].startswith("error: gantry-sb3 ") and names in lines[0]


def test_simulate_reports_percent_of_the_bound_and_none_where_it_is_zero() -> None:
    runner = CliRunner()
    long = runner.invoke(app, ["simulate", "--episodes", "1", "--hours", "0.5", "--json"])
    short = runner.invoke(app, ["simulate", "--episodes", "1", "--hours", "0.01", "--json"])
    out, zero = json.loads(long.stdout), json.loads(short.stdout)
    assert 0 < out["percent_of_bound"] <= 100
    assert out["percent_of_bound"] == pytest.approx(
        100 * out["throughput_per_hour"]["mean"] / out["bound_per_hour"]
    )
    assert zero["bound_per_hour"] == 0 and zero["percent_of_bound"] is None
