"""Same seed, same results: record what a checkout computes, and compare two records.

A refactoring must not change what the toolkit computes. ``record`` writes, into one folder,
``simulate --json`` of every preset and hand-written policy, and ``metrics.csv`` of
``train -p exp2-restricted --episodes 300 --seed 0`` in both modes (the two trainings run in
parallel, one per core). ``compare`` prints every difference between two such folders, wall-clock
columns excepted, and exits 1 if there is one.

    python benchmarks/same_results.py record /tmp/before      # on the old checkout
    python benchmarks/same_results.py record /tmp/after       # on the new one
    python benchmarks/same_results.py compare /tmp/before /tmp/after

To record an older commit without installing it, point ``PYTHONPATH`` at a worktree of it (with
``gantry_sb3/wrappers`` linked to its ``wrappers/``, the layout the package maps).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

POLICIES = ("fifo", "heuristic", "random")
MODES = ("threaded", "alternating")
WALL_CLOCK = {"wall_seconds"}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "gantry_sb3", *args]


def record(out: Path, episodes: int, train_episodes: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    trainings = []
    for mode in MODES:
        run = out / f"train-{mode}"
        cmd = _cli(
            "train", "-p", "exp2-restricted", "--episodes", str(train_episodes), "--seed", "0",
            "--mode", mode, "--run-dir", str(run), "--overwrite", "--no-progress",
        )  # fmt: skip
        log = (out / f"train-{mode}.log").open("w")
        trainings.append(
            (mode, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env))
        )
    names = subprocess.run(_cli("presets"), capture_output=True, text=True, check=True, env=env)
    presets = [line.split()[0] for line in names.stdout.splitlines() if line.strip()]
    results = {}
    for preset in presets:
        for policy in POLICIES:
            done = subprocess.run(
                _cli("simulate", "-p", preset, "--policy", policy, "--episodes", str(episodes),
                     "--json"),
                capture_output=True, text=True, env=env,
            )  # fmt: skip
            results[f"{preset}/{policy}"] = (
                json.loads(done.stdout) if done.returncode == 0 else {"error": done.stderr.strip()}
            )
    (out / "simulate.json").write_text(json.dumps(results, indent=1, sort_keys=True))
    for mode, proc in trainings:
        if proc.wait() != 0:
            sys.exit(f"train --mode {mode} failed; see {out / f'train-{mode}.log'}")
    print(f"recorded {len(results)} simulate outputs and {len(MODES)} trainings in {out}")


def _metrics(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return [{k: v for k, v in row.items() if k not in WALL_CLOCK} for row in csv.DictReader(f)]


def compare(a: Path, b: Path) -> int:
    diffs = []
    sim_a = json.loads((a / "simulate.json").read_text())
    sim_b = json.loads((b / "simulate.json").read_text())
    for key in sorted(set(sim_a) | set(sim_b)):
        old, new = sim_a.get(key), sim_b.get(key)
        if isinstance(old, dict) and isinstance(new, dict):
            new = {k: v for k, v in new.items() if k in old}  # fields added since are no difference
        if old != new:
            diffs.append(f"simulate {key}: {old} != {new}")
    for mode in MODES:
        rows_a = _metrics(a / f"train-{mode}" / "metrics.csv")
        rows_b = _metrics(b / f"train-{mode}" / "metrics.csv")
        if len(rows_a) != len(rows_b):
            diffs.append(f"train {mode}: {len(rows_a)} rows != {len(rows_b)} rows")
        for ra, rb in zip(rows_a, rows_b, strict=False):
            if ra != rb:
                changed = {
                    k: (ra.get(k), rb.get(k))
                    for k in ra.keys() | rb.keys()
                    if ra.get(k) != rb.get(k)
                }
                diffs.append(f"train {mode} episode {ra.get('episode')}: {changed}")
                break  # later rows follow from the first difference
    for line in diffs:
        print(line)
    n_sim = len(sim_a)
    print(f"{len(diffs)} difference(s) over {n_sim} simulate outputs and {len(MODES)} trainings")
    return 1 if diffs else 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record this checkout's results into a folder")
    rec.add_argument("out", type=Path)
    rec.add_argument("--episodes", type=int, default=10, help="simulate episodes per preset/policy")
    rec.add_argument("--train-episodes", type=int, default=300)
    cmp_ = sub.add_parser("compare", help="compare two recorded folders")
    cmp_.add_argument("a", type=Path)
    cmp_.add_argument("b", type=Path)
    args = parser.parse_args()
    if args.command == "record":
        record(args.out, args.episodes, args.train_episodes)
    else:
        sys.exit(compare(args.a, args.b))


if __name__ == "__main__":
    main()
