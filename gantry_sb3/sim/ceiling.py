"""The expected ceiling: the most parts any controller can finish *on average* in an episode.

:func:`~gantry_sb3.sim.bound.throughput_bound` holds in every episode, so it must take the
arrivals at their shortest interval and leave failures out. On a stochastic line, or one with
failures, that is far above what the arrival stream and the scrap allow on average. Two things
no controller changes bound the mean:

* **arrivals**: Conveyor_In releases the first workpiece at t = 0 and the next ones at i.i.d.
  intervals X (a pause while Conveyor_In is full only delays them). A part finished by T
  arrived by T − F, where F is the bound's start-up (the fastest route from Conveyor_In to
  Conveyor_Out). By Lorden's inequality the expected number of arrivals in [0, t] is at most
  t / E[X] + E[X²] / E[X]² (for a fixed interval X it is exactly ⌊t / X⌋ + 1).
* **scrap**: a machine's time to failure is exponential (MTBF) and runs only while it
  processes, so each processing of duration P fails, and its workpiece is scrapped, with
  probability 1 − exp(−P / MTBF), whatever happened before. A part of product p survives its
  route with probability S_p = Π over its steps of E[exp(−P_k / MTBF)], P_k uniform in
  [t_k − spread, t_k + spread]; it does not depend on the controller.

So E[finished] ≤ Σ_p S_p · E[arrivals of p by T − F]: the shares of the seeded mix, or the
cycle's counts plus one cycle for a ``product_sequence``. It is a bound on the mean over
episodes, not on each one: a finite sample of episodes can exceed it by chance (by about its
standard error). The limit to compare a controller's mean with is the lower of this and the
sure bound (:attr:`ExpectedCeiling.limit_per_hour`). The scrap term is the built-in line's
failure model; an external simulator that fails machines otherwise (by calendar time, say) is
not covered by it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.bound import ThroughputBound, throughput_bound


@dataclass(frozen=True)
class ExpectedCeiling:
    """Upper bounds on the mean parts finished per episode, and what they are made of."""

    per_hour: float  # arrivals x survival: no controller's mean throughput can exceed it
    expected_finished: float  # the same, as parts per episode
    expected_arrivals: float  # upper bound on the mean arrivals in time to be finished
    survival: float  # share of the arrivals that no failure scraps (mix-weighted)
    sure_bound_per_hour: float  # throughput_bound's (every episode)
    episode_seconds: float

    @property
    def limit_per_hour(self) -> float:
        """The lower of the two: the most a controller's mean can reach (up to chance)."""
        return min(self.per_hour, self.sure_bound_per_hour)

    @property
    def binding(self) -> str:
        return "arrivals and scrap" if self.per_hour < self.sure_bound_per_hour else "sure bound"

    def as_dict(self) -> dict[str, object]:
        return {
            "per_hour": self.per_hour,
            "limit_per_hour": self.limit_per_hour,
            "binding": self.binding,
            "expected_finished": self.expected_finished,
            "expected_arrivals": self.expected_arrivals,
            "survival": self.survival,
            "sure_bound_per_hour": self.sure_bound_per_hour,
            "episode_seconds": self.episode_seconds,
        }


def processing_survival(t: float, spread: float, mtbf: float) -> float:
    """E[exp(−P / MTBF)] for P uniform in [t − spread, t + spread]: a processing's chance not to fail."""
    if not math.isfinite(mtbf):
        return 1.0
    if spread <= 0.0:
        return math.exp(-t / mtbf)
    # The mean of exp(-P/M) over the interval, in closed form (expm1 keeps small spreads exact)
    return (
        math.exp(-(t - spread) / mtbf) * -math.expm1(-2.0 * spread / mtbf) * mtbf / (2.0 * spread)
    )


def expected_arrivals(seconds: float, interval: float | tuple[float, float]) -> float:
    """Upper bound on the mean arrivals in [0, seconds], the first at 0 (Lorden's inequality)."""
    if seconds < 0.0:
        return 0.0
    lo, hi = interval if isinstance(interval, tuple) else (interval, interval)
    mean = (lo + hi) / 2.0
    second_moment = (lo * lo + lo * hi + hi * hi) / 3.0  # E[X^2] of the uniform interval
    if lo == hi:
        return math.floor(seconds / mean) + 1.0  # fixed interval: exact
    return seconds / mean + second_moment / mean**2


def expected_ceiling(
    config: LineConfig, episode_seconds: float = 7200.0, bound: ThroughputBound | None = None
) -> ExpectedCeiling:
    """Upper bound on the mean parts finished per episode of the given length (module docstring).

    ``bound``: the line's :func:`throughput_bound` for the same episode length, where the
    caller has it already (it is a linear programme; computed here otherwise).
    """
    if bound is None:
        sure = throughput_bound(config, episode_seconds)  # also checks episode_seconds
    elif bound.episode_seconds != float(episode_seconds):
        raise ValueError(
            f"bound is for episodes of {bound.episode_seconds} s, not {episode_seconds} s"
        )
    else:
        sure = bound
    T = float(episode_seconds)
    arrivals = expected_arrivals(T - sure.first_delivery_seconds, config.arrival_interval)
    mtbf = config.failures.mtbf if config.failures.enabled else math.inf
    spread = config.processing_spread
    survive = [
        math.prod(processing_survival(t, spread, mtbf) for t in times if t > 0.0)
        for times in config.product_processing_times
    ]
    cycle = config.product_cycle
    if cycle is None:
        shares = config.product_shares or [1.0]
        total = sum(shares)
        weights = [s / total for s in shares]
        finished = arrivals * sum(w * s for w, s in zip(weights, survive, strict=True))
    else:
        # At most ceil(n / L) cycles in n arrivals: count each product's place in one more cycle
        per_cycle = [cycle.count(p) for p in range(len(survive))]
        cycles = arrivals / len(cycle) + 1.0
        finished = min(
            arrivals, cycles * sum(c * s for c, s in zip(per_cycle, survive, strict=True))
        )
    survival = finished / arrivals if arrivals > 0 else 1.0
    return ExpectedCeiling(
        per_hour=finished * 3600.0 / T,
        expected_finished=finished,
        expected_arrivals=arrivals,
        survival=survival,
        sure_bound_per_hour=sure.per_hour,
        episode_seconds=T,
    )
