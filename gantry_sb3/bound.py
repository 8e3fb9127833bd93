"""A computed upper bound on the throughput of a line.

Three resources limit how many workpieces can be finished in an episode of T seconds that
starts with an empty line. Each gives a count no controller can exceed; the bound is the least.

* Arrivals: one workpiece at t = 0 and then at most one per shortest arrival interval, so
  ``finished <= 1 + T / interval_min``.
* Machines of step k: every finished workpiece occupied one machine of step k for at least
  unload + shortest processing + load seconds (a failure only adds time), and m_k machines
  offer m_k * T machine-seconds: ``finished <= m_k * T / (unload + p_min + load)``.
* Loaders: every finished workpiece needs K+1 loads and K+1 unloads and must be carried the
  whole track, Conveyor_In to Conveyor_Out, each carry being at least one drive. With L loaders:
  ``finished <= L * T / ((K+1) (load + unload + overhead) + track length)``.
  Work areas sharpen this: transfer j (step j-1 to step j, Conveyor_In being step -1 and
  Conveyor_Out step K) can only be done by loaders whose area holds a station of both steps,
  and costs load + unload + overhead + the shortest drive between the two steps. For every set S
  of transfers, the loaders able to do any of them have |loaders(S)| * T seconds, so
  ``finished <= |loaders(S)| * T / sum_{j in S} cost_j``.

Empty drives, waiting and blocking are ignored, so the bound is not tight; it is a true bound.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

from gantry_sb3.sim.config import LineConfig


@dataclass(frozen=True)
class ThroughputBound:
    per_hour: float  # the bound, as throughput per hour over the episode length
    max_finished: float  # the bound as a count of finished workpieces in the episode
    episode_seconds: float
    limits: dict[str, float]  # each resource's bound, per hour
    binding: str  # which resource gives the bound

    def as_dict(self) -> dict[str, object]:
        return {
            "per_hour": self.per_hour,
            "max_finished": self.max_finished,
            "episode_seconds": self.episode_seconds,
            "binding": self.binding,
            "limits_per_hour": self.limits,
        }


def throughput_bound(config: LineConfig, episode_seconds: float = 7200.0) -> ThroughputBound:
    """Upper bound on finished workpieces (and per hour) in an episode of the given length."""
    T = float(episode_seconds)
    if T <= 0:
        raise ValueError("episode_seconds must be positive")
    counts: dict[str, float] = {}
    iv = config.arrival_interval
    iv_min = iv[0] if isinstance(iv, tuple) else iv
    counts["arrivals"] = 1.0 + T / iv_min

    p_min = [p - config.processing_spread for p in config.step_processing_times]
    handling = config.load_time + config.unload_time
    for k, (m, p) in enumerate(zip(config.machines, p_min, strict=True)):
        counts[f"machines of step {k + 1}"] = m * T / (handling + p)

    names = config.station_names
    steps = config.station_steps
    n = len(names)
    cum = [0.0]
    for t in config.segment_times:
        cum.append(cum[-1] + t)
    n_steps = config.steps
    loaders = len(config.loaders)
    per_piece = (n_steps + 1) * (handling + config.drive_overhead) + cum[-1]
    counts["loaders (handling and track)"] = loaders * T / per_piece

    # Stations of "step" j for transfers: -1 = Conveyor_In, K = Conveyor_Out.
    def stations_of(j: int) -> list[int]:
        if j < 0:
            return [0]
        if j >= n_steps:
            return [n - 1]
        return [s for s in range(n) if steps[s] == j]

    costs: list[float] = []
    able: list[set[int]] = []
    for j in range(n_steps + 1):
        src, dst = stations_of(j - 1), stations_of(j)
        who = set()
        shortest = float("inf")
        for i, (lo, hi) in enumerate(config.areas):
            for a in src:
                for b in dst:
                    if lo <= a <= hi and lo <= b <= hi:
                        who.add(i)
                        shortest = min(shortest, abs(cum[b] - cum[a]))
        costs.append(handling + config.drive_overhead + shortest)
        able.append(who)
    best_sets = float("inf")
    for r in range(1, n_steps + 2):
        for subset in combinations(range(n_steps + 1), r):
            who = set().union(*(able[j] for j in subset))
            if not who:  # no loader can do a transfer: nothing can ever be finished
                best_sets = 0.0
                continue
            best_sets = min(best_sets, len(who) * T / sum(costs[j] for j in subset))
    counts["loaders by work area"] = best_sets

    binding = min(counts, key=lambda k: counts[k])
    per_hour = {k: v * 3600.0 / T for k, v in counts.items()}
    return ThroughputBound(
        per_hour=per_hour[binding],
        max_finished=counts[binding],
        episode_seconds=T,
        limits=per_hour,
        binding=binding,
    )
