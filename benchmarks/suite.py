"""Reproduce the study's experiments, with peers and ablations, and write docs/results.md.

Every entry trains with ``gantry-sb3 train`` (study settings, scaled by ``--budget``), then
validates its "best" and "final" models with ``gantry-sb3 evaluate`` (greedy, masks, 2 h
episodes) next to FIFO, the heuristic and the upper bound on the same seeds. Every number in
the table comes from these runs; only the study's own figures (its column) are quoted.

    python benchmarks/suite.py --budget 0.3 --val-episodes 50 --jobs 2     # about an hour
    python benchmarks/suite.py --quick                                     # a few minutes
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from gantry_sb3.config import load_raw


@dataclass(frozen=True)
class Entry:
    label: str
    preset: str
    kind: str  # study | peer | ablation
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    study: str = ""  # the study's reported figure, quoted for comparison


ENTRIES = [
    Entry("single agent, 1 loader", "sarl-1-loader", "study"),
    Entry("single agent, 2 loaders", "sarl-2-loaders", "study", study="153/h (2600 actions/h)"),
    Entry("MARL all stations", "exp1-all-stations", "study", study="158/h (1530 + 1350)"),
    Entry("MARL restricted", "exp2-restricted", "study", study="159/h (1520 + 1360)"),
    Entry("MARL graduated reward", "exp3-graduated", "study", study="159/h (1600 + 1450)"),
    Entry(
        "MARL drive penalty",
        "exp4-drive-penalty",
        "study",
        study="159/h best (1510 + 1290); final collapsed",
    ),
    Entry("failures: all stations", "exp5-failures-all-stations", "study", study="~140/h"),
    Entry("failures: restricted", "exp5-failures-restricted", "study", study="~140/h"),
    Entry("failures: graduated", "exp5-failures-graduated", "study", study="~140/h"),
    Entry("failures: drive penalty", "exp5-failures-drive-penalty", "study", study="~140/h"),
    Entry("failures: single agent", "exp5-failures-sarl", "study", study="~120/h"),
    Entry("five steps", "exp6-five-steps", "study", study="~100/h"),
    Entry("five steps, slowed", "exp6-five-steps-slowed", "study", study="105/h"),
    Entry("peer: plain SB3 DQN", "exp2-restricted", "peer", {"agent": {"algo": "sb3-dqn"}}),
    Entry("peer: MaskablePPO", "exp2-restricted", "peer", {"agent": {"algo": "maskable-ppo"}}),
    Entry(
        "ablation: no duration discount",
        "exp2-restricted",
        "ablation",
        {"agent": {"duration_discount": False}},
    ),
    Entry(
        "ablation: global observation",
        "exp2-restricted",
        "ablation",
        {"env": {"observation": "global"}},
    ),
    Entry(
        "ablation: all stations + rule 13",
        "exp1-all-stations",
        "ablation",
        {"env": {"restrictions": {"enabled": [*range(1, 12), 13]}}},
    ),
]
QUICK = ["exp2-restricted", "sarl-1-loader"]


def slug(e: Entry) -> str:
    extra = "-".join(f"{k}-{v}" for sec in e.overrides.values() for k, v in sec.items())
    raw = (e.preset + ("-" + extra if extra else "")).lower()
    return re.sub(r"[^a-z0-9.]+", "-", raw).strip("-")


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "gantry_sb3", *args]


def episodes_to_95(metrics: Path, window: int = 10) -> tuple[float, float]:
    """First episode (and wall seconds) where the moving average reaches 95% of its best."""
    with metrics.open() as f:
        rows = list(csv.DictReader(f))
    tp = [float(r["throughput_per_hour"]) for r in rows]
    ma = [
        sum(tp[max(0, i - window + 1) : i + 1]) / len(tp[max(0, i - window + 1) : i + 1])
        for i in range(len(tp))
    ]
    if not ma or max(ma) <= 0:
        return math.nan, math.nan
    target = 0.95 * max(ma)
    i = next(i for i, v in enumerate(ma) if v >= target)
    return float(rows[i]["episode"]), float(rows[i]["wall_seconds"])


def run_entry(e: Entry, args: argparse.Namespace, seed: int) -> dict[str, Any]:
    root = Path(args.out) / f"{slug(e)}-s{seed}"
    cfg_dir = Path(args.out) / "configs"
    cfg_dir.mkdir(parents=True, exist_ok=True)
    data, _origin = load_raw(e.preset)
    for section, values in e.overrides.items():
        data[section] = {**(data.get(section) or {}), **values}
    episodes = int((data.get("training") or {}).get("episodes", 1200))
    budget = args.budget
    if args.max_episodes and episodes * budget > args.max_episodes:
        budget = args.max_episodes / episodes  # e.g. the single agent's 40,000 episodes
    data["training"] = {**(data.get("training") or {}), "seed": seed}
    cfg_file = cfg_dir / f"{slug(e)}-s{seed}.yaml"
    cfg_file.write_text(yaml.safe_dump(data, sort_keys=False))
    log = root.with_suffix(".log")
    t0 = time.perf_counter()
    with log.open("w") as out:
        train = subprocess.run(
            cli("train", "-c", str(cfg_file), "--budget", f"{budget:.6g}", "--run-dir", str(root), "--overwrite", "--no-progress"),
            stdout=out, stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"},
        )  # fmt: skip
    train_wall = time.perf_counter() - t0
    result: dict[str, Any] = {
        "entry": e,
        "seed": seed,
        "run": str(root),
        "budget": budget,
        "train_wall": train_wall,
    }
    if train.returncode != 0:
        result["error"] = f"train failed (exit {train.returncode}), see {log}"
        return result
    for which in ("best", "final"):
        ev = subprocess.run(
            cli("evaluate", str(root), "--model", which, "--episodes", str(args.val_episodes), "--hours", str(args.val_hours), "--json"),
            capture_output=True, text=True,
        )  # fmt: skip
        if ev.returncode != 0:
            result["error"] = f"evaluate {which} failed: {ev.stderr.strip()}"
            return result
        result[which] = json.loads(ev.stdout)
    state = json.loads((root / "state.json").read_text())
    result["episodes"] = state["episode"]
    result["best_episode"] = state.get("best_episode")
    result["to95"] = episodes_to_95(root / "metrics.csv")
    return result


def fmt_tp(d: dict[str, Any]) -> str:
    return f"{d['mean']:.1f} ± {d['ci95']:.1f}"


def table(results: list[dict[str, Any]]) -> str:
    head = (
        "| strategy | preset | episodes (budget) | validated best /h | actions/h per agent (best) "
        "| validated final /h | to 95% of best MA: episode, wall | FIFO /h | heuristic /h | bound /h | study |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in results:
        e: Entry = r["entry"]
        if "error" in r:
            lines.append(
                f"| {e.label} | {e.preset} | – | failed: {r['error']} | | | | | | | {e.study} |"
            )
            continue
        b, f = r["best"], r["final"]
        acts = " + ".join(f"{a:.0f}" for a in b["actions_per_hour"])
        ep95, w95 = r["to95"]
        lines.append(
            f"| {e.label} | {e.preset} | {r['episodes']} ({r['budget']:.3g}) | {fmt_tp(b['throughput_per_hour'])} | {acts} "
            f"| {fmt_tp(f['throughput_per_hour'])} | {ep95:.0f}, {w95:.0f} s | {fmt_tp(b['fifo_throughput_per_hour'])} "
            f"| {fmt_tp(b['heuristic_throughput_per_hour'])} | {b['upper_bound_per_hour']:.1f} | {e.study} |"
        )
    return head + "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--budget", type=float, default=1.0, help="fraction of each preset's episodes")
    p.add_argument("--max-episodes", type=int, default=2500, help="cap per entry (0: none)")
    p.add_argument("--val-episodes", type=int, default=100)
    p.add_argument("--val-hours", type=float, default=2.0)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--only", nargs="*", help="entry presets/labels to run")
    p.add_argument("--quick", action="store_true", help="tiny budgets: see the pipeline work")
    p.add_argument("--out", default="runs/suite")
    p.add_argument("--docs", default="docs/results.md")
    args = p.parse_args()
    entries = ENTRIES
    if args.quick:
        args.budget, args.max_episodes, args.val_episodes, args.val_hours = 0.004, 10, 2, 0.5
        entries = [e for e in ENTRIES if e.preset in QUICK and e.kind == "study"]
        if args.docs == "docs/results.md":
            args.docs = str(Path(args.out) / "results.md")
    if args.only:
        entries = [e for e in entries if e.preset in args.only or e.label in args.only]
    jobs = [(e, s) for e in entries for s in range(args.seeds)]
    started = time.perf_counter()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(run_entry, e, args, s) for e, s in jobs]
        results = []
        for fut in futures:
            r = fut.result()
            results.append(r)
            status = r.get("error") or f"best {fmt_tp(r['best']['throughput_per_hour'])}/h"
            print(f"{r['entry'].label} (seed {r['seed']}): {status}", flush=True)
    wall = time.perf_counter() - started
    cmd = "python benchmarks/suite.py " + shlex.join(sys.argv[1:])
    text = (
        "# Results\n\n"
        f"Produced by `{cmd}` on {time.strftime('%Y-%m-%d')}: {platform.machine()} "
        f"({os.cpu_count()} cores), Python {platform.python_version()}, {wall / 60:.0f} min wall for the "
        f"whole suite with {args.jobs} jobs in parallel. Budget {args.budget:g} of each preset's "
        f"episodes (capped at {args.max_episodes}), ε decay scaled to match; validation: "
        f"{args.val_episodes} greedy episodes of {args.val_hours:g} h (seeds 10000...), the same seeds for "
        "FIFO and the heuristic. The 'study' column quotes the study's reported figures "
        "(its simulator, its timings); everything else was measured by this run.\n\n"
        + table(results)
    )
    Path(args.docs).parent.mkdir(parents=True, exist_ok=True)
    Path(args.docs).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
