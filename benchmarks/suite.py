"""Reproduce the study's experiments, with peers and ablations, and write docs/results.md.

Every entry trains with ``gantry-sb3 train`` (study settings, scaled by ``--budget``), then
validates its "best" and "final" models with ``gantry-sb3 evaluate`` (greedy, masks, 2 h
episodes) next to FIFO, the heuristic and the upper bound on the same seeds. Every number in
the table comes from these runs; only the study's own figures (its column) are quoted.

    python benchmarks/suite.py                      # study budgets (single agent capped), hours
    python benchmarks/suite.py --budget 0.3         # about an hour on 2 cores
    python benchmarks/suite.py --quick              # a few minutes

Each finished entry is kept in ``<out>/<entry>-s<seed>.result.json`` and the table is rewritten
after every entry, so a stopped suite loses only the entries in progress: run the same command
again and it reuses every entry trained with the same settings (``--fresh`` retrains all).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from gantry_sb3.cli.sweep_results import episodes_to_fraction
from gantry_sb3.config.files import load_raw
from gantry_sb3.learning.rundir import RunDirectory, read_metrics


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
        "ablation: all stations, study's rules (no 13)",
        "exp1-all-stations",
        "ablation",
        {"env": {"restrictions": {"enabled": list(range(1, 12))}}},
    ),
]
QUICK = ["exp2-restricted", "sarl-1-loader"]


# A slug's longest file name adds "-s<seed>.result.json" to it; file names end at 255 bytes
MAX_SLUG = 225


def slug(e: Entry) -> str:
    """The entry's name in file names: preset and overrides, cut with a hash of the whole
    where a long override list would pass the file-name limit."""
    extra = "-".join(f"{k}-{v}" for sec in e.overrides.values() for k, v in sec.items())
    base = Path(e.preset).stem if e.preset.endswith((".yaml", ".yml")) else e.preset
    raw = (base + ("-" + extra if extra else "")).lower()
    name = re.sub(r"[^a-z0-9.]+", "-", raw).strip("-")
    if len(name) <= MAX_SLUG:
        return name
    digest = hashlib.sha256(name.encode()).hexdigest()[:12]
    return f"{name[: MAX_SLUG - 13].rstrip('-')}-{digest}"


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "gantry_sb3", *args]


def episodes_to_95(metrics: Path, window: int = 10) -> tuple[float, float]:
    """First episode (and wall seconds) where the moving average reaches 95% of its best."""
    rows = read_metrics(metrics)
    e = episodes_to_fraction([r["throughput_per_hour"] for r in rows], window)
    if e is None:
        return math.nan, math.nan
    return rows[e - 1]["episode"], rows[e - 1]["wall_seconds"]


def merged(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``override`` laid over it, nested sections key by key (an override of
    ``env.rewards.line_share`` keeps a preset's other reward values)."""
    out = dict(base)
    for key, value in override.items():
        old = out.get(key)
        out[key] = (
            merged(old, value) if isinstance(old, dict) and isinstance(value, dict) else value
        )
    return out


def entry_config(e: Entry, args: argparse.Namespace) -> tuple[dict[str, Any], float]:
    """The entry's run config (preset plus overrides) and its budget after the cap."""
    if e.preset.endswith((".yaml", ".yml")):  # a config file, e.g. a generated line
        data, _origin = load_raw(config=e.preset)
    else:
        data, _origin = load_raw(e.preset)
    for section, values in e.overrides.items():
        data[section] = merged(data.get(section) or {}, values)
    episodes = int((data.get("training") or {}).get("episodes", 1200))
    budget = args.budget
    if args.max_episodes and episodes * budget > args.max_episodes:
        budget = args.max_episodes / episodes  # e.g. the single agent's 40,000 episodes
    return data, budget


def estimated_cost(e: Entry, args: argparse.Namespace) -> float:
    """Rough training cost (simulated loader-minutes), to start the longest entries first."""
    data, budget = entry_config(e, args)
    episodes = int((data.get("training") or {}).get("episodes", 1200)) * budget
    minutes = float((data.get("env") or {}).get("episode_minutes", 20))
    ppo = (data.get("agent") or {}).get("algo") == "maskable-ppo"
    return episodes * minutes * (4.0 if ppo else 1.0)  # MaskablePPO ran ~4x slower per episode


# The restrictions a config without its own list trained with before rule 12 became a default
# (2026-12-21): results stored without "restrictions" were trained under them.
RESTRICTIONS_BEFORE_RULE_12 = [*range(1, 12), 13]


def _split_restrictions(data: dict[str, Any]) -> tuple[dict[str, Any], list[int] | None]:
    """``data`` without its env's list of restrictions, and that list (None if it has none)."""
    env = dict(data.get("env") or {})
    restrictions = dict(env.get("restrictions") or {})
    own = restrictions.pop("enabled", None)
    if own is None:
        return data, None
    env["restrictions"] = restrictions
    if not restrictions:
        del env["restrictions"]
    return {**data, "env": env}, sorted(set(own))


def settings(e: Entry, args: argparse.Namespace, seed: int) -> dict[str, Any]:
    """What a cached result must match to be reused. The restrictions trained with are kept
    apart, resolved (the config's own list, else the default): a changed default is then not
    taken for the one a cached run trained with, and a preset that now pins the list it used
    to take by default keeps its cached runs."""
    from gantry_sb3.config.env import RestrictionConfig

    data, budget = entry_config(e, args)
    config, own = _split_restrictions(data)
    return {
        "config": config,
        "restrictions": own if own is not None else list(RestrictionConfig().enabled),
        "seed": seed,
        "budget": round(budget, 6),
        "val_episodes": args.val_episodes,
        "val_hours": args.val_hours,
    }


def stored_settings(stored: dict[str, Any]) -> dict[str, Any]:
    """A cached result's settings in today's form; one stored before they held the resolved
    restrictions trained with its config's own list, or with the default of then."""
    kept = dict(stored.get("settings") or {})
    if "restrictions" not in kept and "config" in kept:
        kept["config"], own = _split_restrictions(kept["config"])
        kept["restrictions"] = own if own is not None else RESTRICTIONS_BEFORE_RULE_12
    return kept


def result_path(e: Entry, args: argparse.Namespace, seed: int) -> Path:
    return Path(args.out) / f"{slug(e)}-s{seed}.result.json"


def cached_result(e: Entry, args: argparse.Namespace, seed: int) -> dict[str, Any] | None:
    path = result_path(e, args, seed)
    if args.fresh or not path.is_file():
        return None
    stored = json.loads(path.read_text())
    if stored_settings(stored) != json.loads(json.dumps(settings(e, args, seed))):
        return None
    stored["entry"], stored["reused"] = e, True
    return stored


def run_entry(e: Entry, args: argparse.Namespace, seed: int) -> dict[str, Any]:
    cached = cached_result(e, args, seed)
    if cached is not None:
        return cached
    root = Path(args.out) / f"{slug(e)}-s{seed}"
    cfg_dir = Path(args.out) / "configs"
    cfg_dir.mkdir(parents=True, exist_ok=True)
    data, budget = entry_config(e, args)
    data["training"] = {**(data.get("training") or {}), "seed": seed}
    cfg_file = cfg_dir / f"{slug(e)}-s{seed}.yaml"
    cfg_file.write_text(yaml.safe_dump(data, sort_keys=False))
    log = root.parent / f"{root.name}.log"  # not with_suffix: slugs hold dots (0.5)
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
    t1 = time.perf_counter()
    for which in ("best", "final"):
        ev = subprocess.run(
            cli("evaluate", str(root), "--model", which, "--episodes", str(args.val_episodes), "--hours", str(args.val_hours), "--json"),
            capture_output=True, text=True,
        )  # fmt: skip
        if ev.returncode != 0:
            result["error"] = f"evaluate {which} failed: {ev.stderr.strip()}"
            return result
        result[which] = json.loads(ev.stdout)
    state = RunDirectory(root).read_state()
    result["episodes"] = state["episode"]
    result["best_episode"] = state.get("best_episode")
    result["to95"] = episodes_to_95(root / "metrics.csv")
    result["eval_wall"] = time.perf_counter() - t1
    keep = {k: v for k, v in result.items() if k != "entry"}
    keep["settings"] = settings(e, args, seed)
    result_path(e, args, seed).write_text(json.dumps(keep, indent=1))
    return result


def fmt_tp(ds: list[dict[str, Any]]) -> str:
    """One seed: mean ± 95% CI over the validation episodes; several: mean of the seeds' means."""
    if len(ds) == 1:
        return f"{ds[0]['mean']:.1f} ± {ds[0]['ci95']:.1f}"
    means = [d["mean"] for d in ds]
    return f"{sum(means) / len(means):.1f} (seeds: {', '.join(f'{m:.1f}' for m in means)})"


def row(e: Entry, runs: list[dict[str, Any]], seeds: int) -> str:
    done = [r for r in runs if "error" not in r]
    failed = [r for r in runs if "error" in r]
    if not done:
        why = f"failed: {failed[0]['error']}" if failed else "not run yet"
        return f"| {e.label} | {e.preset} | – | {why} | | | | | | | | {e.study} |"
    first = done[0]
    best = [r["best"] for r in done]
    final = [r["final"] for r in done]
    acts = " + ".join(f"{a:.0f}" for a in first["best"]["actions_per_hour"])
    to95 = "; ".join(f"{r['to95'][0]:.0f}, {r['to95'][1]:.0f} s" for r in done)
    seeds_note = f" ({len(done)} of {seeds} seeds)" if len(done) < seeds else ""
    b = first["best"]
    return (
        f"| {e.label} | {e.preset} | {first['episodes']} ({first['budget']:.3g}){seeds_note} "
        f"| {fmt_tp([d['throughput_per_hour'] for d in best])} | {acts} "
        f"| {fmt_tp([d['throughput_per_hour'] for d in final])} | {to95} "
        f"| {fmt_tp([b['fifo_throughput_per_hour']])} | {fmt_tp([b['heuristic_throughput_per_hour']])} "
        f"| {b['upper_bound_per_hour']:.1f} | {_of_bound(best, b['upper_bound_per_hour'])} "
        f"| {e.study} |"
    )


def _of_bound(best: list[dict[str, Any]], bound: float) -> str:
    """The validated best as a share of the line's proven upper bound (mean over the seeds)."""
    if bound <= 0:
        return "–"
    mean = sum(d["throughput_per_hour"]["mean"] for d in best) / len(best)
    return f"{100.0 * mean / bound:.1f}%"


def table(entries: list[Entry], results: dict[tuple[int, int], dict[str, Any]], seeds: int) -> str:
    head = (
        "| strategy | preset | episodes (budget) | validated best /h | actions/h per agent (best, seed 0) "
        "| validated final /h | to 95% of best MA: episode, wall | FIFO /h | heuristic /h | bound /h | best % of bound | study |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        row(e, [results[k, s] for s in range(seeds) if (k, s) in results], seeds)
        for k, e in enumerate(entries)
    ]
    return head + "\n".join(lines) + "\n"


def report(
    args: argparse.Namespace,
    entries: list[Entry],
    results: dict[tuple[int, int], dict[str, Any]],
    wall: float,
    total: int,
) -> str:
    cmd = "python benchmarks/suite.py " + shlex.join(sys.argv[1:])
    fresh = [r for r in results.values() if not r.get("reused")]
    reused = len(results) - len(fresh)
    compute = sum(r.get("train_wall", 0.0) + r.get("eval_wall", 0.0) for r in results.values())
    status = (
        "complete"
        if len(results) == total
        else f"in progress or stopped: {len(results)} of {total} runs done"
    )
    return (
        "# Results\n\n"
        "See also: [results-products.md](results-products.md) (the product and kinematic presets, "
        "3 seeds each, issue 16) and [results-lines.md](results-lines.md) (generated lines and the "
        "rule-anchored learner, issue 12).\n\n"
        f"Produced by `{cmd}` on {time.strftime('%Y-%m-%d')} ({status}): {platform.machine()} "
        f"({os.cpu_count()} cores), Python {platform.python_version()}. This invocation: "
        f"{wall / 60:.1f} min wall with {args.jobs} jobs in parallel, {len(fresh)} runs trained"
        + (f", {reused} reused from an earlier invocation with the same settings" if reused else "")
        + f"; {compute / 60:.1f} min of training and validation summed over all runs in the table. "
        f"Budget {args.budget:g} of each preset's episodes (capped at {args.max_episodes}), "
        "ε decay scaled to match; validation: "
        f"{args.val_episodes} greedy episodes of {args.val_hours:g} h (seeds 10000...), the same "
        "seeds for FIFO and the heuristic. The 'study' column quotes the study's reported figures "
        "(its simulator, its timings); everything else was measured by these runs.\n\n"
        + table(entries, results, args.seeds)
    )


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--budget", type=float, default=1.0, help="fraction of each preset's episodes")
    p.add_argument("--max-episodes", type=int, default=5000, help="cap per entry (0: none)")
    p.add_argument("--val-episodes", type=int, default=100)
    p.add_argument("--val-hours", type=float, default=2.0)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--only", nargs="*", help="entry presets/labels to run")
    p.add_argument("--quick", action="store_true", help="tiny budgets: see the pipeline work")
    p.add_argument("--fresh", action="store_true", help="retrain entries that have a result")
    p.add_argument("--out", default="runs/suite")
    p.add_argument("--docs", default="docs/results.md")
    args = p.parse_args()
    if args.budget <= 0 or args.val_episodes < 1 or args.seeds < 1 or args.jobs < 1:
        p.error("--budget must be > 0; --val-episodes, --seeds and --jobs at least 1")
    entries = ENTRIES
    if args.quick:
        args.budget, args.max_episodes, args.val_episodes, args.val_hours = 0.004, 10, 2, 0.5
        entries = [e for e in ENTRIES if e.preset in QUICK and e.kind == "study"]
        if args.docs == "docs/results.md":
            args.docs = str(Path(args.out) / "results.md")
    if args.only:
        unknown = set(args.only) - {e.preset for e in entries} - {e.label for e in entries}
        if unknown:
            p.error(f"no entry named {sorted(unknown)}")
        entries = [e for e in entries if e.preset in args.only or e.label in args.only]
    jobs = [(k, s) for k, e in enumerate(entries) for s in range(args.seeds)]
    jobs.sort(key=lambda j: -estimated_cost(entries[j[0]], args))  # longest first: less idle
    docs = Path(args.docs)
    docs.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    results: dict[tuple[int, int], dict[str, Any]] = {}
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(run_entry, entries[k], args, s): (k, s) for k, s in jobs}
        for fut in as_completed(futures):
            k, s = futures[fut]
            r = results[k, s] = fut.result()
            status = r.get("error") or f"best {fmt_tp([r['best']['throughput_per_hour']])}/h"
            print(f"{entries[k].label} (seed {s}): {status}", flush=True)
            # The table after every run: a stopped suite keeps what it finished.
            text = report(args, entries, results, time.perf_counter() - started, len(jobs))
            docs.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
