"""Learned control against the rules on a family of generated lines and every multi-agent preset.

Issue 12's benchmark. Each entry (a generated line or a preset) trains at its default budget
with 3 seeds (``gantry-sb3 train``), then validates best and final (``gantry-sb3 evaluate``,
greedy with masks) next to FIFO, the heuristic and the bound, on the same validation seeds.
The table reports, per entry, the mean over the seeds, the worst seed and the share of seeds
whose validated best beats the better rule; the summary checks the issue's targets.

    python benchmarks/bench_lines.py                       # everything: many hours on 2 cores
    python benchmarks/bench_lines.py --only generated      # the generated lines only
    python benchmarks/bench_lines.py --only g3-stoch-fail exp2-restricted --seeds 1
    python benchmarks/bench_lines.py --agent n_steps=3     # an ablation, own --out
    python benchmarks/bench_lines.py --learner study       # the study's DQN

Every entry trains the default learner, the guided one (``agent.defaults: guided``, on the
presets too, which pin the study's), with its guard applied after training to a copy of the
run (``--guard``, on with it), so that the table holds the models before and after the guard;
``--agent``, ``--env`` and ``--training`` lay key=value overrides over it.

The generated lines are drawn by ``gantry_sb3.sim.generator`` from fixed seeds with pinned
features (3- and 4-loader lines, stochastic ones, ones with failures, overlapping areas); they
were chosen before any learning result was seen, and nothing is tuned to them. Results are
cached per entry and seed like ``suite.py`` (same settings: reused), and the table is rewritten
after every run, so a stopped benchmark keeps what it finished.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import shutil
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
import suite

from gantry_sb3.config.files import load_preset, preset_names, validate_section
from gantry_sb3.config.line import LineConfig
from gantry_sb3.config.run import GUIDED_AGENT, GUIDED_RULE_HINT
from gantry_sb3.sim.ceiling import expected_ceiling
from gantry_sb3.sim.generator import describe, generate_line, line_file_mapping

# name: (generator seed, pinned features). Seeds 9101.. were picked once, before training.
GENERATED: dict[str, tuple[int, dict[str, Any]]] = {
    "g2-det-disjoint": (9101, dict(loaders=2, stochastic=False, failures=False, overlap=False)),
    "g2-stoch-overlap": (9102, dict(loaders=2, stochastic=True, failures=False, overlap=True)),
    "g2-stoch-fail": (9103, dict(loaders=2, stochastic=True, failures=True)),
    "g3-det-overlap": (9104, dict(loaders=3, stochastic=False, failures=False, overlap=True)),
    "g3-stoch-fail": (9105, dict(loaders=3, stochastic=True, failures=True)),
    "g3-stoch-overhead": (9106, dict(loaders=3, stochastic=True, drive_overhead=True)),
    "g4-det-disjoint": (9107, dict(loaders=4, stochastic=False, overlap=False)),
    "g4-stoch-fail": (9108, dict(loaders=4, stochastic=True, failures=True)),
}


def multi_agent_presets() -> list[str]:
    """Presets with more than one loader that train one model per loader."""
    out = []
    for name in preset_names():
        data = load_preset(name)
        if (data.get("training") or {}).get("sarl"):
            continue
        if len((data.get("line") or {}).get("loaders", [None, None])) > 1:
            out.append(name)
    return out


def write_generated(out: Path) -> dict[str, Path]:
    """The generated lines as config files (line section only: the defaults train them)."""
    folder = out / "lines"
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, (seed, pinned) in GENERATED.items():
        config = generate_line(seed, **pinned)
        text = yaml.safe_dump(
            line_file_mapping(config, f"{name}: {describe(config)} (generator seed {seed})"),
            sort_keys=False,
        )
        path = folder / f"{name}.yaml"
        if not path.is_file() or path.read_text() != text:
            path.write_text(text)
        paths[name] = path
    return paths


def learner_overrides(learner: str) -> dict[str, dict[str, Any]]:
    """The config values that train ``learner`` on every entry, the presets included.

    guided: the guided defaults, with the guard off in training (the benchmark guards a copy of
    each run, to report the models before and after); study: the study's DQN."""
    if learner == "study":
        return {"agent": {"defaults": "study"}}
    return {
        "agent": {**GUIDED_AGENT, "rule_guard": False},
        "env": {"rule_hint": list(GUIDED_RULE_HINT)},
    }


def parse_overrides(items: list[str], section: str) -> dict[str, dict[str, Any]]:
    """``key=value`` pairs (values parsed as YAML) as a config section override."""
    values: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"error: --{section} takes key=value, got {item!r}")
        values[key] = yaml.safe_load(raw)
    return {section: values} if values else {}


def validations(run: Path) -> list[tuple[int, float]]:
    """(episode, validated throughput) of a run, from its TensorBoard log."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    points: dict[int, float] = {}
    for folder in sorted((run / "tensorboard").glob("line*")):
        acc = EventAccumulator(str(folder))
        acc.Reload()
        if "line/validated_throughput_per_hour" in acc.Tags()["scalars"]:
            for ev in acc.Scalars("line/validated_throughput_per_hour"):
                points[ev.step] = ev.value
    return sorted(points.items())


def rule_on_validation(run: Path) -> float:
    """The better rule's throughput on the run's own validation episodes (its seeds, length)."""
    from gantry_sb3.config.run import load_run_config
    from gantry_sb3.learning.evaluation import run_episodes
    from gantry_sb3.learning.trainer import VALIDATION_SEED
    from gantry_sb3.wrappers.advice import GUIDE_RULES

    cfg = load_run_config(config=run / "config.yaml")
    t = cfg.training
    return max(
        run_episodes(
            cfg.line,
            rule(),
            t.validation_episodes,
            t.validation_minutes / 60.0,
            VALIDATION_SEED,
            deterministic=True,
        ).throughput_per_hour.mean
        for rule in GUIDE_RULES.values()
    )


def episodes_to_rule(run: Path) -> str:
    """The first episode whose validation reached the better rule on the same episodes
    ('never', or 'n/a' when the run's config or log cannot be read)."""
    try:
        target = rule_on_validation(run)
        # TensorBoard keeps float32: 65.666664 is the 65.666667 of three episodes
        first = next((e for e, v in validations(run) if v >= target - 1e-3), None)
    except (OSError, ValueError, KeyError):
        return "n/a"
    return "never" if first is None else str(first)


def guarded(r: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """The run's result with its models guarded (``gantry-sb3 guard`` on a copy of the run,
    ``<run>-guarded``) and evaluated as the run's were; cached there in ``guarded.json``."""
    run = Path(r["run"])
    out = run.with_name(run.name + "-guarded")
    cache = out / "guarded.json"
    fresh = cache.is_file() and not _trained_since(run, cache)
    evals: dict[str, Any] | None = json.loads(cache.read_text()) if fresh else None
    if evals is None or _before_confirmation(evals["guard"]):
        shutil.rmtree(out, ignore_errors=True)
        shutil.copytree(run, out, ignore=shutil.ignore_patterns("checkpoint", "tensorboard"))
        g = subprocess.run(suite.cli("guard", str(out)), capture_output=True, text=True)
        if g.returncode != 0:
            return {**r, "error": f"guard failed: {g.stderr.strip()}"}
        evals = {"guard": json.loads((out / "guard.json").read_text())}
        for which in ("best", "final"):
            ev = subprocess.run(
                suite.cli("evaluate", str(out), "--model", which, "--episodes", str(args.val_episodes), "--hours", str(args.val_hours), "--json"),
                capture_output=True, text=True,
            )  # fmt: skip
            if ev.returncode != 0:
                return {**r, "error": f"evaluate guarded {which} failed: {ev.stderr.strip()}"}
            evals[which] = json.loads(ev.stdout)
        cache.write_text(json.dumps(evals, indent=1))
    return {**r, **evals, "run": r["run"]}


def _trained_since(run: Path, cache: Path) -> bool:
    """Whether a model of ``run`` was saved after ``cache`` was written: the run was trained
    again (same name, other settings) and its guarded copy is of the models before."""
    written = cache.stat().st_mtime
    return any(z.stat().st_mtime > written for z in run.glob("agent_*/*.zip"))


def _before_confirmation(guard: dict[str, Any]) -> bool:
    """Whether a cached guard was calibrated before the winner was confirmed on held-out
    episodes and would now be tried again: it deviates from the rule and records no
    confirmation (where the rule won, the guard is as it would be today)."""
    return any(c["quantile"] is not None and "confirmed" not in c for c in guard.values())


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def entry_summary(runs: list[dict[str, Any]]) -> dict[str, Any] | None:
    done = [r for r in runs if "error" not in r]
    if not done:
        return None
    best = [r["best"]["throughput_per_hour"]["mean"] for r in done]
    final = [r["final"]["throughput_per_hour"]["mean"] for r in done]
    b0 = done[0]["best"]
    fifo = b0["fifo_throughput_per_hour"]["mean"]
    heuristic = b0["heuristic_throughput_per_hour"]["mean"]
    rule = max(fifo, heuristic)
    return {
        "seeds": len(done),
        "best": _mean(best),
        "worst": min(best),
        "spread": statistics.pstdev(best) if len(best) > 1 else 0.0,
        "final": _mean(final),
        "worst_final": min(final),
        "fifo": fifo,
        "heuristic": heuristic,
        "rule": rule,
        "bound": b0["upper_bound_per_hour"],
        "vs_rule": 100.0 * (_mean(best) / rule - 1.0) if rule > 0 else float("nan"),
        "beat": sum(b > rule for b in best),
        "final_of_best": min(f / b for f, b in zip(final, best, strict=True) if b > 0)
        if any(b > 0 for b in best)
        else float("nan"),
        "wall": _mean([r["train_wall"] for r in done]),
        "to_rule": [episodes_to_rule(Path(r["run"])) for r in done],
        "guard": [_guard_choice(r["guard"]["best"]) for r in done if "guard" in r],
    }


def _guard_choice(c: dict[str, Any]) -> str:
    """What a guard calibration chose: 'rule' (with the winner the held-out episodes did not
    confirm), or the quantile and its deviation share."""
    if c["quantile"] is None:
        unconfirmed = [k for k in c.get("confirmed", {}) if k != "rule"]
        return f"rule ({unconfirmed[0]} unconfirmed)" if unconfirmed else "rule"
    levels = c.get("quantiles") or [c["quantile"]]
    if len(set(levels)) > 1:  # per loader
        return "/".join("rule" if q is None else f"q{q:g}" for q in levels)
    return f"q{c['quantile']:g} ({100 * max(c['deviation_share']):.0f}% off the rule)"


def ceilings(entries: list[suite.Entry], args: argparse.Namespace) -> dict[str, float]:
    """Each entry's expected ceiling (gantry_sb3.sim.ceiling) over the validation episodes."""
    out = {}
    for e in entries:
        data, _budget = suite.entry_config(e, args)
        line = validate_section(LineConfig, data, "line", e.label)
        out[e.label] = expected_ceiling(line, args.val_hours * 3600.0).limit_per_hour
    return out


def table(
    entries: list[suite.Entry],
    results: dict[tuple[int, int], dict[str, Any]],
    seeds: int,
    ceiling: dict[str, float],
) -> str:
    head = (
        "| line | what | seeds | learned best /h: mean (worst) | final /h: mean (worst) | FIFO /h "
        "| heuristic /h | vs best rule | seeds beating it | final ÷ best (worst seed) | bound /h "
        "| expected ceiling /h (room over the best rule) "
        "| train wall /run | validation reaches the rule at episode | guard on best (per seed) |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    summaries = {}
    for k, e in enumerate(entries):
        runs = [results[k, s] for s in range(seeds) if (k, s) in results]
        sm = entry_summary(runs)
        if sm is None:
            failed = [r for r in runs if "error" in r]
            why = f"failed: {failed[0]['error']}" if failed else "not run yet"
            rows.append(f"| {e.label} | {e.study} | 0 | {why} | | | | | | | | | | | |")
            continue
        sm["room"] = 100.0 * (ceiling[e.label] / sm["rule"] - 1.0) if sm["rule"] > 0 else math.nan
        summaries[e.label] = sm
        rows.append(
            f"| {e.label} | {e.study} | {sm['seeds']} | {sm['best']:.1f} ({sm['worst']:.1f}) "
            f"| {sm['final']:.1f} ({sm['worst_final']:.1f}) | {sm['fifo']:.1f} | {sm['heuristic']:.1f} "
            f"| {sm['vs_rule']:+.1f}% | {sm['beat']} of {sm['seeds']} | {sm['final_of_best']:.3f} "
            f"| {sm['bound']:.1f} | {ceiling[e.label]:.1f} ({sm['room']:+.1f}%) | {sm['wall']:.0f} s "
            f"| {', '.join(sm['to_rule'])} | {', '.join(sm['guard']) or 'off'} |"
        )
    return head + "\n".join(rows) + "\n\n" + targets(entries, summaries)


def targets(entries: list[suite.Entry], sm: dict[str, dict[str, Any]]) -> str:
    """Issue 12's targets, checked on what has finished (never on what has not)."""
    if not sm:
        return "No entry has finished yet.\n"
    gen = [e.label for e in entries if e.kind == "generated" and e.label in sm]
    below = [k for k, v in sm.items() if v["best"] < 0.995 * v["rule"]]
    low_seed = [k for k, v in sm.items() if v["worst"] < 0.95 * v["fifo"]]
    collapse = [k for k, v in sm.items() if v["final_of_best"] < 0.98]
    lines = [
        "- Mean validated best ≥ best rule − 0.5%: "
        + ("met on all finished entries" if not below else f"missed on {', '.join(below)}"),
        "- No seed below FIFO − 5%: "
        + ("met" if not low_seed else f"missed on {', '.join(low_seed)}"),
        "- Final ≥ 98% of best on every seed: "
        + ("met" if not collapse else f"missed on {', '.join(collapse)}"),
    ]
    if gen:
        avg = _mean([sm[g]["vs_rule"] for g in gen])
        lines.append(
            f"- Generated lines, mean gain over the best rule: {avg:+.1f}% over {len(gen)} "
            f"line(s) (target +3%); the room the expected ceiling leaves over the best rule: "
            f"{_mean([sm[g]['room'] for g in gen]):+.1f}% on average, the most any controller "
            "could gain there (a negative room: the rule's sample mean is above the ceiling by chance)"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument(
        "--skip-seeds",
        type=int,
        default=0,
        help="train only the seeds from this one on (another process runs the first ones; "
        "--report renders them all)",
    )
    p.add_argument("--val-episodes", type=int, default=50)
    p.add_argument("--val-hours", type=float, default=2.0)
    p.add_argument("--budget", type=float, default=1.0, help="fraction of the default episodes")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--only", nargs="*", help="entry names, or 'generated' / 'presets'")
    p.add_argument(
        "--extra", nargs="*", default=[], help="more presets to run (e.g. sarl-1-loader)"
    )
    p.add_argument(
        "--learner",
        choices=["guided", "study"],
        default="guided",
        help="guided: the default learner, on every entry (the presets pin the study's); "
        "study: the study's DQN",
    )
    p.add_argument("--agent", nargs="*", default=[], help="agent overrides key=value (ablations)")
    p.add_argument("--env", nargs="*", default=[], help="env overrides key=value (ablations)")
    p.add_argument(
        "--training", nargs="*", default=[], help="training overrides key=value (ablations)"
    )
    p.add_argument("--fresh", action="store_true")
    p.add_argument(
        "--guard",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="judge each run's models after `gantry-sb3 guard` (calibrated on a copy of the run); "
        "default: on for the guided learner",
    )
    p.add_argument(
        "--report", action="store_true", help="write the table of the finished runs; train none"
    )
    p.add_argument("--out", default="runs/lines")
    p.add_argument("--docs", default="docs/results-lines.md")
    args = p.parse_args()
    if args.seeds < 1 or args.jobs < 1 or args.val_episodes < 1 or args.budget <= 0:
        p.error("--seeds, --jobs and --val-episodes at least 1, --budget > 0")
    args.max_episodes = 0  # suite.entry_config: no cap
    if args.guard is None:
        args.guard = args.learner == "guided"
    unknown = sorted(set(args.extra) - set(preset_names()))
    if unknown:
        p.error(f"--extra: no preset named {', '.join(unknown)}")
    out = Path(args.out)
    overrides = learner_overrides(args.learner)
    for section, items in (("agent", args.agent), ("env", args.env), ("training", args.training)):
        overrides = suite.merged(overrides, parse_overrides(items, section))
    lines = write_generated(out)
    entries = [
        suite.Entry(name, str(path), "generated", overrides, study=describe_file(path))
        for name, path in lines.items()
    ] + [
        suite.Entry(name, name, "preset", overrides, study="preset")
        for name in [*multi_agent_presets(), *args.extra]
    ]
    if args.only:
        keep = set(args.only)
        entries = [
            e
            for e in entries
            if e.label in keep
            or ("generated" in keep and e.kind == "generated")
            or ("presets" in keep and e.kind == "preset")
        ]
        if not entries:
            p.error(f"no entry named {sorted(keep)}")
    jobs = [(k, s) for s in range(args.seeds) for k in range(len(entries))]  # seed 0 of all first
    if not args.report:
        jobs = [(k, s) for k, s in jobs if s >= args.skip_seeds]
    limits = ceilings(entries, args)
    docs = Path(args.docs)
    docs.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    results: dict[tuple[int, int], dict[str, Any]] = {}
    cmd = "python benchmarks/bench_lines.py " + shlex.join(sys.argv[1:])

    def write() -> str:
        load = os.getloadavg()[0]
        text = (
            "# Learned control against the rules: generated lines and presets\n\n"
            f"Produced by `{cmd}` on {time.strftime('%Y-%m-%d')}: {len(results)} of {len(jobs)} "
            f"runs done, {(time.perf_counter() - started) / 60:.1f} min wall with {args.jobs} "
            f"jobs, {platform.machine()} ({os.cpu_count()} cores), 1-min load {load:.1f} at the "
            f"last write. Overrides: {json.dumps(overrides) if overrides else 'none (defaults)'}. "
            f"Validation: {args.val_episodes} greedy masked episodes of {args.val_hours:g} h "
            "(seeds 10000...), the same seeds for FIFO and the heuristic; 'vs best rule' is the "
            "mean validated best over the seeds against the better of FIFO and the heuristic."
            + (
                " Guarded: every figure is of the models after `gantry-sb3 guard` (the rule "
                "guard calibrated on 4 x the validation episodes)."
                if args.guard
                else ""
            )
            + "\n\n"
            + table(entries, results, args.seeds, limits)
        )
        docs.write_text(text)
        return text

    if args.report:
        for k, s in jobs:
            cached = suite.cached_result(entries[k], args, s)
            if cached is not None:
                # The run directory as seen from here (it was recorded relative to its cwd)
                cached["run"] = str(Path(args.out) / Path(cached["run"]).name)
                results[k, s] = guarded(cached, args) if args.guard else cached
        print(write())
        return
    text = write()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(suite.run_entry, entries[k], args, s): (k, s) for k, s in jobs}
        for fut in as_completed(futures):
            k, s = futures[fut]
            r = fut.result()
            if args.guard and "error" not in r:
                r = guarded(r, args)
            results[k, s] = r
            status = r.get("error") or f"best {r['best']['throughput_per_hour']['mean']:.1f}/h"
            print(f"{entries[k].label} (seed {s}): {status}", flush=True)
            text = write()
    print(text)


def describe_file(path: Path) -> str:
    text = yaml.safe_load(path.read_text()).get("description", "")
    return text.split(": ", 1)[-1].split(" (generator", 1)[0]


if __name__ == "__main__":
    main()
