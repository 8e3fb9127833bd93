"""Speed and FIFO throughput of the line simulator.

Runs the FIFO controller on the study's 3x2 two-loader line (one process, one core) and
reports decisions per second (target: >= 200,000; measured on the process's CPU time, which
a busy machine distorts less than wall time, and on wall time), parts per hour, the machine it
ran on and its load. A deterministic line gives the same result in every episode; use
``--arrival-interval 8 12`` or ``--processing-spread 2`` to see the spread over episodes.

    python benchmarks/bench_sim.py                      # both layouts, 100 episodes of 2 h
    python benchmarks/bench_sim.py --layout restricted --episodes 20 --hours 8
    python benchmarks/bench_sim.py --arrival-interval 8 12 --processing-spread 2
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

from gantry_sb3.sim import (
    FailureConfig,
    FifoController,
    LineConfig,
    LoaderConfig,
    make_line,
    run_episode,
)

LAYOUTS = {
    # The study's exp. 2: loader 1 Conveyor_In..Station_D, loader 2 Station_C..Conveyor_Out.
    "restricted": (("Conveyor_In", "Station_D"), ("Station_C", "Conveyor_Out")),
    # The study's exp. 1: both loaders reach every work station.
    "all-stations": (("Conveyor_In", "Station_F"), ("Station_A", "Conveyor_Out")),
}


def make_config(layout: str, args: argparse.Namespace) -> LineConfig:
    kw: dict = {}
    if args.arrival_interval is not None:
        lo, hi = args.arrival_interval
        kw["arrival_interval"] = lo if lo == hi else (lo, hi)
    if args.processing_spread:
        kw["processing_spread"] = args.processing_spread
    if args.failures:
        kw["failures"] = FailureConfig(enabled=True)  # MTBF 270 s, MTTR 30 s, Erlang k = 2
    return LineConfig(
        steps=3,
        machines_per_step=2,
        loaders=[LoaderConfig(area=area) for area in LAYOUTS[layout]],
        **kw,
    )


def pin_to_one_core() -> str:
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity)"
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return f"pinned to CPU {cpu}"


def bench(layout: str, args: argparse.Namespace) -> dict:
    cfg = make_config(layout, args)
    line = make_line(cfg, args.seed)
    fifo = FifoController()
    until = args.hours * 3600.0
    throughputs: list[float] = []
    decisions = 0
    wall = cpu = 0.0
    for ep in range(args.episodes):
        line.reset(args.seed + ep)
        t0, c0 = time.perf_counter(), time.process_time()
        stats = run_episode(line, fifo, until)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        decisions += sum(sum(a.values()) for a in stats.actions)
        throughputs.append(stats.throughput_per_hour)
    return {
        "layout": layout,
        "decisions": decisions,
        "wall": wall,
        "cpu": cpu,
        "rate": decisions / wall,
        "cpu_rate": decisions / cpu,
        "tp": throughputs,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=100, help="episodes per layout (100)")
    p.add_argument("--hours", type=float, default=2.0, help="simulated hours per episode (2)")
    p.add_argument(
        "--layout", choices=[*LAYOUTS, "both"], default="both", help="work-area layout (both)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (0)")
    p.add_argument(
        "--arrival-interval",
        type=float,
        nargs=2,
        metavar=("LO", "HI"),
        help="uniform arrival interval [LO, HI] s instead of a fixed 10 s",
    )
    p.add_argument("--processing-spread", type=float, default=0.0, help="uniform +- spread (s)")
    p.add_argument("--failures", action="store_true", help="machine failures (exp. 5 values)")
    p.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    p.add_argument("--target", type=float, default=200_000.0, help="decisions/s to reach")
    args = p.parse_args(argv)

    pinned = "not pinned" if args.no_pin else pin_to_one_core()
    print(f"machine: {platform.processor() or platform.machine()} ({platform.machine()}), {pinned}")
    print(
        f"python:  {platform.python_implementation()} {sys.version.split()[0]} on {platform.system()}"
    )
    if hasattr(os, "getloadavg"):
        load = os.getloadavg()[0]
        cores = os.cpu_count() or 1
        note = "  (busy machine: wall-time figures are pessimistic)" if load > cores - 0.5 else ""
        print(f"load:    {load:.2f} on {cores} CPUs{note}")
    variant = []
    if args.arrival_interval is not None:
        variant.append(f"arrival_interval={args.arrival_interval}")
    if args.processing_spread:
        variant.append(f"processing_spread={args.processing_spread}")
    if args.failures:
        variant.append("failures")
    print(
        f"line:    3x2, two loaders, FIFO, {args.episodes} episodes x {args.hours:g} h"
        + (f", {', '.join(variant)}" if variant else ", deterministic")
    )
    layouts = list(LAYOUTS) if args.layout == "both" else [args.layout]
    ok = True
    for layout in layouts:
        r = bench(layout, args)
        tp = r["tp"]
        sd = statistics.stdev(tp) if len(tp) > 1 else 0.0
        print(
            f"{layout:>12}: {r['cpu_rate']:>9,.0f} decisions/s of CPU time, "
            f"{r['rate']:,.0f} of wall time ({r['decisions']:,} decisions, wall {r['wall']:.2f} s, "
            f"CPU {r['cpu']:.2f} s)\n{'':>14}throughput {statistics.mean(tp):.2f} parts/h "
            f"(sd {sd:.2f}, min {min(tp):.2f}, max {max(tp):.2f})"
        )
        ok &= r["cpu_rate"] >= args.target
    print(f"target {args.target:,.0f} decisions/s (CPU time): {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
