"""A seeded family of valid, runnable production lines.

``generate_line(seed)`` draws one :class:`~gantry_sb3.config.line.LineConfig`; the same seed
always gives the same line. Keyword options pin a feature, so a benchmark can ask for "a
3-loader stochastic line with failures" (``generate_line(7, loaders=3, stochastic=True,
failures=True)``); unpinned features are drawn. ``line_family(n, seed)`` gives n lines.

What is drawn (ranges in :data:`RANGES`):
  * 1-4 loaders, 2-5 work steps of 1-3 machines each (drawn per step, so they differ).
  * Segment travel times, load and unload times, processing times per step; a step's
    processing time grows with its machine count, as a plant would balance it.
  * Work areas. Every loader owns a contiguous run of transfers (Conveyor_In -> step 1, step 1
    -> step 2, ..., last step -> Conveyor_Out), so every loader has work. *Disjoint* areas:
    neighbours share only the machines of the step where one hands over to the other (every
    transfer has exactly one loader, as in exp2-restricted). *Overlapping* areas: some
    neighbours also reach into each other's transfers, so the work can be split (as in exp1).
  * Fixed or uniform arrival intervals, fixed or uniform processing times, failures on or off,
    a drive overhead or none.
  * The arrival interval is set from a rough capacity estimate of the line (machines and
    loaders) times an arrival load in [0.6, 1.15]: the line is neither starved absurdly nor
    flooded. ``arrival_load=3`` floods it on purpose (arrivals three times faster).
  * Optionally (off by default, so the family is unchanged): ``products=N`` product types
    with routes that skip steps a loader can carry past, their own processing times, a seeded
    mix or a cyclic release, and some steps' machines dedicated to some products;
    ``kinematics=True`` a motion model (positions from the segment times, speed and ramps
    drawn). Both come from a stream of their own, so the rest of the line is the same.

Only the simulator's config and numpy are used here (no Gymnasium, no SB3).
"""

from __future__ import annotations

import math
from itertools import combinations, pairwise
from typing import Any

import numpy as np
from pydantic import ValidationError

from gantry_sb3.config.line import (
    FailureConfig,
    KinematicsConfig,
    LineConfig,
    LoaderConfig,
    ProductConfig,
    station_letter,
)

MAX_LOADERS = 4
STEP_RANGE = (2, 5)
MACHINE_RANGE = (1, 3)
MIN_STATIONS_PER_LOADER = 3.5  # drawn lines with 3 or 4 loaders get at least this many

#: Ranges the generator draws from (seconds unless said otherwise).
RANGES: dict[str, tuple[float, float]] = {
    "segment_scale": (0.5, 2.0),  # per line; each segment is scale * U(0.5, 2.0)
    "segment_factor": (0.5, 2.0),
    "load_time": (0.5, 6.0),
    "unload_time": (0.5, 6.0),
    "processing_per_machine": (4.0, 25.0),  # a step's processing time is m_k times this
    "processing_spread": (0.1, 0.5),  # fraction of the shortest processing time
    "arrival_load": (0.6, 1.15),  # arrival rate / estimated capacity
    "arrival_spread": (0.2, 0.6),  # uniform interval [c (1 - w), c (1 + w)]
    "mtbf_pieces": (8.0, 40.0),  # MTBF in units of the longest processing time
    "mttr": (10.0, 60.0),
    "drive_overhead": (0.1, 1.0),
}


def family_member_seed(seed: int, k: int) -> int:
    """Seed of the k-th line of ``line_family(n, seed)`` (the same for every n > k)."""
    return int(np.random.SeedSequence([_check_seed(seed), k]).generate_state(1)[0])


def line_family(n: int, seed: int, **constraints: Any) -> list[LineConfig]:
    """n lines; line k is ``generate_line(family_member_seed(seed, k), **constraints)``."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    return [generate_line(family_member_seed(seed, k), **constraints) for k in range(n)]


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _pick_bool(rng: np.random.Generator, pinned: bool | None, p: float = 0.5) -> bool:
    drawn = bool(rng.random() < p)  # always drawn, so pinning one feature keeps the others
    return drawn if pinned is None else bool(pinned)


def _uniform(rng: np.random.Generator, key: str, digits: int = 2) -> float:
    lo, hi = RANGES[key]
    return round(float(rng.uniform(lo, hi)), digits)


def generate_line(
    seed: int,
    *,
    loaders: int | None = None,
    steps: int | None = None,
    machines: list[int] | None = None,
    stochastic: bool | None = None,
    stochastic_arrivals: bool | None = None,
    stochastic_processing: bool | None = None,
    failures: bool | None = None,
    overlap: bool | None = None,
    drive_overhead: bool | None = None,
    arrival_load: float | None = None,
    products: int = 0,
    kinematics: bool = False,
) -> LineConfig:
    """One valid line config drawn from ``seed``; keyword options pin features.

    ``stochastic`` pins both arrivals and processing (the two specific options override it);
    ``overlap`` False means disjoint work areas (see the module docstring); ``arrival_load`` is
    the arrival rate over the estimated capacity (above 1 floods the line); ``products`` the
    number of product types (0: none, else 2-4); ``kinematics`` accelerating drives. Raises
    ValueError for options no line can satisfy (e.g. 4 loaders on 2 steps: a loader needs a
    transfer).
    """
    if products and not 2 <= products <= 4:
        raise ValueError(f"products must be 0 or 2..4, got {products}")
    rng = np.random.default_rng(_check_seed(seed))

    # ---- shape: steps, machines, loaders -------------------------------------------------
    if loaders is not None and not 1 <= loaders <= MAX_LOADERS:
        raise ValueError(f"loaders must be 1..{MAX_LOADERS}, got {loaders}")
    if machines is not None:
        if steps is not None and len(machines) != steps:
            raise ValueError(f"machines: {len(machines)} entries for {steps} steps")
        steps = len(machines)
    if steps is not None and not STEP_RANGE[0] <= steps <= STEP_RANGE[1]:
        raise ValueError(f"steps must be {STEP_RANGE[0]}..{STEP_RANGE[1]}, got {steps}")
    if machines is not None and not all(
        MACHINE_RANGE[0] <= m <= MACHINE_RANGE[1] for m in machines
    ):
        raise ValueError(f"machines per step must be {MACHINE_RANGE[0]}..{MACHINE_RANGE[1]}")
    # An unpinned loader count fits the other pins: a neighbour for overlap, a transfer each.
    most = MAX_LOADERS if steps is None else min(MAX_LOADERS, steps + 1)
    n_loaders_drawn = int(rng.integers(2 if overlap else 1, most + 1))
    n_loaders = loaders if loaders is not None else n_loaders_drawn
    # Each loader owns at least one of the steps + 1 transfers.
    min_steps = max(STEP_RANGE[0], n_loaders - 1)
    if steps is not None and steps < min_steps:
        raise ValueError(
            f"{n_loaders} loaders need at least {n_loaders - 1} work steps (one transfer each)"
        )
    # Drawn lines give 3 and 4 loaders more steps and machines: a loader owning a single
    # transfer, on a crowded track, is where FIFO and the heuristic deadlock (see
    # _transfer_cuts); pinned shapes are taken as asked.
    drawn_min = min_steps if n_loaders <= 2 else max(min_steps, 2 * n_loaders - 3)
    steps_drawn = int(rng.integers(drawn_min, STEP_RANGE[1] + 1))
    n_steps = steps if steps is not None else steps_drawn
    machines_drawn = [int(m) for m in rng.integers(MACHINE_RANGE[0], MACHINE_RANGE[1] + 1, 5)]
    m_per_step = list(machines) if machines is not None else machines_drawn[:n_steps]
    if machines is None and n_loaders >= 3:
        bump_order = [int(k) for k in rng.permutation(5) if k < n_steps]
        while sum(m_per_step) + 2 < MIN_STATIONS_PER_LOADER * n_loaders:
            growable = [k for k in bump_order if m_per_step[k] < MACHINE_RANGE[1]]
            if not growable:
                break
            m_per_step[growable[0]] += 1
            bump_order.remove(growable[0])
            bump_order.append(growable[0])
    if overlap and n_loaders == 1:
        raise ValueError("overlap needs at least 2 loaders (one loader has no neighbour)")

    cuts = _transfer_cuts(rng, m_per_step, n_loaders, pinned=machines is not None)

    # ---- times -----------------------------------------------------------------------------
    n_stations = sum(m_per_step) + 2
    scale = _uniform(rng, "segment_scale")
    flo, fhi = RANGES["segment_factor"]
    travel = [round(scale * float(f), 2) for f in rng.uniform(flo, fhi, n_stations - 1)]
    travel = [max(t, 0.05) for t in travel]
    load_time = _uniform(rng, "load_time", 1)
    unload_time = _uniform(rng, "unload_time", 1)
    plo, phi = RANGES["processing_per_machine"]
    per_machine = rng.uniform(plo, phi, 5)[:n_steps]
    processing = [round(float(m * p), 1) for m, p in zip(m_per_step, per_machine, strict=True)]

    both = stochastic
    proc_random = _pick_bool(
        rng, stochastic_processing if stochastic_processing is not None else both
    )
    arr_random = _pick_bool(rng, stochastic_arrivals if stochastic_arrivals is not None else both)
    spread_frac = _uniform(rng, "processing_spread")
    spread = round(spread_frac * min(processing), 2) if proc_random else 0.0

    has_failures = _pick_bool(rng, failures, p=0.4)
    failure = FailureConfig(
        enabled=has_failures,
        mtbf=round(max(processing) * float(rng.uniform(*RANGES["mtbf_pieces"])), 0),
        mttr=round(float(rng.uniform(*RANGES["mttr"])), 0),
        erlang_k=int(rng.integers(1, 4)),
    )
    has_overhead = _pick_bool(rng, drive_overhead, p=0.4)
    overhead = _uniform(rng, "drive_overhead") if has_overhead else 0.0

    # ---- work areas --------------------------------------------------------------------------
    areas = _work_areas(rng, m_per_step, cuts, overlap)
    names = [
        "Conveyor_In",
        *(f"Station_{station_letter(i)}" for i in range(n_stations - 2)),
        "Conveyor_Out",
    ]

    # ---- arrivals: from a rough capacity estimate -----------------------------------------
    handling = load_time + unload_time
    machine_cycle = max(
        (unload_time + p + load_time) / m for p, m in zip(processing, m_per_step, strict=True)
    )
    # Loaders: each carries every workpiece through its own run of transfers and drives back,
    # so per workpiece it needs its transfers' handling and overheads and twice its stretch
    # of track (overlap can only lighten this).
    position = [0.0]
    for t in travel:
        position.append(position[-1] + t)
    bounds = [0, *cuts, n_steps + 1]
    first_station = [0, *np.cumsum([1, *m_per_step]).tolist()]  # of steps -1 .. n_steps
    last_station = [0, *(np.cumsum(m_per_step).tolist()), n_stations - 1]
    loader_cycle = max(
        (bounds[i + 1] - bounds[i]) * (handling + 2 * overhead)
        + 2 * (position[last_station[bounds[i + 1]]] - position[first_station[bounds[i]]])
        for i in range(n_loaders)
    )
    capacity_cycle = max(machine_cycle, loader_cycle)
    load_drawn = _uniform(rng, "arrival_load", 3)
    offered = arrival_load if arrival_load is not None else load_drawn
    if not (offered > 0 and math.isfinite(offered)):
        raise ValueError(f"arrival_load must be a positive number, got {offered}")
    centre = round(capacity_cycle / offered, 2)
    w = _uniform(rng, "arrival_spread")
    interval: float | tuple[float, float] = (
        (round(centre * (1 - w), 2), round(centre * (1 + w), 2)) if arr_random else centre
    )
    capacity_in = int(rng.integers(2, 9))

    line = LineConfig(
        steps=n_steps,
        machines_per_step=m_per_step,
        travel_times=travel,
        drive_overhead=overhead,
        load_time=load_time,
        unload_time=unload_time,
        processing_times=processing,
        processing_spread=spread,
        arrival_interval=interval,
        conveyor_in_capacity=capacity_in,
        failures=failure,
        loaders=[LoaderConfig(area=(names[lo], names[hi])) for lo, hi in areas],
    )
    if not (products or kinematics):
        return line
    extra = np.random.default_rng(np.random.SeedSequence([seed, 16]))
    update: dict[str, Any] = {}
    if kinematics:
        update["kinematics"] = KinematicsConfig(
            max_speed=round(float(extra.uniform(0.5, 2.0)), 2),
            acceleration=round(float(extra.uniform(0.5, 3.0)), 2),
            deceleration=round(float(extra.uniform(0.5, 3.0)), 2),
        )
    if products:
        update.update(_products(extra, line, products))
    return _validated(line, update)


def _products(rng: np.random.Generator, line: LineConfig, n: int) -> dict[str, Any]:
    """Product types for ``line``: routes, times, release and dedicated machines (see above)."""
    K = line.steps
    areas = line.areas
    steps = line.station_steps
    last = len(steps) - 1
    stations = {k: [s for s in range(len(steps)) if steps[s] == k] for k in range(K)}

    def carriable(route: list[int]) -> bool:
        stages = [[0], *(stations[k] for k in route), [last]]
        return all(
            any(lo <= a <= hi and lo <= b <= hi for lo, hi in areas for a in x for b in y)
            for x, y in pairwise(stages)
        )

    products = []
    for j in range(n):
        route = list(range(K))
        for k in [int(k) for k in rng.permutation(K)]:
            trial = [r for r in route if r != k]
            if trial and rng.random() < 0.35 and carriable(trial):
                route = trial
        times = [
            round(line.step_processing_times[k] * float(rng.uniform(0.7, 1.3)), 1) for k in route
        ]
        products.append(
            {"name": f"P{j + 1}", "route": [k + 1 for k in route], "processing_times": times}
        )
    out: dict[str, Any] = {}
    if rng.random() < 0.5:
        length = int(rng.integers(n, n + 4))
        sequence = [*range(n), *(int(p) for p in rng.integers(0, n, length - n))]
        out["product_sequence"] = [f"P{p + 1}" for p in rng.permutation(sequence)]
    else:
        raw = rng.dirichlet(np.ones(n)) * 0.8 + 0.2 / n  # no product too rare
        shares = [round(float(x), 2) for x in raw[:-1]]
        shares.append(round(1.0 - sum(shares), 2))
        for p, share in zip(products, shares, strict=True):
            p["share"] = share
    accepts: dict[str, list[str]] = {}
    names = line.station_names
    for k in range(K):
        visitors = [p["name"] for p in products if k + 1 in p["route"]]
        machines = stations[k]
        if len(machines) < 2 or len(visitors) < 2 or rng.random() >= 0.4:
            continue
        # Each visitor gets one machine of its own at least; the others take a random subset.
        order = [int(x) for x in rng.permutation(len(machines))]
        for v, name in enumerate(visitors):
            accepts.setdefault(names[machines[order[v % len(machines)]]], []).append(name)
        for s in machines:
            allowed = accepts.setdefault(names[s], [])
            for name in visitors:
                if name not in allowed and rng.random() < 0.4:
                    allowed.append(name)
    out["products"] = [ProductConfig(**p) for p in products]
    if accepts:
        out["accepts"] = accepts
    return out


def _validated(line: LineConfig, update: dict[str, Any]) -> LineConfig:
    """``line`` with the drawn extras; dedicated machines that would strand a route are dropped."""
    data = {**line.model_dump(), **update}
    try:
        return LineConfig.model_validate(data)
    except ValidationError:
        if "accepts" not in data:
            raise
        data.pop("accepts")
        return LineConfig.model_validate(data)


def _transfer_cuts(
    rng: np.random.Generator, machines: list[int], n_loaders: int, pinned: bool
) -> list[int]:
    """Where the loaders' runs of transfers meet: cut c hands over at step c (1-based).

    Transfer j goes from step j-1 to step j (j = 0..steps, Conveyor_In and Conveyor_Out at the
    ends); loader i owns the transfers from its cut to the next. Among all ways to cut, one is
    drawn among those with the fewest one-machine handover steps, then the fewest loaders
    owning a single transfer: a loader with nothing left to do parks on the last machine it
    filled, and on a one-machine handover step that is the only station its neighbour can
    take work from (FIFO and the heuristic then wait for each other forever). Unless the
    machine counts are pinned, the handover steps then get at least two machines.
    """
    n_steps = len(machines)
    options = list(combinations(range(1, n_steps + 1), n_loaders - 1))
    bounds = [(0, *c, n_steps + 1) for c in options]
    scores = [
        (
            sum(1 for c in cut if machines[c - 1] == 1),
            sum(1 for a, b in pairwise(bd) if b - a == 1),
        )
        for cut, bd in zip(options, bounds, strict=True)
    ]
    best = min(scores)
    chosen = [c for c, sc in zip(options, scores, strict=True) if sc == best]
    cuts = list(chosen[int(rng.integers(len(chosen)))])
    if not pinned:
        for c in cuts:
            machines[c - 1] = max(machines[c - 1], 2)
    return cuts


def _work_areas(
    rng: np.random.Generator,
    machines: list[int],
    cuts: list[int],
    overlap: bool | None,
) -> list[tuple[int, int]]:
    """Station index ranges, one per loader, each owning a contiguous run of transfers."""
    n_steps = len(machines)
    n_loaders = len(cuts) + 1
    n = sum(machines) + 2
    # Stations of "step" k: -1 is Conveyor_In, n_steps is Conveyor_Out.
    step_lo = {-1: 0, n_steps: n - 1}
    step_hi = {-1: 0, n_steps: n - 1}
    s = 1
    for k, m in enumerate(machines):
        step_lo[k], step_hi[k] = s, s + m - 1
        s += m
    step_of = {st: k for k in range(n_steps) for st in range(step_lo[k], step_hi[k] + 1)}
    bounds = [0, *cuts, n_steps + 1]
    areas = [(step_lo[bounds[i] - 1], step_hi[bounds[i + 1] - 1]) for i in range(n_loaders)]
    wants_overlap = _pick_bool(rng, overlap) if n_loaders > 1 else False
    if not wants_overlap:
        return areas
    # Widen neighbour pairs into each other's transfers by whole steps, keeping the config's
    # rules: areas in order, loader i never beyond what its neighbours leave it, a start
    # station for each. A widened right end lands on a step of two or more machines (the
    # parking hazard above).
    pairs = list(range(n_loaders - 1))
    rng.shuffle(pairs)
    widened = False
    for i in pairs:
        lo_i, hi_i = areas[i]
        lo_j, hi_j = areas[i + 1]
        handover = bounds[i + 1] - 1  # the step loader i fills and loader i + 1 empties
        limit = min(hi_j, n - n_loaders + i)  # loader i can never pass what i + 1 needs
        rights = [step_hi[k] for k in range(handover + 1, n_steps) if step_hi[k] <= limit]
        # Prefer right ends on steps of two or more machines (the parking hazard above).
        rights = [r for r in rights if machines[step_of[r]] >= 2] or rights
        lefts = [step_lo[k] for k in range(0, handover) if step_lo[k] >= max(lo_i, i + 1)]
        # Widening loader i to the right gives a loader parked on the handover step work of
        # its own there, so right widenings come first; left-only ones, then single stations,
        # are the fallback.
        choices = [(r, left) for r in rights for left in [lo_j, *lefts]]
        rng.shuffle(choices)
        fallback = [(hi_i, left) for left in lefts]
        rng.shuffle(fallback)
        choices += fallback
        if hi_i + 1 <= limit:
            choices.append((hi_i + 1, lo_j))
        if lo_j - 1 >= max(lo_i, i + 1):
            choices.append((hi_i, lo_j - 1))
        for new_hi, new_lo in choices:
            trial = list(areas)
            trial[i] = (lo_i, new_hi)
            trial[i + 1] = (new_lo, hi_j)
            if _starts_fit(trial):
                areas = trial
                widened = True
                break
    if not widened and overlap:
        raise ValueError("no overlapping work areas fit this line; draw another seed")
    return areas


def _starts_fit(areas: list[tuple[int, int]]) -> bool:
    """Whether the default start stations (first free station of each area) stay inside."""
    prev = -1
    for lo, hi in areas:
        start = max(lo, prev + 1)
        if start > hi:
            return False
        prev = start
    return True


def shares_transfer(config: LineConfig) -> bool:
    """Whether some transfer (step k -> k+1) can be done by two loaders: overlapping areas."""
    return any(len(who) > 1 for who in transfer_loaders(config))


def transfer_loaders(config: LineConfig) -> list[set[int]]:
    """For each transfer j (Conveyor_In -> step 1 is 0, last step -> Conveyor_Out is ``steps``),
    the loaders whose work area holds a source and a destination station of it."""
    steps = config.station_steps
    n = len(steps)

    def stations(j: int) -> list[int]:
        if j < 0:
            return [0]
        if j >= config.steps:
            return [n - 1]
        return [s for s in range(n) if steps[s] == j]

    out = []
    for j in range(config.steps + 1):
        who = set()
        for i, (lo, hi) in enumerate(config.areas):
            if any(lo <= a <= hi for a in stations(j - 1)) and any(
                lo <= b <= hi for b in stations(j)
            ):
                who.add(i)
        out.append(who)
    return out


def describe(config: LineConfig) -> str:
    """One line on what a (generated) line is: loaders, steps, areas, randomness, failures."""
    kinds = []
    if isinstance(config.arrival_interval, tuple):
        kinds.append("stochastic arrivals")
    if config.processing_spread > 0:
        kinds.append("stochastic processing")
    parts = [
        f"{len(config.loaders)} loader(s)",
        f"{config.steps} steps of {config.machines} machines",
    ]
    if len(config.loaders) > 1:
        parts.append("overlapping work areas" if shares_transfer(config) else "disjoint work areas")
    parts.append(", ".join(kinds) if kinds else "deterministic")
    parts.append("failures" if config.failures.enabled else "no failures")
    if config.drive_overhead > 0:
        parts.append(f"drive overhead {config.drive_overhead:g} s")
    if config.products:
        release = "cyclic" if config.product_sequence is not None else "mixed"
        dedicated = ", dedicated machines" if config.accepts else ""
        parts.append(f"{len(config.products)} products ({release}{dedicated})")
    if config.kinematics is not None:
        parts.append("accelerating drives")
    return ", ".join(parts)


def line_file_mapping(config: LineConfig, description: str = "") -> dict[str, Any]:
    """The mapping of a config file (``description`` and ``line``) that ``train -c`` reads."""
    line = config.model_dump(mode="json")
    line["loaders"] = [
        {k: v for k, v in ld.items() if v is not None} for ld in line["loaders"]
    ]  # an unset start means "first free station of the area"
    for key, unset in (("products", []), ("product_sequence", None), ("accepts", {}),
                       ("kinematics", None)):  # fmt: skip
        if line.get(key) == unset:
            del line[key]  # not part of the line: its file stays as it was without them
    out: dict[str, Any] = {}
    if description:
        out["description"] = description
    out["line"] = line
    return out
