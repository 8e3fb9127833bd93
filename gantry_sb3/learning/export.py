"""ONNX export of a run's models, for controllers that cannot run Python (PLC, C#, C++).

One ONNX model per agent (``agent_<i>.onnx``; one for a single-agent run) and ``export.json``
beside them. Each model computes what the agent's greedy, masked decision computes in Python:

* inputs ``observation`` float32 [batch, n_features] (the agent's observation vector, features
  named in ``export.json``) and ``action_mask`` [batch, n_actions], bool (True = allowed) or,
  with ``mask_dtype="float"``, float32 (above 0.5 = allowed);
* outputs the scores (``q_values`` of a DQN, ``logits`` of a MaskablePPO policy), the same with
  every restricted action at -inf (``masked_q_values`` / ``masked_logits``), the greedy
  ``action`` int64 [batch] (index into the agent's own action list) and ``global_action`` int64
  [batch] (the line's global action id, as in the HTTP contract: drive to station 0..n-1, load,
  unload, wait).

A row whose mask allows nothing is treated as unrestricted, as :class:`MaskedDQN` does (the
restrictions always allow wait, so a correct mask never has such a row).

The export is checked before it is kept: the ONNX models run in onnxruntime on states collected
from simulated episodes of the run's own line (the models play, with some random masked actions
for variety), with the masks of those states, and on random observations with random masks;
their scores must match the torch network's and their action the model's own
``predict(..., action_masks=..., deterministic=True)``. On any disagreement nothing is written.
The files are built in a temporary directory beside the target and renamed into place, so the
target holds a complete export or is left as it was.

Needs the ``[onnx]`` extra (``onnx``, ``onnxruntime``); uses torch's TorchScript-based exporter
(``dynamo=False``), which needs nothing more and runs offline.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
import shutil
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch as th

from gantry_sb3.config.env import EnvConfig, Restriction
from gantry_sb3.config.files import ConfigError
from gantry_sb3.config.line import LineConfig
from gantry_sb3.config.run import RunConfig, run_config_from_file
from gantry_sb3.learning.evaluation import check_spaces, load_agent, zip_algo
from gantry_sb3.learning.guard import RuleGuard
from gantry_sb3.learning.players import accepts_masks
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.sim.backend import LineBackend
from gantry_sb3.sim.episode import run_episode
from gantry_sb3.sim.factory import make_line
from gantry_sb3.wrappers.decision import GlobalDecision, LoaderDecision

MaskDtype = Literal["bool", "float"]

MANIFEST = "export.json"
FORMAT = "gantry-sb3 onnx export"
OPSET = 17  # widely supported by onnxruntime and the PLC/embedded runtimes
# Scores agree when |onnx - torch| <= TOLERANCE * max(1, |torch|): float32 matrix products
# summed in another order differ by ~1e-7 relative; a real mismatch is far larger.
TOLERANCE = 1e-4
# Simulated episodes at most, and their length, while collecting the verification states.
MAX_EPISODES = 50
COLLECT_MINUTES = 60.0
# Probability of a random allowed action while collecting: greedy play on a deterministic line
# repeats a few states; random moves reach others, as exploration did in training.
EXPLORE = 0.3


# How to read the feature names (gantry_sb3/wrappers/observation.py has the full description).
OBSERVATION_LEGEND = (
    "Features lie in [0, 1]. pos=S: the loader stands at station S (or departed from it); "
    "grip=empty|stepK|finished: its gripper holds nothing, a workpiece whose next work step is "
    "K, or a finished one; blocked: it is blocked by a neighbour; L<j>.pos/do/target/blocked: "
    "neighbour loader j's position, current action (idle, drive, load, unload, wait), drive "
    "target and blocked flag; Conveyor_In.available: a workpiece is queued; <machine>.empty|"
    "processing|finished|failed: the machine's state (these are all 0 or 1); with the "
    "anticipating observation also L<j>.remaining (remaining action time / longest action), "
    "L<j>.brings, Conveyor_In.queue (queue / capacity) and <machine>.remaining (remaining "
    "processing time / longest processing time, 1 while failed); request=L<j> (single agent): "
    "loader j asks for the decision."
)


def require_onnx() -> tuple[Any, Any]:
    """The ``onnx`` and ``onnxruntime`` modules, or a ConfigError saying how to install them."""
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:
        raise ConfigError(
            f"export --onnx needs the onnx extra (missing module {exc.name or exc}): "
            "pip install -e '.[onnx]'"
        ) from exc
    return onnx, onnxruntime


# ---- the exported network -------------------------------------------------------------------


class MaskedScores(th.nn.Module):
    """Scores of an agent's network, masked, and the greedy action: the graph that is exported.

    :param scores: observation [batch, n_features] -> scores [batch, n_actions]
    :param to_global: global action id of each of the agent's actions
    :param mask_dtype: ``bool`` (True = allowed) or ``float`` (above 0.5 = allowed)
    :param guard: the model's rule guard (``agent.rule_guard``), applied as in ``predict``:
        the advised action of the observation's advice block unless the greedy one leads it
        by more than the threshold
    """

    def __init__(
        self,
        scores: th.nn.Module,
        to_global: list[int],
        mask_dtype: MaskDtype = "bool",
        guard: RuleGuard | None = None,
    ) -> None:
        super().__init__()
        self.scores = scores
        self.float_mask = mask_dtype == "float"
        self.register_buffer("to_global", th.tensor(to_global, dtype=th.int64))
        self.guard_offset = guard.offset if guard is not None else None
        threshold = guard.threshold if guard is not None else 0.0
        self.register_buffer("guard_threshold", th.tensor(threshold, dtype=th.float32))

    def forward(
        self, observation: th.Tensor, action_mask: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        scores = self.scores(observation)
        allowed = action_mask > 0.5 if self.float_mask else action_mask.to(th.bool)
        # Nothing allowed: unrestricted, as MaskedDQN's ActionRestrictions treat it
        allowed = allowed | ~allowed.any(dim=1, keepdim=True)
        masked = th.where(allowed, scores, th.full_like(scores, float("-inf")))
        action = masked.argmax(dim=1)  # the first of equal maxima, as numpy's argmax
        if self.guard_offset is not None:
            action = self._guarded(observation, masked, action)
        return scores, masked, action, self.to_global[action]

    def _guarded(self, observation: th.Tensor, masked: th.Tensor, greedy: th.Tensor) -> th.Tensor:
        # RuleGuard.choose in torch ops
        assert self.guard_offset is not None
        advice = observation[:, self.guard_offset : self.guard_offset + masked.shape[1]]
        advised = advice.argmax(dim=1, keepdim=True)
        advised_score = masked.gather(1, advised).squeeze(1)
        has = (advice.gather(1, advised).squeeze(1) > 0.5) & th.isfinite(advised_score)
        lead = masked.gather(1, greedy.unsqueeze(1)).squeeze(1) - advised_score
        follow = has & (lead <= self.guard_threshold)
        return th.where(follow, advised.squeeze(1), greedy)


class _QValues(th.nn.Module):
    def __init__(self, q_net: th.nn.Module) -> None:
        super().__init__()
        self.q_net = q_net

    def forward(self, observation: th.Tensor) -> th.Tensor:
        return self.q_net(observation)


class _PolicyLogits(th.nn.Module):
    """A MaskablePPO policy's action logits, as its ``get_distribution`` computes them."""

    def __init__(self, policy: Any) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, observation: th.Tensor) -> th.Tensor:
        policy = self.policy
        features = policy.extract_features(observation, policy.pi_features_extractor)
        return policy.action_net(policy.mlp_extractor.forward_actor(features))


def score_network(model: Any, algo: str) -> tuple[th.nn.Module, str]:
    """The torch module mapping observations to the model's action scores, and their name."""
    if algo in ("dqn", "sb3-dqn"):
        # MaskedDQN acts with its weight average where it keeps one
        return _QValues(getattr(model, "acting_q_net", model.q_net)), "q_values"
    if algo == "maskable-ppo":
        return _PolicyLogits(model.policy), "logits"
    raise ConfigError(f"cannot export models of algorithm {algo!r}")


def onnx_bytes(net: MaskedScores, n_features: int, n_actions: int, scores_name: str) -> bytes:
    """The network as an ONNX model (dynamic batch size)."""
    outputs = [scores_name, f"masked_{scores_name}", "action", "global_action"]
    mask = th.ones(1, n_actions, dtype=th.float32 if net.float_mask else th.bool)
    axes = {name: {0: "batch"} for name in ("observation", "action_mask", *outputs)}
    buf = io.BytesIO()
    net.eval()
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of the dynamo one, which needs
        # onnxscript; this one needs only onnx and gives the same graph for an MLP.
        warnings.simplefilter("ignore")
        th.onnx.export(
            net,
            (th.zeros(1, n_features), mask),
            buf,
            dynamo=False,
            input_names=["observation", "action_mask"],
            output_names=outputs,
            dynamic_axes=axes,
            opset_version=OPSET,
        )
    return buf.getvalue()


# ---- verification states ------------------------------------------------------------------


class _StateSampler:
    """A controller that plays the models (with random allowed moves) and records each
    agent's (observation, mask) at its requests, distinct states only."""

    def __init__(
        self, models: list[Any], env_config: EnvConfig, sarl: bool, rng: np.random.Generator
    ) -> None:
        self.models = models
        self.env_config = env_config
        self.sarl = sarl
        self.rng = rng
        self._masks = [accepts_masks(m) for m in models]
        self.states: list[dict[bytes, tuple[np.ndarray, np.ndarray]]] = [{} for _ in models]
        self._line: LineBackend | None = None
        self._decisions: list[LoaderDecision] = []
        self._global: GlobalDecision | None = None

    def reset(self, line: LineBackend) -> None:
        if line is not self._line:
            self._line = line
            if self.sarl:
                self._global = GlobalDecision(line, self.env_config)
            else:
                self._decisions = [
                    LoaderDecision(line, i, self.env_config) for i in range(line.n_loaders)
                ]

    def decide(self, line: LineBackend, loader: int) -> int:
        self.reset(line)
        if self._global is not None:
            agent, obs = 0, self._global.observe(loader)
            mask = self._global.action_mask()
            to_global = None
        else:
            decision = self._decisions[loader]
            agent, obs, mask = loader, decision.observe(), decision.action_mask()
            to_global = decision.actions.to_global
        key = obs.tobytes() + mask.tobytes()
        self.states[agent].setdefault(key, (obs, mask))
        if self.rng.random() < EXPLORE:
            action = int(self.rng.choice(np.flatnonzero(mask)))
        else:
            model = self.models[agent]
            if self._masks[agent]:
                act, _ = model.predict(obs, deterministic=True, action_masks=mask)
            else:
                act, _ = model.predict(obs, deterministic=True)
            action = int(np.asarray(act).item())
        return action if to_global is None else to_global[action]


def simulated_states(
    models: list[Any],
    line_config: LineConfig,
    env_config: EnvConfig,
    sarl: bool,
    n_states: int,
    seed: int,
) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Per agent: up to ``n_states`` distinct observations (float32) with their masks (bool),
    from episodes of the line (seeds ``seed, seed+1, ...``), and the episodes played."""
    sampler = _StateSampler(models, env_config, sarl, np.random.default_rng(seed))
    line = make_line(line_config, seed)
    horizon = COLLECT_MINUTES * 60.0
    episodes = 0
    while episodes < MAX_EPISODES and min(len(s) for s in sampler.states) < n_states:
        line.reset(seed + episodes)
        run_episode(line, sampler, until=horizon)
        episodes += 1
    out = []
    for states in sampler.states:
        picked = list(states.values())[:n_states]
        obs = np.stack([o for o, _ in picked]).astype(np.float32)
        masks = np.stack([m for _, m in picked]).astype(bool)
        out.append((obs, masks, episodes))
    return out


def random_states(
    n_features: int, n_actions: int, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random observations, half of 0/1 features and half uniform in [0, 1] (as the
    anticipating features), with random masks (at least one action allowed)."""
    obs = (rng.random((n, n_features)) < 0.3).astype(np.float32)
    obs[n // 2 :] = rng.random((n - n // 2, n_features), dtype=np.float32)
    masks = rng.random((n, n_actions)) < 0.6
    masks[np.arange(n), rng.integers(n_actions, size=n)] = True
    return obs, masks


# ---- checking ONNX against torch --------------------------------------------------------------


@dataclass(frozen=True)
class Verification:
    """How an ONNX model compared with its torch model."""

    simulated_states: int  # distinct states from simulated episodes
    simulated_episodes: int
    random_states: int
    max_abs_diff: float  # of the scores, over all states and allowed actions
    agreement: float  # share of states where ONNX's action is the model's own
    near_ties: int  # states whose best two scores lie within the tolerance (either may win)


def reference_actions(model: Any, net: MaskedScores, obs: np.ndarray, masks: np.ndarray) -> Any:
    """The model's own greedy masked actions (its ``predict``), or, for a model whose
    ``predict`` takes no masks (plain SB3 DQN), the masked argmax of its network."""
    if accepts_masks(model):
        actions, _ = model.predict(obs, deterministic=True, action_masks=masks)
        return np.asarray(actions).reshape(-1)
    with th.no_grad():
        scores = net.scores(th.as_tensor(obs)).numpy()
    return np.where(masks, scores, -np.inf).argmax(axis=1)


def verify(
    session: Any,
    model: Any,
    net: MaskedScores,
    obs: np.ndarray,
    masks: np.ndarray,
    what: str,
) -> tuple[float, int, int]:
    """Run ``session`` on the states; ConfigError on a mismatch. Returns the largest score
    difference (allowed actions), the states where the actions agree and the near ties."""
    feed_mask = masks.astype(np.float32) if net.float_mask else masks
    scores, masked, action, global_action = session.run(
        None, {"observation": obs, "action_mask": feed_mask}
    )
    with th.no_grad():
        t_scores, t_masked, _, _ = (
            x.numpy() for x in net(th.as_tensor(obs), th.as_tensor(feed_mask))
        )
    diff = np.abs(scores - t_scores)
    scale = np.maximum(1.0, np.abs(t_scores))
    worst = float(diff.max())
    if not np.all(diff <= TOLERANCE * scale):
        raise ConfigError(
            f"{what}: the ONNX scores differ from torch's by up to {worst:.3g} "
            f"(tolerance {TOLERANCE:g} relative); nothing written"
        )
    if not np.array_equal(np.isneginf(masked), np.isneginf(t_masked)):
        raise ConfigError(f"{what}: the ONNX model masks other actions than torch; nothing written")
    expected = reference_actions(model, net, obs, masks)
    # A state whose best two allowed scores are within the tolerance may go either way
    ranked = np.sort(np.where(masks, t_scores, -np.inf), axis=1)
    margin = ranked[:, -1] - ranked[:, -2] if ranked.shape[1] > 1 else np.full(len(obs), np.inf)
    ties = margin <= TOLERANCE * np.maximum(1.0, np.abs(ranked[:, -1]))
    agree = action == expected
    wrong = ~agree & ~ties
    if wrong.any():
        raise ConfigError(
            f"{what}: the ONNX action differs from the model's on {int(wrong.sum())} of "
            f"{len(obs)} states (first: state {int(np.flatnonzero(wrong)[0])}); nothing written"
        )
    if not np.array_equal(global_action, net.to_global.numpy()[action]):
        raise ConfigError(f"{what}: the ONNX global action ids are wrong; nothing written")
    return worst, int(agree.sum()), int(ties.sum())


# ---- the run and the target directory ---------------------------------------------------------


@dataclass(frozen=True)
class AgentExport:
    """One exported model, as ``export.json`` describes it."""

    agent: int
    file: str
    source: str
    source_sha256: str
    algo: str
    observation_features: list[str]
    actions: list[dict[str, Any]]
    verification: Verification
    # agent.rule_guard, in the graph: the rule's advice block and the threshold (None: inf)
    rule_guard: dict[str, Any] | None = None


@dataclass(frozen=True)
class ExportResult:
    directory: Path
    manifest: dict[str, Any]
    agents: list[AgentExport]


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_run_models(run_dir: Path, which: str) -> tuple[RunConfig, list[Path], list[Any], str]:
    """The run's config, model paths, loaded models and algorithm; ConfigError naming the
    problem (not a run, no such models, unreadable zips, models that do not fit the line)."""
    run = RunDirectory(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir} is not a run directory (no such directory)")
    if not run.config_path.is_file():
        raise ConfigError(f"{run_dir} is not a run directory (no config.yaml)")
    cfg = run_config_from_file(run.config_path)
    paths = [run.model_path(i, which) for i in range(cfg.n_agents)]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        names = ", ".join(str(p.relative_to(run_dir)) for p in missing)
        raise ConfigError(f"{run_dir} has no {which} model(s): {names} missing")
    algos = {zip_algo(p) for p in paths}
    if len(algos) != 1:
        raise ConfigError(f"{run_dir}: the {which} models come from different algorithms {algos}")
    models = [load_agent(p) for p in paths]
    check_spaces(models, cfg.line, cfg.env, cfg.training.sarl)
    return cfg, paths, models, algos.pop()


def _check_target(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--onnx {out_dir} is a file, not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        manifest = out_dir / MANIFEST
        ours = False
        with contextlib.suppress(OSError, ValueError):
            ours = json.loads(manifest.read_text()).get("format") == FORMAT
        if not ours:
            raise ConfigError(
                f"--onnx {out_dir} is a non-empty directory that holds no export of this "
                "command; give a new or empty directory"
            )
        if not overwrite:
            raise ConfigError(f"--onnx {out_dir} holds an earlier export; --overwrite replaces it")


def _actions(decision: LoaderDecision | GlobalDecision) -> list[dict[str, Any]]:
    if isinstance(decision, GlobalDecision):
        names, to_global = decision.action_names, list(range(decision.n_actions))
    else:
        names, to_global = decision.actions.names, decision.actions.to_global
    return [
        {"index": i, "name": name, "global_id": int(g)}
        for i, (name, g) in enumerate(zip(names, to_global, strict=True))
    ]


def export_run(
    run_dir: Path,
    out_dir: Path,
    *,
    which: str = "best",
    n_states: int = 1000,
    seed: int = 0,
    mask_dtype: MaskDtype = "bool",
    overwrite: bool = False,
) -> ExportResult:
    """Export the run's ``which`` models to ``out_dir`` (see the module docstring).

    ``n_states`` distinct simulated states per agent (fewer if the episodes reach fewer) and as
    many random ones are checked. ConfigError on any problem, with nothing changed on disk.
    """
    onnx, ort = require_onnx()
    _check_target(out_dir, overwrite)
    cfg, paths, models, algo = load_run_models(run_dir, which)
    sarl = cfg.training.sarl
    line = make_line(cfg.line, seed)
    decisions: list[LoaderDecision | GlobalDecision] = (
        [GlobalDecision(line, cfg.env)]
        if sarl
        else [LoaderDecision(line, i, cfg.env) for i in range(line.n_loaders)]
    )
    states = simulated_states(models, cfg.line, cfg.env, sarl, n_states, seed)
    rng = np.random.default_rng(seed + 1)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1  # tiny networks: threads only add contention
    blobs: list[bytes] = []
    agents: list[AgentExport] = []
    for i, (model, path, decision, (sim_obs, sim_masks, episodes)) in enumerate(
        zip(models, paths, decisions, states, strict=True)
    ):
        actions = _actions(decision)
        features = (
            decision.describe()
            if isinstance(decision, GlobalDecision)
            else decision.observation.describe()
        )
        scores, scores_name = score_network(model, algo)
        net = MaskedScores(
            scores,
            [a["global_id"] for a in actions],
            mask_dtype,
            guard=getattr(model, "rule_guard", None),
        )
        what = f"agent {i} ({path})"
        try:
            blob = onnx_bytes(net, len(features), len(actions), scores_name)
            onnx.checker.check_model(onnx.load_from_string(blob))
            session = ort.InferenceSession(blob, options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # the exporter, the checker and onnxruntime raise many kinds
            detail = " ".join(str(exc).split())[:300] or type(exc).__name__
            raise ConfigError(f"{what}: no valid ONNX model ({detail}); nothing written") from exc
        rand_obs, rand_masks = random_states(len(features), len(actions), len(sim_obs), rng)
        diff_sim, agree_sim, ties_sim = verify(session, model, net, sim_obs, sim_masks, what)
        diff_rand, agree_rand, ties_rand = verify(session, model, net, rand_obs, rand_masks, what)
        total = len(sim_obs) + len(rand_obs)
        agents.append(
            AgentExport(
                agent=i,
                file=f"agent_{i}.onnx",
                source=str(path),
                source_sha256=_sha256(path),
                algo=algo,
                observation_features=features,
                actions=actions,
                rule_guard=_guard_entry(getattr(model, "rule_guard", None), features),
                verification=Verification(
                    simulated_states=len(sim_obs),
                    simulated_episodes=episodes,
                    random_states=len(rand_obs),
                    max_abs_diff=max(diff_sim, diff_rand),
                    agreement=(agree_sim + agree_rand) / total,
                    near_ties=ties_sim + ties_rand,
                ),
            )
        )
        blobs.append(blob)
    manifest = _manifest(run_dir, which, cfg, algo, mask_dtype, agents)
    _write_atomically(out_dir, blobs, agents, manifest, onnx)
    return ExportResult(out_dir, manifest, agents)


def _guard_entry(guard: RuleGuard | None, features: list[str]) -> dict[str, Any] | None:
    if guard is None:
        return None
    return {
        "rule": features[guard.offset].split(" advises ")[0],
        "advice_features_from": guard.offset,
        "threshold": None if math.isinf(guard.threshold) else guard.threshold,
        "meaning": "the action output is the rule's advised action (the one-hot advice "
        "features from this index) unless the greedy action's masked score leads the advised "
        "one's by more than the threshold (null: never)",
    }


def _manifest(
    run_dir: Path,
    which: str,
    cfg: RunConfig,
    algo: str,
    mask_dtype: MaskDtype,
    agents: list[AgentExport],
) -> dict[str, Any]:
    scores = "logits" if algo == "maskable-ppo" else "q_values"
    what = (
        "the policy's action logits (unnormalised)"
        if algo == "maskable-ppo"
        else "the Q-values Q(s, a) of each of the agent's actions"
    )
    mask_type = "bool" if mask_dtype == "bool" else "float32"
    allowed = "True" if mask_dtype == "bool" else "a value above 0.5 (give 1.0)"
    restricted = "False" if mask_dtype == "bool" else "0.0"
    return {
        "format": FORMAT,
        "version": 1,
        "run": str(run_dir),
        "model": which,
        "algo": algo,
        "single_agent": cfg.training.sarl,
        "opset": OPSET,
        "stations": cfg.line.station_names,
        "line": cfg.line.model_dump(mode="json"),
        # The single agent always sees the whole line (with its times when anticipating)
        "observation_kind": (
            ("global, anticipating" if cfg.env.observation == "anticipating" else "global")
            if cfg.training.sarl
            else cfg.env.observation
        ),
        "observation_legend": OBSERVATION_LEGEND,
        "inputs": [
            {
                "name": "observation",
                "dtype": "float32",
                "shape": ["batch", "n_features"],
                "meaning": "the agent's observation at its loader's request: features in "
                "[0, 1] (see observation_legend), in the order of the agent's "
                "observation_features",
            },
            {
                "name": "action_mask",
                "dtype": mask_type,
                "shape": ["batch", "n_actions"],
                "meaning": f"{allowed} = the action is allowed, {restricted} = restricted, in "
                "the order of the agent's actions",
            },
        ],
        "outputs": [
            {"name": scores, "dtype": "float32", "shape": ["batch", "n_actions"], "meaning": what},
            {
                "name": f"masked_{scores}",
                "dtype": "float32",
                "shape": ["batch", "n_actions"],
                "meaning": f"{scores} with every restricted action at -inf",
            },
            {
                "name": "action",
                "dtype": "int64",
                "shape": ["batch"],
                "meaning": "the greedy action: index of the largest masked score in the agent's "
                "actions (the first of equal ones)",
            },
            {
                "name": "global_action",
                "dtype": "int64",
                "shape": ["batch"],
                "meaning": "the same action as the line's global id: 0..n-1 drive to station, "
                "n load, n+1 unload, n+2 wait (n = number of stations)",
            },
        ],
        "mask": {
            "semantics": f"{allowed} = allowed. The mask holds the loader's action restrictions "
            "in the current state (the rules listed here, evaluated on the loader's view as "
            "gantry_sb3.wrappers.restrictions does); the model was trained with restricted "
            "actions penalised and never picks one. Wait is never restricted, so a correct mask "
            "allows at least one action; a row that allows none is treated as unrestricted.",
            "restrictions": [
                {"rule": r, "name": Restriction(r).name} for r in cfg.env.restrictions.enabled
            ],
        },
        "agents": [
            {
                **{k: v for k, v in asdict(a).items() if k != "verification"},
                "loader": a.agent if not cfg.training.sarl else None,
                "work_area": None if cfg.training.sarl else list(cfg.line.loaders[a.agent].area),
                "n_features": len(a.observation_features),
                "n_actions": len(a.actions),
                "verification": asdict(a.verification),
            }
            for a in agents
        ],
        "verification": "each model ran in onnxruntime on states from simulated episodes of "
        "the run's line and on random states, with their masks; its scores matched the torch "
        f"network's within {TOLERANCE:g} (relative) and its action the model's own greedy "
        "masked predict() wherever the best two scores were not within that tolerance",
        "tolerance": TOLERANCE,
    }


def _write_atomically(
    out_dir: Path,
    blobs: list[bytes],
    agents: list[AgentExport],
    manifest: dict[str, Any],
    onnx: Any,
) -> None:
    """Write everything into a fresh directory beside ``out_dir`` and rename it into place."""
    out_dir = out_dir.absolute()
    created: list[Path] = []  # parent directories made here, removed again on failure
    parent = out_dir.parent
    while not parent.exists():
        created.append(parent)
        parent = parent.parent
    tmp = out_dir.with_name(f".{out_dir.name}.export-{os.getpid()}.tmp")
    old = out_dir.with_name(f".{out_dir.name}.export-{os.getpid()}.old")
    try:
        for p in reversed(created):
            p.mkdir()
        tmp.mkdir()
        for blob, agent in zip(blobs, agents, strict=True):
            model = onnx.load_from_string(blob)
            model.producer_name = "gantry-sb3"
            model.doc_string = (
                f"gantry-sb3 agent {agent.agent} ({agent.algo}) from {agent.source}; "
                f"see {MANIFEST} for the inputs, outputs, features and actions"
            )
            onnx.save(model, str(tmp / agent.file))
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
        if out_dir.exists():
            os.replace(out_dir, old)  # an empty directory or an earlier export (checked)
        try:
            os.replace(tmp, out_dir)
        except OSError:
            if old.exists():
                os.replace(old, out_dir)
            raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for p in created:
            with contextlib.suppress(OSError):
                p.rmdir()
        raise
    shutil.rmtree(old, ignore_errors=True)
