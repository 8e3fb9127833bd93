"""Learning benchmark: threaded vs alternating MARL on the default restricted 3x2 line.

Trains in chunks (resuming the same run) and validates the current and the "best" models after
each chunk, greedy over ``--val-episodes`` episodes of 2 h. Prints, per mode, the first episode
count and wall-clock at which a validated throughput >= ``--target`` was measured.

    python benchmarks/bench_train.py --episodes 2500 --chunk 250 --target 155
"""

from __future__ import annotations

import argparse
import platform
import shutil
from pathlib import Path

from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning.evaluation import evaluate_models
from gantry_sb3.learning.models import load_model
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.learning.trainer import Trainer


def validate(run: RunDirectory, cfg, which: str, episodes: int, seed: int) -> float:
    models = [
        load_model(cfg.agent.algo, run.model_path(i, which)) for i in range(len(cfg.line.loaders))
    ]
    ev = evaluate_models(models, cfg.line, cfg.env, episodes=episodes, hours=2.0, seed=seed)
    return ev.throughput_per_hour.mean


def bench(mode: str, args: argparse.Namespace) -> dict[str, object]:
    root = Path(args.out) / f"bench-{mode}-s{args.seed}"
    if root.exists():
        shutil.rmtree(root)
    run = RunDirectory(root)
    run.create()
    reached: tuple[int, float, float] | None = None
    history = []
    done = 0
    while done < args.episodes:
        done = min(done + args.chunk, args.episodes)
        cfg = load_run_config(
            args.preset, overrides={"training": {"mode": mode, "episodes": done, "seed": args.seed}}
        )
        rec = Trainer(cfg, run, resume=done > args.chunk).run()
        cur = validate(run, cfg, "checkpoint", args.val_episodes, 10_000)
        best = validate(run, cfg, "best", args.val_episodes, 10_000)
        history.append((done, rec.wall_seconds, cur, best))
        print(
            f"{mode:11s} episode {done:5d}  wall {rec.wall_seconds:7.1f} s  validated current {cur:6.1f}/h  best {best:6.1f}/h",
            flush=True,
        )
        if reached is None and max(cur, best) >= args.target:
            reached = (done, rec.wall_seconds, max(cur, best))
    return {"mode": mode, "history": history, "reached": reached}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="exp2-restricted")
    p.add_argument("--episodes", type=int, default=2500)
    p.add_argument("--chunk", type=int, default=250)
    p.add_argument("--val-episodes", type=int, default=20)
    p.add_argument("--target", type=float, default=155.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--modes", nargs="+", default=["threaded", "alternating"])
    p.add_argument("--out", default="runs")
    args = p.parse_args()
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}"
    )
    for mode in args.modes:
        r = bench(mode, args)
        if r["reached"]:
            e, w, v = r["reached"]
            print(
                f"{mode}: validated {v:.1f}/h >= {args.target} after {e} episodes, {w:.0f} s wall"
            )
        else:
            print(f"{mode}: did not reach {args.target}/h within {args.episodes} episodes")


if __name__ == "__main__":
    main()
