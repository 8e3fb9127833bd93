"""What writing an event trace costs: the same episodes with and without ``--trace``.

Runs each line's episodes untraced and traced to a file (``record_episode``, as ``simulate
--trace`` does), alternating the two so that a busy machine slows both alike, and reports the
CPU time of each, their ratio (the issue's limit: 2x) and the trace's size. ``--cli`` also
times the whole ``gantry-sb3 simulate`` command (start-up included) with and without
``--trace``, on wall time.

    python benchmarks/bench_trace.py                       # exp2-restricted and three-loaders-4x2
    python benchmarks/bench_trace.py -p exp5-failures-restricted --hours 8 --rounds 3 --cli
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gantry_sb3.config.run import load_run_config
from gantry_sb3.sim import FifoController, HeuristicController, make_line, run_episode
from gantry_sb3.sim.trace import record_episode

CONTROLLERS = {"fifo": FifoController, "heuristic": HeuristicController}
LIMIT = 2.0


def bench_line(preset: str, args: argparse.Namespace, out: Path) -> dict:
    line = make_line(load_run_config(preset).line, args.seed)
    until = args.hours * 3600.0
    plain: list[float] = []
    traced: list[float] = []
    path = out / f"{preset}.jsonl"
    for r in range(args.rounds):
        seed = args.seed + r
        c0 = time.process_time()
        line.reset(seed)
        a = run_episode(line, CONTROLLERS[args.policy](), until)
        plain.append(time.process_time() - c0)
        c0 = time.process_time()
        b = record_episode(line, CONTROLLERS[args.policy](), until, path, seed)
        traced.append(time.process_time() - c0)
        if a != b:
            raise SystemExit(f"{preset}: the traced episode differs from the untraced one")
    return {
        "plain": statistics.median(plain),
        "traced": statistics.median(traced),
        "size": path.stat().st_size,
        "lines": sum(1 for _ in path.open()),
    }


def bench_cli(preset: str, args: argparse.Namespace, out: Path) -> tuple[float, float]:
    exe = Path(sys.executable).with_name("gantry-sb3")
    base = [str(exe), "simulate", "-p", preset, "--policy", args.policy, "--episodes", "1",
            "--hours", str(args.hours), "--seed", str(args.seed)]  # fmt: skip
    walls: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.rounds):
        for with_trace in (False, True):
            cmd = base + (["--trace", str(out / "cli.jsonl")] if with_trace else [])
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            walls[with_trace].append(time.perf_counter() - t0)
    return statistics.median(walls[False]), statistics.median(walls[True])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("-p", "--preset", action="append", help="line(s) (default: two)")
    p.add_argument("--policy", choices=list(CONTROLLERS), default="fifo")
    p.add_argument("--hours", type=float, default=2.0, help="simulated hours per episode (2)")
    p.add_argument("--rounds", type=int, default=5, help="episodes of each kind per line (5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cli", action="store_true", help="also time the simulate command itself")
    args = p.parse_args(argv)
    presets = args.preset or ["exp2-restricted", "three-loaders-4x2"]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"load {load:.2f} on {os.cpu_count()} CPUs; {args.policy}, {args.rounds} x {args.hours:g} h"
    )
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for preset in presets:
            r = bench_line(preset, args, out)
            ratio = r["traced"] / r["plain"]
            ok &= ratio <= LIMIT
            print(
                f"{preset:>28}: episode {r['plain']:.3f} s CPU untraced, {r['traced']:.3f} s "
                f"traced: {ratio:.2f}x; trace {r['size'] / 1e6:.1f} MB, {r['lines']:,} lines"
            )
            if args.cli:
                plain, traced = bench_cli(preset, args, out)
                print(
                    f"{'':>28}  simulate command {plain:.2f} s wall, with --trace {traced:.2f} s: "
                    f"{traced / plain:.2f}x"
                )
    print(f"limit {LIMIT:g}x on the episode's CPU time: {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
