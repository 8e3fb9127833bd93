"""Small statistics helpers for reports (mean and 95% confidence interval, per product)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from gantry_sb3.sim.backend import LineStats

# Two-sided 97.5% quantiles of Student's t for 1..30 degrees of freedom; beyond, the normal's.
_T975 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
    2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)  # fmt: skip


@dataclass(frozen=True)
class Summary:
    mean: float
    ci95: float  # half-width of the 95% confidence interval of the mean
    min: float
    max: float
    n: int

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    def __str__(self) -> str:
        return f"{self.mean:.1f} ± {self.ci95:.1f} (min {self.min:.1f}, max {self.max:.1f}, n={self.n})"


def summarize(values: Sequence[float]) -> Summary:
    """Mean, Student-t 95% CI half-width, min and max of ``values``."""
    n = len(values)
    if n == 0:
        raise ValueError("no values to summarize")
    mean = sum(values) / n
    if n == 1:
        return Summary(mean, 0.0, values[0], values[0], 1)
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
    return Summary(mean, t * math.sqrt(var / n), min(values), max(values), n)


def by_product(episodes: Sequence[LineStats], names: Sequence[str]) -> dict[str, dict[str, object]]:
    """Per product: throughput/h and finished parts (each a :class:`Summary` as a dict) and
    the mean arrivals per episode, over ``episodes`` of a line with these products."""
    out: dict[str, dict[str, object]] = {}
    for j, name in enumerate(names):
        out[name] = {
            "throughput_per_hour": summarize(
                [e.throughput_per_hour_by_product[j] for e in episodes]
            ).as_dict(),
            "finished": summarize([float(e.finished_by_product[j]) for e in episodes]).as_dict(),
            "arrived": sum(e.arrived_by_product[j] for e in episodes) / len(episodes),
        }
    return out
