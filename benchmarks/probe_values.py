"""What a run's learned values look like: the action gaps of its models in their own greedy
episode, and how the values moved against the returns during training.

Per run directory (written by ``gantry-sb3 train``):

* ``gap``: the best and final models play one greedy, masked episode (``--seed``, ``--hours``);
  at every decision with two allowed actions or more, the best allowed Q minus the second
  (median), that gap over |Q| (median), and the share of decisions within 1% of |Q|: choices
  that close follow the network's noise rather than the line.
* ``drift``: the mean, over the agents that trained, of ``train/q_max_mean`` and
  ``rollout/ep_rew_mean`` (TensorBoard) at a quarter of the run and at its end. Values that
  rise while the returns fall are overestimated.

    python benchmarks/probe_values.py runs/my_run [runs/other ...] [--seed 10000] [--hours 2]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from gantry_sb3.config.run import run_config_from_file
from gantry_sb3.learning.evaluation import load_agent
from gantry_sb3.learning.players import ModelCoPlayer, PerLoader
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.sim import make_line
from gantry_sb3.sim.episode import run_episode


class GapRecorder:
    """Stands in for a model in ``ModelCoPlayer``: acts as the model and records, per decision
    with two allowed actions or more, (best − second allowed Q, |best|) on the very observation
    and mask the model was given."""

    def __init__(self, model: Any, gaps: list[tuple[float, float]]) -> None:
        self.model = model
        self.gaps = gaps

    def predict(
        self, observation: np.ndarray, deterministic: bool = True, action_masks: Any = None
    ) -> tuple[np.ndarray, None]:
        action, _ = self.model.predict(
            observation, deterministic=deterministic, action_masks=action_masks
        )
        allowed = np.asarray(action_masks, dtype=bool)
        if allowed.sum() >= 2:
            with th.no_grad():
                obs = th.as_tensor(observation[None], dtype=th.float32, device=self.model.device)
                q = self.model.q_net(obs).cpu()
            top = np.sort(q.numpy()[0][allowed])[::-1]
            self.gaps.append((float(top[0] - top[1]), abs(float(top[0]))))
        return action, None


def gaps(run: RunDirectory, which: str, seed: int, hours: float) -> dict[str, float]:
    cfg = run_config_from_file(run.config_path)
    if cfg.training.sarl or cfg.agent.algo != "dqn":
        raise SystemExit(f"{run.root}: probe_values reads per-loader DQN models only")
    records: list[tuple[float, float]] = []
    players = [
        ModelCoPlayer(GapRecorder(load_agent(run.model_path(i, which)), records), i, cfg.env)
        for i in run.agent_indices()
    ]
    line = make_line(cfg.line, seed)
    line.reset(seed)
    stats = run_episode(line, PerLoader(players), until=hours * 3600.0)
    if not records:
        raise SystemExit(
            f"{run.root}: the {which} models never had two allowed actions to choose from"
        )
    g = np.array(records)
    rel = g[:, 0] / np.maximum(g[:, 1], 1e-9)
    return {
        "throughput": stats.throughput_per_hour,
        "q": float(np.median(g[:, 1])),
        "gap": float(np.median(g[:, 0])),
        "rel": float(np.median(rel)),
        "within_1pct": float(np.mean(rel < 0.01)),
    }


def drift(run: RunDirectory) -> dict[str, float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def at(scalars: list[Any], frac: float) -> float:
        i = min(len(scalars) - 1, int(frac * (len(scalars) - 1)))
        window = scalars[max(0, i - 5) : i + 1]
        return float(np.mean([s.value for s in window]))

    rows = []
    for a in sorted(run.tensorboard.glob("agent_*_1")):
        events = EventAccumulator(str(a), size_guidance={"scalars": 0})
        events.Reload()
        tags = events.Tags()["scalars"]
        if "train/q_max_mean" in tags and "rollout/ep_rew_mean" in tags:  # it has trained
            q, ret = events.Scalars("train/q_max_mean"), events.Scalars("rollout/ep_rew_mean")
            rows.append((at(q, 0.25), at(q, 1.0), at(ret, 0.25), at(ret, 1.0)))
    if not rows:
        raise SystemExit(
            f"{run.root}: no agent has logged train/q_max_mean (tensorboard/agent_*_1)"
        )
    q_quarter, q_end, ret_quarter, ret_end = map(float, np.mean(rows, axis=0))
    return {"q_quarter": q_quarter, "q_end": q_end, "ret_quarter": ret_quarter, "ret_end": ret_end}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--seed", type=int, default=10000)
    parser.add_argument("--hours", type=float, default=2.0)
    args = parser.parse_args()
    if args.hours <= 0:
        parser.error("--hours > 0")
    runs = [RunDirectory(path) for path in args.runs]
    for run in runs:  # all checked before the first is probed
        if not run.config_path.is_file() or not all(
            run.model_path(i, w).is_file() for i in run.agent_indices() for w in ("best", "final")
        ):
            parser.error(
                f"{run.root}: not a finished run (needs config.yaml and every best/final zip)"
            )
    for run in runs:
        d = drift(run)
        print(
            f"{run.root.name}: q_max_mean {d['q_quarter']:.2f} -> {d['q_end']:.2f}, "
            f"ep_rew_mean {d['ret_quarter']:.1f} -> {d['ret_end']:.1f}"
        )
        for which in ("best", "final"):
            g = gaps(run, which, args.seed, args.hours)
            print(
                f"  {which:5s} {g['throughput']:6.1f}/h  |Q| {g['q']:.2f}  gap {g['gap']:.3f}  "
                f"gap/|Q| {g['rel']:.4f}  within 1%: {g['within_1pct']:.0%}"
            )


if __name__ == "__main__":
    main()
