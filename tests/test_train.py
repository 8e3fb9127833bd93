"""End-to-end training on tiny budgets: both modes, determinism, faults, Ctrl-C, resume."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml

from gantry_sb3.config.run import RunConfig, load_run_config
from gantry_sb3.config.train_options import TrainOptions
from gantry_sb3.learning.models import load_model
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.learning.trainer import Trainer, TrainingError

TINY = {
    "env": {"episode_minutes": 2.0},
    "agent": {"learning_starts": 100, "buffer_size": 5_000, "epsilon_decay": 0.9},
    "training": {"episodes": 4, "checkpoint_every": 2, "best_window": 2},
}


def tiny(mode: str = "threaded", **training: object) -> RunConfig:
    over = {k: dict(v) for k, v in TINY.items()}
    over["training"].update({"mode": mode, **training})
    return load_run_config("exp2-restricted", overrides=over)


def train(cfg: RunConfig, root: Path) -> RunDirectory:
    run = RunDirectory(root)
    run.create()
    Trainer(cfg, run).run()
    return run


def metric_rows(run: RunDirectory) -> list[dict[str, str]]:
    with run.metrics_path.open() as f:
        return [{k: v for k, v in r.items() if k != "wall_seconds"} for r in csv.DictReader(f)]


@pytest.mark.parametrize("mode", ["threaded", "alternating"])
def test_replay_holds_every_step_and_turns_go_on_from_the_last_state(
    tmp_path: Path, mode: str
) -> None:
    """Each agent's buffer holds every step it took, the episode-ending ones included, and in
    one unbroken chain: a transition starts where the previous one ended, also across the
    alternating mode's turns (one episode each here)."""
    from stable_baselines3.common.save_util import load_from_pkl

    run = train(tiny(mode, alternate_episodes=1, save_replay=True), tmp_path / "run")
    for i in (0, 1):
        buffer = load_from_pkl(run.replay_path(i))
        n = buffer.pos
        dones = buffer.dones[:n, 0].astype(bool)
        # 4 episodes: threaded, every agent plays all; alternating, each plays its 2 turns
        assert int(dones.sum()) == (4 if mode == "threaded" else 2)
        assert dones[-1]
        obs, following = buffer.observations[:n, 0], buffer.next_observations[:n, 0]
        within = ~dones[:-1]
        assert np.array_equal(obs[1:][within], following[:-1][within])


def test_alternating_co_players_play_the_guide_rule_until_their_warm_up(tmp_path: Path) -> None:
    """Each agent's line has the other loaders played by their models, through the guide
    rule until the model's warm-up is over."""
    from gantry_sb3.learning.players import ModelCoPlayer, RuleUntilLearning
    from gantry_sb3.sim import FifoController

    cfg = tiny("alternating", alternate_episodes=1)
    agent = {**cfg.agent.model_dump(), "guide_rule": "fifo"}
    cfg = RunConfig.model_validate({**cfg.model_dump(), "agent": agent})  # validated, unlike a copy
    run = RunDirectory(tmp_path / "run")
    run.create()
    trainer = Trainer(cfg, run)
    trainer.run()
    for i, line in enumerate(trainer._shared):
        (j,) = {0, 1} - {i}
        player = line.episode.players[j]
        assert isinstance(player, RuleUntilLearning) and isinstance(player.player, ModelCoPlayer)
        assert isinstance(player.rule.controller, FifoController)  # type: ignore[attr-defined]
        assert player.learning() == (player.player.model.num_timesteps > 100)


def test_alternating_validations_wait_for_every_models_first_turn(tmp_path: Path) -> None:
    """Before loader 2's first turn its model is untrained: validating it would read 0/h."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = tiny(
        "alternating", episodes=6, alternate_episodes=2, best_by="validation", validate_every=1,
        validation_episodes=1, validation_minutes=2.0,
    )  # fmt: skip
    run = train(cfg, tmp_path / "run")
    events = EventAccumulator(str(run.tensorboard / "line"))
    events.Reload()
    validated = [s.step for s in events.Scalars("line/validated_throughput_per_hour")]
    # Episodes 1-2 are agent 1's turn, 3-4 agent 2's (its warm-up of 100 steps ends in it)
    assert validated and validated[-1] == 6
    assert min(validated) >= 3
    assert run.model_path(1, "best").is_file()


@pytest.mark.parametrize("mode", ["threaded", "alternating"])
def test_run_directory_is_complete(tmp_path: Path, mode: str) -> None:
    run = train(tiny(mode), tmp_path / "run")
    assert yaml.safe_load(run.config_path.read_text())["training"]["mode"] == mode
    rows = metric_rows(run)
    assert [int(r["episode"]) for r in rows] == [1, 2, 3, 4]
    assert all(float(r["throughput_per_hour"]) >= 0 for r in rows)
    assert all(int(r["actions_0"]) > 0 and int(r["actions_1"]) > 0 for r in rows)
    for i in (0, 1):
        for which in ("best", "final", "checkpoint"):
            model = load_model("dqn", run.model_path(i, which))
            assert model.observation_space.shape is not None
    assert (run.tensorboard / "line").is_dir()
    assert any(p.name.startswith("agent_0") for p in run.tensorboard.iterdir())
    assert run.read_state()["episode"] == 4


@pytest.mark.parametrize("mode", ["threaded", "alternating"])
def test_same_seed_same_metrics(tmp_path: Path, mode: str) -> None:
    a = metric_rows(train(tiny(mode), tmp_path / "a"))
    b = metric_rows(train(tiny(mode), tmp_path / "b"))
    assert a == b
    c = metric_rows(train(tiny(mode, seed=1), tmp_path / "c"))
    assert c != a


def test_fault_in_one_thread_ends_the_run(tmp_path: Path) -> None:
    def fault(agent: int, step: int) -> None:
        if agent == 1 and step == 150:
            raise ValueError("injected fault")

    run = RunDirectory(tmp_path / "run")
    run.create()
    started = time.perf_counter()
    with pytest.raises(
        TrainingError, match="agent 1 failed: ValueError\\('injected fault'\\)"
    ) as err:
        Trainer(tiny(episodes=50), run, fault=fault).run()
    assert "Traceback" in str(err.value)
    assert time.perf_counter() - started < 60
    assert not [t for t in threading.enumerate() if t.name.startswith("agent_")]


def test_existing_run_is_not_overwritten(tmp_path: Path) -> None:
    from gantry_sb3.config.files import ConfigError

    run = train(tiny(), tmp_path / "run")
    with pytest.raises(ConfigError, match="exists"):
        run.create()


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "gantry_sb3", *args]


def test_sigint_saves_and_resume_continues(tmp_path: Path) -> None:
    cfg_file = tmp_path / "tiny.yaml"
    over = {k: dict(v) for k, v in TINY.items()}
    # A budget it cannot finish: the interrupt must land mid-run even on a slow machine.
    over["training"].update({"episodes": 100_000, "checkpoint_every": 1})
    base = yaml.safe_load(Path("gantry_sb3/presets/exp2-restricted.yaml").read_text())
    base.update(over)
    cfg_file.write_text(yaml.safe_dump(base))
    root = tmp_path / "run"
    proc = subprocess.Popen(
        _cli(
            "train", "-c", str(cfg_file), "--run-dir", str(root), "--no-progress", "--save-replay"
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # A test run started in the background (`cmd &`) inherits SIGINT ignored, and Python
        # then installs no KeyboardInterrupt handler: give the child Ctrl-C back.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    run = RunDirectory(root)
    deadline = time.time() + 120
    while time.time() < deadline:
        if run.metrics_path.is_file() and len(run.metrics_path.read_text().splitlines()) >= 4:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    assert proc.returncode == 130, f"stdout: {out}\nstderr: {err}"
    state = run.read_state()
    stopped_at = state["episode"]
    assert state["interrupted"] and 3 <= stopped_at < 100_000
    for i in (0, 1):
        load_model("dqn", run.model_path(i, "checkpoint"))
        assert run.replay_path(i).is_file()
    assert not list(root.rglob(".*.tmp*"))
    # Resume for two more episodes.
    res = subprocess.run(
        _cli("train", "--resume", str(root), "--episodes", str(stopped_at + 2), "--no-progress"),
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ},
    )
    assert res.returncode == 0, res.stderr
    episodes = [int(r["episode"]) for r in metric_rows(run)]
    assert episodes == list(range(1, stopped_at + 3))
    assert run.read_state()["episode"] == stopped_at + 2
    assert run.model_path(0, "final").is_file()


@pytest.mark.parametrize(
    ("algo", "sarl"), [("maskable-ppo", False), ("sb3-dqn", False), ("dqn", True)]
)
def test_other_learners_and_single_agent_write_a_run(tmp_path: Path, algo: str, sarl: bool) -> None:
    over = {k: dict(v) for k, v in TINY.items()}
    over["agent"]["algo"] = algo
    over["training"].update({"episodes": 3, "sarl": sarl})
    cfg = load_run_config("exp2-restricted", overrides=over)
    run = train(cfg, tmp_path / "run")
    assert [int(r["episode"]) for r in metric_rows(run)] == [1, 2, 3]
    agents = [0] if sarl else [0, 1]
    assert run.agent_indices() == agents
    for i in agents:
        model = load_model(algo, run.model_path(i, "final"))
        assert (
            type(model).__name__
            == {"maskable-ppo": "MaskablePPO", "sb3-dqn": "DQN", "dqn": "MaskedDQN"}[algo]
        )


@pytest.mark.parametrize(("setting", "discounted"), [(None, False), (True, True)])
def test_single_agent_discounts_per_step_unless_told(
    tmp_path: Path, setting: bool | None, discounted: bool
) -> None:
    # Unset, the single agent discounts by γ per step as in the study; set, by γ^d
    over = {k: dict(v) for k, v in TINY.items()}
    over["agent"]["duration_discount"] = setting
    over["training"].update({"episodes": 2, "sarl": True})
    cfg = load_run_config("exp2-restricted", overrides=over)
    assert cfg.duration_discount is discounted
    model = load_model("dqn", train(cfg, tmp_path / "run").model_path(0, "final"))
    assert model.duration_discount is discounted
    assert model.replay_buffer.gamma == (cfg.agent.gamma if discounted else None)
    # The per-loader learners discount by γ^d unless it is switched off
    per_loader = load_run_config("exp2-restricted")
    assert per_loader.agent.duration_discount is None and per_loader.duration_discount
    off = load_run_config("exp2-restricted", overrides={"agent": {"duration_discount": False}})
    assert not off.duration_discount


# ---- the options of `train`, resolved without training (gantry_sb3.config.train_options) ----
def test_agents_alone_pick_the_default_line_and_budget() -> None:
    from gantry_sb3.config.train_options import AGENT_PRESETS, DEFAULT_EPISODES, plan_training

    plan = plan_training(TrainOptions(agents=2))
    study = load_run_config(AGENT_PRESETS[2]).training.episodes
    assert plan.config.training.episodes == DEFAULT_EPISODES != study
    assert plan.config.line == load_run_config(AGENT_PRESETS[2]).line
    assert plan.run_dir == Path("runs") / f"{AGENT_PRESETS[2]}-threaded-s0"
    assert plan.notes == (
        f"default budget: {DEFAULT_EPISODES} episodes (the study: {study}; "
        f"--episodes {study} for the full run)",
    )
    # Given episodes, or another line, keep their budget and say nothing.
    assert plan_training(TrainOptions(agents=2, episodes=7)).config.training.episodes == 7
    other = plan_training(TrainOptions(agents=2, preset="exp1-all-stations"))
    assert other.config.training.episodes == load_run_config("exp1-all-stations").training.episodes
    assert other.notes == ()


def test_budget_scales_episodes_and_epsilon_decay() -> None:
    from gantry_sb3.config.train_options import plan_training

    base = load_run_config("exp2-restricted")
    plan = plan_training(TrainOptions(preset="exp2-restricted", budget=0.1, seed=3, sarl=True))
    n = round(base.training.episodes * 0.1)
    decay = base.agent.epsilon_decay
    assert decay is not None
    assert plan.config.training.episodes == n
    assert plan.config.agent.epsilon_decay == pytest.approx(decay**10)
    assert plan.notes == (
        f"budget 0.1: {n} episodes instead of {base.training.episodes}, "
        f"ε decay {decay:g} -> {decay**10:.5f}",
    )
    assert plan.run_dir == Path("runs") / "exp2-restricted-sarl-s3"
    # A budget above 1 adds episodes but keeps the decay.
    longer = plan_training(TrainOptions(preset="exp2-restricted", budget=2.0)).config
    assert (longer.training.episodes, longer.agent.epsilon_decay) == (
        2 * base.training.episodes,
        decay,
    )


def test_budget_scales_the_rule_schedules() -> None:
    """Below budget 1 the rule's exploration share and the margin loss reach the same point of
    their schedule at the same fraction of the run; unused schedules stay as they are."""
    from gantry_sb3.config.train_options import scale_budget

    base = load_run_config("exp2-restricted")
    guided = base.model_copy(
        update={
            "agent": base.agent.model_copy(
                update={
                    "rule_share": 0.5,
                    "rule_share_decay": 0.99,
                    "margin_loss_weight": 1.0,
                    "margin_loss_final": 0.0,
                    "margin_anneal_episodes": 300,
                }
            )
        }
    )
    scaled, note = scale_budget(guided, 0.25, 1200)
    assert scaled.training.episodes == 300
    assert scaled.agent.rule_share_decay == pytest.approx(0.99**4)
    assert scaled.agent.margin_anneal_episodes == 75
    assert "rule share decay 0.99 -> 0.96060" in note and "margin anneal 300 -> 75" in note
    # Unused schedules (the study's agent) are left alone; a budget above 1 changes no schedule.
    plain, note = scale_budget(base, 0.25, 1200)
    assert (plain.agent.rule_share_decay, plain.agent.margin_anneal_episodes) == (
        base.agent.rule_share_decay,
        base.agent.margin_anneal_episodes,
    )
    assert "rule share" not in note and "margin" not in note
    longer, _ = scale_budget(guided, 2.0, 1200)
    assert longer.agent == guided.agent and longer.training.episodes == 2400


def _refusal(plan: Callable[[], object]) -> str:
    from gantry_sb3.config.files import ConfigError

    with pytest.raises(ConfigError) as err:
        plan()
    return str(err.value)


def test_options_that_do_not_fit_are_refused(tmp_path: Path) -> None:
    from gantry_sb3.config.train_options import check_resume_options, plan_training

    assert _refusal(lambda: plan_training(TrainOptions(agents=5))) == (
        "no default line for 5 loaders; give --preset or --config"
    )
    assert _refusal(lambda: plan_training(TrainOptions(agents=3, preset="exp2-restricted"))) == (
        "--agents 3 but the line has 2 loaders"
    )
    assert _refusal(
        lambda: check_resume_options(TrainOptions(episodes=9, seed=1, overwrite=True))
    ) == (
        "--resume takes the run's own config (only --episodes may change); drop --seed --overwrite"
    )
    check_resume_options(TrainOptions(episodes=9))
    cfg_file = tmp_path / "my-line.yaml"
    cfg_file.write_text(Path("gantry_sb3/presets/exp2-restricted.yaml").read_text())
    plan = plan_training(TrainOptions(config=cfg_file, mode="alternating"))
    assert plan.run_dir == Path("runs") / "my-line-alternating-s0"


def test_resume_keeps_the_runs_config_and_checks_the_budget(tmp_path: Path) -> None:
    from gantry_sb3.config.train_options import resumed_config

    saved = tiny()
    stopped = {"episode": 3, "interrupted": True}
    assert resumed_config(saved, stopped, None, tmp_path) == saved
    assert resumed_config(saved, stopped, 9, tmp_path).training.episodes == 9
    assert resumed_config(saved, {}, None, tmp_path) == saved  # no checkpoint yet
    assert _refusal(lambda: resumed_config(saved, stopped, 2, tmp_path)) == (
        "--episodes 2 is below the checkpoint's episode 3"
    )
    done = {"episode": saved.training.episodes, "interrupted": False}
    assert _refusal(lambda: resumed_config(saved, done, None, tmp_path)) == (
        f"{tmp_path} is complete ({saved.training.episodes} episodes); raise --episodes to go on"
    )
    assert resumed_config(saved, done, 9, tmp_path).training.episodes == 9


@pytest.mark.parametrize("mode", ["threaded", "alternating"])
def test_a_resumed_run_trains_on_fresh_episode_seeds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, mode: str
) -> None:
    """The resumed episodes are not a replay of the run's first ones (SB3's load re-seeds the
    envs with the models' seeds, which the views would pass on to their line)."""
    from gantry_sb3.sim.episode import Episode

    seeds: list[int | None] = []
    start = Episode.start

    def recorded(self: Episode, seed: int | None = None) -> None:
        if sys._getframe(1).f_code.co_name == "_start_episode":  # a training line's episode
            seeds.append(seed)
        start(self, seed)

    monkeypatch.setattr(Episode, "start", recorded)
    first = train(tiny(mode, episodes=2, alternate_episodes=1), tmp_path / "run")
    trained = list(seeds)
    seeds.clear()
    cfg = tiny(mode, episodes=4, alternate_episodes=1)
    Trainer(cfg, first, resume=True).run()
    assert len(trained) >= 2 and len(seeds) >= 2
    assert not set(seeds) & set(trained)
