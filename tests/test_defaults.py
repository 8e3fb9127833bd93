"""The agent's defaults: the guided learner issue 12 measured, unless a config asks for the study's."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from gantry_sb3.config.files import ConfigError, load_preset, preset_names
from gantry_sb3.config.run import (
    GUIDED_AGENT,
    GUIDED_RULE_HINT,
    AgentConfig,
    load_run_config,
    run_config_from_file,
)
from gantry_sb3.config.train_options import TrainOptions, plan_training

LINE = {
    "steps": 3,
    "machines_per_step": 2,
    "loaders": [{"area": ["Conveyor_In", "Station_D"]}, {"area": ["Station_C", "Conveyor_Out"]}],
}


def config_file(tmp_path: Path, **sections: object) -> Path:
    path = tmp_path / "line.yaml"
    path.write_text(yaml.safe_dump({"line": LINE, **sections}))
    return path


def study_values() -> dict[str, object]:
    """The agent fields' own defaults: the study's DQN."""
    fields = AgentConfig.model_fields.items()
    return {k: f.get_default(call_default_factory=True) for k, f in fields if k != "defaults"}


def test_a_line_without_agent_settings_trains_the_guided_learner(tmp_path: Path) -> None:
    cfg = load_run_config(config=config_file(tmp_path))
    assert cfg.agent.defaults == "guided" and cfg.agent.guided
    assert {k: getattr(cfg.agent, k) for k in GUIDED_AGENT} == GUIDED_AGENT
    assert cfg.env.rule_hint == GUIDED_RULE_HINT
    # Every other field keeps the study's value
    study = study_values()
    assert all(getattr(cfg.agent, k) == v for k, v in study.items() if k not in GUIDED_AGENT)
    # A run's config.yaml holds the resolved values: read back, it is the same config
    saved = tmp_path / "config.yaml"
    saved.write_text(cfg.to_yaml())
    assert run_config_from_file(saved) == cfg


def test_explicit_fields_win_over_the_guided_defaults(tmp_path: Path) -> None:
    path = config_file(
        tmp_path,
        agent={"guide_rule": "heuristic", "rule_share": 0.2, "rule_guard": False},
        env={"rule_hint": ["heuristic"]},
    )
    cfg = load_run_config(config=path)
    assert (cfg.agent.guide_rule, cfg.agent.rule_share, cfg.agent.rule_guard) == (
        "heuristic",
        0.2,
        False,
    )
    assert cfg.agent.pretrain_steps == GUIDED_AGENT["pretrain_steps"]
    assert cfg.env.rule_hint == ("heuristic",)


def test_the_guided_defaults_cannot_be_edited_in_place() -> None:
    # A caller's edit would change every later config's defaults
    with pytest.raises(TypeError):
        GUIDED_AGENT["rule_share"] = 0.0  # type: ignore[index]
    assert AgentConfig().rule_share == 0.5


def test_no_guide_rule_or_the_study_defaults_give_the_studys_dqn(tmp_path: Path) -> None:
    study = study_values()
    for agent in ({"guide_rule": "none"}, {"defaults": "study"}):
        cfg = load_run_config(config=config_file(tmp_path, agent=agent))
        assert not cfg.agent.guided
        assert {k: getattr(cfg.agent, k) for k in study} == study
        assert cfg.env.rule_hint == ()


def test_another_algo_takes_the_study_defaults_and_guided_needs_dqn(tmp_path: Path) -> None:
    cfg = load_run_config(config=config_file(tmp_path, agent={"algo": "maskable-ppo"}))
    assert cfg.agent.defaults == "study" and cfg.agent.rule_share == 0.0
    assert cfg.env.rule_hint == ()
    bad = config_file(tmp_path, agent={"algo": "maskable-ppo", "defaults": "guided"})
    with pytest.raises(ConfigError, match=r"agent.*defaults guided .* needs algo dqn") as err:
        load_run_config(config=bad)
    assert "\n" not in str(err.value)


def test_a_guided_config_that_drops_the_hint_is_refused_in_one_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"env\.rule_hint must name fifo, heuristic") as err:
        load_run_config(config=config_file(tmp_path, env={"rule_hint": []}))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_keeps_the_settings_its_figures_are_of(name: str) -> None:
    # The presets reproduce documented runs: the study's DQN, or the fields they name on it
    assert load_preset(name)["agent"]["defaults"] == "study"
    cfg = load_run_config(name)
    assert cfg.agent.rule_guard is False
    assert not cfg.agent.guided


def test_train_says_which_learner_it_trains(tmp_path: Path) -> None:
    plan = plan_training(TrainOptions(config=config_file(tmp_path)))
    assert any("guided DQN" in note and "rule guard on" in note for note in plan.notes)
    study = plan_training(TrainOptions(config=config_file(tmp_path, agent={"defaults": "study"})))
    assert not any("guided" in note for note in study.notes)


def test_models_of_another_env_section_are_refused_with_the_reason(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from gymnasium import spaces

    from gantry_sb3.learning.evaluation import check_spaces
    from gantry_sb3.wrappers import AgentView, SharedLine

    guided = load_run_config(config=config_file(tmp_path))
    study = load_run_config(config=config_file(tmp_path, agent={"defaults": "study"}))
    shared = SharedLine(guided.line, guided.env, seed=0)
    views = [AgentView(shared, i) for i in range(2)]
    # Models with the guided default's spaces (the rule hint in the observation)
    models = [
        SimpleNamespace(observation_space=v.observation_space, action_space=v.action_space)
        for v in views
    ]
    assert all(isinstance(m.action_space, spaces.Discrete) for m in models)
    check_spaces(models, guided.line, guided.env, sarl=False)
    with pytest.raises(ConfigError, match=r"agent 0: .*env\.rule_hint.*config\.yaml") as err:
        check_spaces(models, study.line, study.env, sarl=False)
    assert "\n" not in str(err.value)


def test_a_bad_agent_field_given_to_run_config_is_reported_at_its_place() -> None:
    from pydantic import ValidationError

    from gantry_sb3.config.run import RunConfig

    data = load_run_config("exp2-restricted").model_dump()
    data["agent"]["learning_rate"] = -1.0
    with pytest.raises(ValidationError) as err:
        RunConfig(**data)
    assert [e["loc"] for e in err.value.errors()] == [("agent", "learning_rate")]
