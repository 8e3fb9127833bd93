"""`gantry-sb3 export --onnx`: ONNX models that decide as the torch models do, and its refusals."""

from __future__ import annotations

import copy
import json
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning import export as export_module
from gantry_sb3.learning.dqn import MaskedDQN
from gantry_sb3.learning.evaluation import load_agent
from gantry_sb3.learning.players import ModelCoPlayer
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.learning.trainer import Trainer
from gantry_sb3.sim import make_line
from gantry_sb3.wrappers import LoaderDecision

runner = CliRunner()

TINY = {
    "env": {"episode_minutes": 2.0},
    "agent": {"learning_starts": 100, "buffer_size": 5_000},
    "training": {"episodes": 3, "best_window": 2},
}
STATES = "300"  # per agent: enough to cover many decisions, quick to check


def needs_onnx() -> Any:
    pytest.importorskip("onnx", reason="the [onnx] extra (onnx) is not installed")
    return pytest.importorskip("onnxruntime", reason="the [onnx] extra is not installed")


def train_tiny(root: Path, **over: Any) -> Path:
    cfg = {k: dict(v) for k, v in TINY.items()}
    for section, values in over.items():
        cfg[section].update(values)
    run = RunDirectory(root)
    run.create()
    Trainer(load_run_config("exp2-restricted", overrides=cfg), run).run()
    return run.root


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("runs")
    return {
        "dqn": train_tiny(base / "dqn"),
        "maskable-ppo": train_tiny(base / "ppo", agent={"algo": "maskable-ppo"}),
        "sb3-dqn": train_tiny(base / "sb3dqn", agent={"algo": "sb3-dqn"}),
        "sarl": train_tiny(base / "sarl", training={"sarl": True}),
        "anticipating": train_tiny(base / "anticipating", env={"observation": "anticipating"}),
        "rule-hints": train_tiny(base / "hints", env={"rule_hint": ["fifo", "heuristic"]}),
    }


def invoke(*args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, list(args))
    return res.exit_code, res.stdout, res.stderr


def one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for needle in needles:
        assert needle in lines[0], lines[0]


def session(ort: Any, path: Path) -> Any:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("algo", ["dqn", "maskable-ppo", "sb3-dqn", "anticipating", "rule-hints"])
def test_onnx_models_decide_as_the_torch_models(
    runs: dict[str, Path], tmp_path: Path, algo: str
) -> None:
    ort = needs_onnx()
    out = tmp_path / "onnx"
    code, stdout, err = invoke("export", str(runs[algo]), "--onnx", str(out), "--states", STATES)
    assert code == 0, err
    assert "same action on 100.0%" in stdout
    manifest = json.loads((out / "export.json").read_text())
    assert manifest["format"] == "gantry-sb3 onnx export"
    assert manifest["algo"] == ("dqn" if algo in ("anticipating", "rule-hints") else algo)
    assert manifest["observation_kind"] == ("anticipating" if algo == "anticipating" else "local")
    assert sorted(p.name for p in out.iterdir()) == ["agent_0.onnx", "agent_1.onnx", "export.json"]
    scores = "logits" if algo == "maskable-ppo" else "q_values"
    assert [o["name"] for o in manifest["outputs"]] == [
        scores, f"masked_{scores}", "action", "global_action",
    ]  # fmt: skip

    # Independently of export's own check: play a fresh episode with the torch models and ask
    # the ONNX models at every request.
    cfg = load_run_config(None, runs[algo] / "config.yaml")
    line = make_line(cfg.line, 123)
    line.reset(123)
    models = [load_agent(runs[algo] / f"agent_{i}" / "best.zip") for i in (0, 1)]
    players = [ModelCoPlayer(m, i, cfg.env) for i, m in enumerate(models)]
    sessions = [session(ort, out / f"agent_{i}.onnx") for i in (0, 1)]
    for i, entry in enumerate(manifest["agents"]):
        decision = LoaderDecision(line, i, cfg.env)
        assert entry["observation_features"] == decision.observation.describe()
        assert [a["name"] for a in entry["actions"]] == decision.actions.names
        assert [a["global_id"] for a in entry["actions"]] == decision.actions.to_global
        assert entry["verification"]["agreement"] == 1.0
        assert entry["verification"]["simulated_states"] == int(STATES)
        if algo == "anticipating":
            assert "Conveyor_In.queue" in entry["observation_features"] or i == 1
            assert any(f.endswith(".remaining") for f in entry["observation_features"])
        if algo == "rule-hints":  # the advice blocks end the observation
            assert entry["observation_features"][-1] == "heuristic advises wait"
    compared = 0
    for _ in range(400):
        loader = line.next_request(3600.0)
        if loader < 0:
            break
        torch_action = players[loader].decide(line, loader)
        decision = players[loader].decision
        assert decision is not None
        obs = decision.observe()  # the state the player saw (the line has not moved)
        mask = decision.action_mask()
        q, masked, action, global_action = sessions[loader].run(
            None, {"observation": obs[None], "action_mask": mask[None]}
        )
        if algo == "sb3-dqn":  # its predict takes no masks: compare with the masked argmax
            with th.no_grad():
                ref = models[loader].q_net(th.as_tensor(obs[None])).numpy()
            assert np.allclose(q, ref, atol=1e-5)
            torch_action = decision.actions.to_global[int(np.where(mask, ref[0], -np.inf).argmax())]
        assert int(global_action[0]) == torch_action
        assert decision.actions.to_global[int(action[0])] == torch_action
        assert np.all(np.isneginf(masked[0]) == ~mask)
        line.apply(loader, torch_action)
        compared += 1
    assert compared == 400


def test_single_agent_run_exports_one_model(runs: dict[str, Path], tmp_path: Path) -> None:
    needs_onnx()
    out = tmp_path / "onnx"
    code, stdout, err = invoke(
        "export", str(runs["sarl"]), "--onnx", str(out), "--states", STATES, "--json"
    )
    assert code == 0, err
    manifest = json.loads(stdout)
    assert manifest["single_agent"] and len(manifest["agents"]) == 1
    assert manifest["observation_kind"] == "global"  # the config's 'local' is not what it sees
    agent = manifest["agents"][0]
    assert agent["observation_features"][-2:] == ["request=L1", "request=L2"]
    assert [a["global_id"] for a in agent["actions"]] == list(range(11))
    assert sorted(p.name for p in out.iterdir()) == ["agent_0.onnx", "export.json"]


def test_float_mask_and_batches(runs: dict[str, Path], tmp_path: Path) -> None:
    ort = needs_onnx()
    out = tmp_path / "onnx"
    code, _, err = invoke(
        "export", str(runs["dqn"]), "--onnx", str(out), "--states", "50", "--mask-dtype", "float"
    )
    assert code == 0, err
    manifest = json.loads((out / "export.json").read_text())
    assert manifest["inputs"][1]["dtype"] == "float32"
    model = MaskedDQN.load(runs["dqn"] / "agent_0" / "best.zip", device="cpu")
    n_obs, n_act = model.observation_space.shape[0], int(model.action_space.n)
    rng = np.random.default_rng(5)
    obs = (rng.random((64, n_obs)) < 0.3).astype(np.float32)
    masks = rng.random((64, n_act)) < 0.5
    masks[:, -1] = True  # wait is always allowed
    masks[0] = False  # nothing allowed: unrestricted, as MaskedDQN treats it
    _, _, action, _ = session(ort, out / "agent_0.onnx").run(
        None, {"observation": obs, "action_mask": masks.astype(np.float32)}
    )
    expected, _ = model.predict(obs, deterministic=True, action_masks=masks)
    assert action.shape == (64,)
    assert np.array_equal(action, expected)


def test_a_mismatch_is_refused_and_nothing_is_written(
    runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    needs_onnx()
    original = export_module.onnx_bytes

    def perturbed(net: Any, *args: Any) -> bytes:
        # The ONNX graph of a slightly different network: what a broken exporter would give
        net = copy.deepcopy(net)
        with th.no_grad():
            last = [m for m in net.modules() if isinstance(m, th.nn.Linear)][-1]
            last.bias[0] += 0.01
        return original(net, *args)

    monkeypatch.setattr(export_module, "onnx_bytes", perturbed)
    out = tmp_path / "deeper" / "onnx"
    code, _, err = invoke("export", str(runs["dqn"]), "--onnx", str(out), "--states", "50")
    one_line_error(code, err, "agent 0", "differ", "nothing written")
    assert not (tmp_path / "deeper").exists()  # not even the parent it would have made


def test_an_export_failure_is_one_line(
    runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    needs_onnx()
    monkeypatch.setattr(export_module, "onnx_bytes", lambda *args: b"not an onnx model")
    out = tmp_path / "onnx"
    code, _, err = invoke("export", str(runs["dqn"]), "--onnx", str(out), "--states", "20")
    one_line_error(code, err, "agent 0", "no valid ONNX model", "nothing written")
    assert not out.exists()


def test_errors(runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    needs_onnx()
    run = str(runs["dqn"])
    out = tmp_path / "out"
    one_line_error(
        *invoke("export", str(tmp_path / "nothing"), "--onnx", str(out))[::2],
        "not a run directory",
    )
    no_zips = tmp_path / "no_zips"
    no_zips.mkdir()
    shutil.copy(runs["dqn"] / "config.yaml", no_zips / "config.yaml")
    one_line_error(
        *invoke("export", str(no_zips), "--onnx", str(out))[::2],
        "has no best model",
        "agent_0/best.zip",
    )
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    one_line_error(*invoke("export", run, "--onnx", str(a_file))[::2], "is a file")
    assert a_file.read_text() == "x"
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    one_line_error(*invoke("export", run, "--onnx", str(foreign))[::2], "holds no export")
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]
    one_line_error(*invoke("export", run, "--onnx", str(out), "--seed", "-1")[::2], "--seed")
    assert not out.exists()

    # An earlier export is kept unless --overwrite, which replaces it whole
    assert invoke("export", run, "--onnx", str(out), "--states", "20")[0] == 0
    before = (out / "agent_0.onnx").read_bytes()
    one_line_error(*invoke("export", run, "--onnx", str(out))[::2], "--overwrite")
    (out / "stale.onnx").write_text("left over")
    code, _, err = invoke(
        "export", run, "--onnx", str(out), "--states", "20", "--model", "final", "--overwrite"
    )
    assert code == 0, err
    assert not (out / "stale.onnx").exists()
    assert json.loads((out / "export.json").read_text())["model"] == "final"
    import onnx

    assert "best.zip" in onnx.load_from_string(before).doc_string
    assert "final.zip" in onnx.load(str(out / "agent_0.onnx")).doc_string
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []

    # Without the extra: one line saying how to install it
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    one_line_error(
        *invoke("export", run, "--onnx", str(tmp_path / "o2"))[::2], "onnx extra", ".[onnx]"
    )
    assert not (tmp_path / "o2").exists()


def test_an_all_false_mask_means_unrestricted_as_in_masked_dqn(runs: dict[str, Path]) -> None:
    ort = needs_onnx()
    model = MaskedDQN.load(runs["dqn"] / "agent_1" / "best.zip", device="cpu")
    net = export_module.MaskedScores(export_module._QValues(model.q_net), list(range(8)))
    blob = export_module.onnx_bytes(net, model.observation_space.shape[0], 8, "q_values")
    sess = ort.InferenceSession(blob, providers=["CPUExecutionProvider"])
    obs = np.zeros((1, model.observation_space.shape[0]), dtype=np.float32)
    nothing = np.zeros((1, 8), dtype=bool)
    q, masked, action, _ = sess.run(None, {"observation": obs, "action_mask": nothing})
    assert np.array_equal(q, masked)
    expected, _ = model.predict(obs, deterministic=True, action_masks=nothing)
    assert int(action[0]) == int(expected[0]) == int(q.argmax())
