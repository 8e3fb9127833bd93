"""A proven upper bound on the parts any controller can finish in one episode.

What it bounds: the number of workpieces delivered to Conveyor_Out (``LineStats.finished``) in
an episode of T seconds that starts as :meth:`Line.reset` leaves the line (empty machines and
grippers, loaders at their start stations, the first arrival at t = 0), for *every* controller
and every realisation of the random streams: each term holds in every episode, surely, not
only in expectation. Stochastic processing is taken at its shortest (``t - spread``), uniform
arrival intervals at their shortest; failures only remove workpieces and time, so they are
left out. The derivation, term by term, is in ``docs/bound.md``. In short:

* **start-up**: the first part cannot be delivered before it has been carried through every
  step (earliest load, drive, unload and processing times along the fastest route). Every
  resource below only counts the part of the episode in which it can do work for a part that
  is delivered by T.
* **arrivals**: the n-th workpiece arrives no earlier than (n-1) times the shortest interval,
  and a part delivered by T arrived at least the start-up time before T.
* **machines**: a machine holds each of its workpieces from the start of the unload into it
  to the end of the load out of it (unload + processing + load), and between two workpieces
  the loader that took the first one must leave (a drive overhead) and the next one must drive
  in over an adjacent segment.
* **loaders**: per part it carries from station a to station b, a loader spends load +
  unload, at least one drive overhead, and drives the track between a and b twice: loaded,
  and back empty (every loaded crossing of a segment must be undone by an empty one, except
  once). Between two carries it drives again (another overhead) or waits at the machine for
  processing. Where work areas overlap the carries can be split between neighbours; the
  bound takes the most favourable split (a small linear programme over the routes of the
  parts: which machine of each step, which loader for each transfer), together with the
  machines' and the arrivals' limits.

The linear programme's optimum is certified by its dual: for any non-negative prices on the
resources, (priced budgets) / (cheapest priced route) bounds the parts, so the reported figure
is a valid bound even if the solver's arithmetic were off (it would only be looser).
Not modelled (so the bound is not tight there): the mutual exclusion of neighbours at shared
stations and blocking, machine failures, and waiting for arrivals in the middle of an episode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gantry_sb3.config.line import LineConfig

_EPS = 1e-9


@dataclass(frozen=True)
class BoundTerm:
    """One resource's limit: at most ``max_finished`` parts in the episode."""

    name: str
    max_finished: int  # whole parts: ``count`` rounded down
    per_hour: float
    note: str  # what the term counts, in a few words
    count: float  # the term as derived, before rounding down to whole parts

    def as_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "max_finished": self.max_finished,
            "count": self.count,
            "per_hour": self.per_hour,
            "note": self.note,
        }


@dataclass(frozen=True)
class ThroughputBound:
    per_hour: float  # the bound: at most max_finished parts, over the episode's hours
    max_finished: int  # the bound as a count of parts finished in the episode
    episode_seconds: float
    limits: dict[str, float]  # each term, per hour
    binding: str  # the term that gives the bound
    terms: tuple[BoundTerm, ...] = ()
    first_delivery_seconds: float = 0.0  # no part can be finished earlier
    long_run_per_hour: float = math.inf  # what per_hour tends to for very long episodes

    def percent(self, throughput_per_hour: float) -> float:
        """A throughput as percent of the bound (nan if the bound is 0: nothing can finish)."""
        if self.per_hour <= 0:
            return math.nan
        return 100.0 * throughput_per_hour / self.per_hour

    def as_dict(self) -> dict[str, object]:
        return {
            "per_hour": self.per_hour,
            "max_finished": self.max_finished,
            "episode_seconds": self.episode_seconds,
            "binding": self.binding,
            "limits_per_hour": self.limits,
            "terms": [t.as_dict() for t in self.terms],
            # None where nothing can be finished at all (no route: infinite start-up)
            "first_delivery_seconds": _finite_or_none(self.first_delivery_seconds),
            "long_run_per_hour": _finite_or_none(self.long_run_per_hour),
        }


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


# ---------------------------------------------------------------------------------------
# The line as the bound sees it
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Arc:
    """Transfer j of a part of product p from station a to station b by loader i."""

    j: int
    a: int
    b: int
    i: int
    dist: float  # least time of the loaded drive a -> b (from rest to rest)
    p: int = 0
    back: float = 0.0  # least time to cross the track between a and b once (the empty return)


@dataclass
class _Model:
    """Routes, costs and budgets of one line and episode length (see the module docstring)."""

    arcs: list[_Arc]
    machines: list[int]  # usable machines (on some route)
    machine_cost: dict[tuple[int, int], float]  # (product, machine): seconds per part, gap included
    machine_budget: dict[int, float]
    machine_step: dict[int, int]
    loader_cost: dict[int, list[float]]  # per arc index, for the arc's loader
    loader_budget: list[float]
    arrival_budget: float
    first_delivery: float
    n_layers: list[int]  # per product: its route's stations layers (Conveyor_In .. Out)
    out_station: int
    loaders_with_arcs: list[int] = field(default_factory=list)
    product_machines: list[list[int]] = field(default_factory=list)  # per product, on its routes
    # A fixed cyclic release: at most this many parts of each product can be finished, and
    # rows (coefficient of each N_p, right-hand side) that keep the products in the cycle's
    # proportions, up to what the machines and grippers can hold (docs/bound.md).
    product_caps: list[float] | None = None
    product_rows: list[tuple[list[float], float]] = field(default_factory=list)


class _Motion:
    """Least drive times the bound may charge: the segment times, or under kinematics the
    velocity profile (a loaded carry is a drive from rest to rest) and the track at full speed
    (a crossing of a segment takes at least its length over the maximum speed)."""

    def __init__(self, cfg: LineConfig) -> None:
        self.kinematics = kin = cfg.kinematics
        x = cfg.positions_m
        if kin is None or x is None:
            self.cum = [0.0]
            for t in cfg.segment_times:
                self.cum.append(self.cum[-1] + t)
            self.segments = list(cfg.segment_times)
        else:
            self.cum = [xs / kin.max_speed for xs in x]
            self.segments = [(x[s + 1] - x[s]) / kin.max_speed for s in range(len(x) - 1)]
            self._x = x

    def loaded(self, a: int, b: int) -> float:
        """A drive from rest at a to rest at b."""
        if self.kinematics is None:
            return abs(self.cum[b] - self.cum[a])
        return self.kinematics.drive_time(abs(self._x[b] - self._x[a]))

    def crossing(self, a: int, b: int) -> float:
        """The track between a and b crossed once, at full speed."""
        return abs(self.cum[b] - self.cum[a])


def _layers(cfg: LineConfig, p: int = 0) -> list[list[int]]:
    """Stations a part of product p visits, in order: Conveyor_In, the machines of each step
    of its route that take it, Conveyor_Out."""
    steps = cfg.station_steps
    n = len(steps)
    takes = cfg.product_accepts[p]
    route = cfg.product_routes[p]
    return [[0], *([s for s in range(n) if steps[s] == k and takes[s]] for k in route), [n - 1]]


def _model(cfg: LineConfig, T: float, long_run: bool = False) -> _Model:
    """Costs and budgets; ``long_run``: budgets per second without start-up (T -> infinity)."""
    motion = _Motion(cfg)
    cum = motion.cum
    n = len(cum)
    n_products = len(cfg.product_names)
    areas = cfg.areas
    starts = cfg.start_stations
    ld, ul, oh = cfg.load_time, cfg.unload_time, cfg.drive_overhead
    spread = cfg.processing_spread
    times = cfg.product_processing_times
    p_min = [[t - spread for t in times[p]] for p in range(n_products)]
    steps = cfg.station_steps
    step_of = {s: steps[s] for s in range(1, n - 1)}
    arcs: list[_Arc] = []
    ready: list[dict[int, float]] = []  # per product: earliest start of a load at the station
    arrive: list[dict[int, float]] = []  # earliest start of an unload into the machine
    after_load: list[dict[int, float]] = []  # earliest time from a load's end to the delivery's end
    first_by_product: list[float] = []
    n_layers: list[int] = []
    for p in range(n_products):
        layers = _layers(cfg, p)
        n_layers.append(len(layers))
        mine = [
            _Arc(j, a, b, i, motion.loaded(a, b), p, motion.crossing(a, b))
            for j in range(len(layers) - 1)
            for a in layers[j]
            for b in layers[j + 1]
            for i, (lo, hi) in enumerate(areas)
            if lo <= a and b <= hi
        ]
        pm = p_min[p]
        # Earliest times along the fastest routes (no waiting, no blocking, shortest processing).
        rdy = {0: 0.0}
        arr: dict[int, float] = {}
        first = math.inf
        for j in range(len(layers) - 1):
            for arc in mine:
                if arc.j != j or arc.a not in rdy:
                    continue
                t = rdy[arc.a] + ld + oh + arc.dist
                if arc.b == n - 1:
                    first = min(first, t + ul)
                elif t < arr.get(arc.b, math.inf):
                    arr[arc.b] = t
            for b in layers[j + 1]:
                if b in arr:
                    rdy[b] = arr[b] + ul + pm[step_of[b]]
        after = {n - 1: -math.inf}
        for j in range(len(layers) - 2, -1, -1):
            for arc in mine:
                if arc.j != j or arc.b not in after:
                    continue
                rest = 0.0 if arc.b == n - 1 else pm[step_of[arc.b]] + ld + after[arc.b]
                t = oh + arc.dist + ul + rest
                if t < after.get(arc.a, math.inf):
                    after[arc.a] = t
        # A route uses only stations a part can reach and leave.
        arcs += [
            arc
            for arc in mine
            if arc.a in rdy and (arc.b == n - 1 or (arc.b in rdy and arc.b in after))
        ]
        ready.append(rdy)
        arrive.append(arr)
        after_load.append(after)
        first_by_product.append(first)
    first_delivery = min(first_by_product)

    def after_unload(arc: _Arc) -> float:
        b = arc.b
        return 0.0 if b == n - 1 else p_min[arc.p][step_of[b]] + ld + after_load[arc.p][b]

    product_machines = [
        sorted({arc.b for arc in arcs if arc.p == p and arc.b != n - 1}) for p in range(n_products)
    ]
    machines = sorted({arc.b for arc in arcs if arc.b != n - 1})
    machine_cost, machine_budget = {}, {}
    seg = motion.segments
    for b in machines:
        # The loader that took the last part leaves (an overhead), the next one drives in.
        gap = oh + min(seg[b - 1], seg[b])
        users = [p for p in range(n_products) if b in product_machines[p]]
        for p in users:
            machine_cost[(p, b)] = ul + p_min[p][step_of[b]] + ld + gap
        if long_run:
            machine_budget[b] = 1.0
        else:
            window = T - min(arrive[p][b] for p in users) - min(after_load[p][b] for p in users)
            machine_budget[b] = max(0.0, window + gap)

    loader_cost: dict[int, list[float]] = {}
    loader_budget = []
    with_arcs = []
    for i, (lo, hi) in enumerate(areas):
        mine = [arc for arc in arcs if arc.i == i]
        if not mine:
            loader_budget.append(0.0)
            continue
        with_arcs.append(i)
        # Between two carries: a drive (an overhead) or a wait for processing at the machine.
        p_in_area = [
            p_min[p][step_of[s]]
            for p in range(n_products)
            for s in range(lo, hi + 1)
            if s in step_of and times[p][step_of[s]] > 0.0
        ]
        gap = min([oh, *p_in_area])
        # Per carry: handling, an overhead, the gap, the loaded drive and the empty return.
        loader_cost[i] = [ld + ul + oh + gap + (arc.dist + arc.back) for arc in arcs]
        if long_run:
            loader_budget.append(1.0)
            continue

        def reach(a: int, i: int = i) -> float:
            s = starts[i]
            return 0.0 if a == s else oh + motion.loaded(s, a)

        begin = min(max(ready[arc.p][arc.a], reach(arc.a)) for arc in mine)
        end = min(after_unload(arc) for arc in mine)
        span = cum[hi] - cum[lo]  # the one crossing per segment that needs no return
        loader_budget.append(max(0.0, T - begin - end + span + gap))

    iv = cfg.arrival_interval
    iv_min = iv[0] if isinstance(iv, tuple) else iv
    if long_run:
        arrival_budget = 1.0 / iv_min
    elif first_delivery > T + _EPS:
        arrival_budget = 0.0
    else:
        arrival_budget = 1.0 + (T - first_delivery) / iv_min
    caps = None
    rows: list[tuple[list[float], float]] = []
    cycle = cfg.product_cycle
    if cycle is not None:
        rows = _cycle_rows(cycle, n_products, n - 2 + len(areas), cfg.failures.enabled, long_run)
        caps = [
            _cycle_cap(cycle, p, first_by_product[p], T, iv_min, long_run)
            for p in range(n_products)
        ]
    return _Model(
        arcs=arcs,
        machines=machines,
        machine_cost=machine_cost,
        machine_budget=machine_budget,
        machine_step=step_of,
        loader_cost=loader_cost,
        loader_budget=loader_budget,
        arrival_budget=arrival_budget,
        first_delivery=first_delivery,
        n_layers=n_layers,
        out_station=n - 1,
        loaders_with_arcs=with_arcs,
        product_machines=product_machines,
        product_caps=caps,
        product_rows=rows,
    )


def _cycle_rows(
    cycle: list[int], n_products: int, holders: int, failures: bool, long_run: bool
) -> list[tuple[list[float], float]]:
    """Proportions of a cyclic release: N_p / c_p - N_q / c_q <= 2 + W / c_q for every pair.

    Conveyor_In is a queue: after k loads from it, product p has been loaded
    floor(k / L) c_p + (its count among the first k mod L of the cycle) times, so between
    (k / L - 1) c_p and (k / L + 1) c_p. A loaded part is delivered, or held by one of the W
    machines and grippers at the end (failures scrap parts, so the rows are left out then):
    N_p <= loaded_p, N_q >= loaded_q - W. In the long run (per second) the constants vanish.
    """
    if failures:
        return []
    count = [cycle.count(p) for p in range(n_products)]
    rows = []
    for p in range(n_products):
        for q in range(n_products):
            if p == q:
                continue
            coef = [0.0] * n_products
            coef[p] = 1.0 / count[p]
            coef[q] = -1.0 / count[q]
            rows.append((coef, 0.0 if long_run else 2.0 + holders / count[q]))
    return rows


def _cycle_cap(
    cycle: list[int], p: int, first_delivery: float, T: float, iv_min: float, long_run: bool
) -> float:
    """Parts of product p that can be finished when Conveyor_In releases ``cycle`` over and over.

    The n-th workpiece (n = 0, 1, ...) is product ``cycle[n % L]`` and arrives no earlier than
    n * iv_min; a part of p is delivered at least its start-up after its arrival. Long run: p's
    share of the cycle per second.
    """
    L = len(cycle)
    per_cycle = cycle.count(p)
    if long_run:
        return per_cycle / L / iv_min
    if first_delivery > T + _EPS:
        return 0.0
    last = math.floor((T - first_delivery) / iv_min + 1e-9)  # arrivals 0..last can make it
    full, rest = divmod(last + 1, L)
    return float(full * per_cycle + cycle[:rest].count(p))


# ---------------------------------------------------------------------------------------
# Certified limits: priced budgets over the cheapest priced route
# ---------------------------------------------------------------------------------------


def _cheapest_route(m: _Model, arc_cost: list[float], per_part: float, p: int = 0) -> float:
    """Cheapest route of product p Conveyor_In -> Conveyor_Out under the given arc costs."""
    best = {0: per_part}
    for j in range(m.n_layers[p] - 1):
        nxt: dict[int, float] = {}
        for k, arc in enumerate(m.arcs):
            if arc.j == j and arc.p == p and arc.a in best:
                c = best[arc.a] + arc_cost[k]
                if c < nxt.get(arc.b, math.inf):
                    nxt[arc.b] = c
        best = nxt
    return best.get(m.out_station, math.inf)


def _certified(
    m: _Model,
    loader_price: dict[int, float],
    machine_price: dict[int, float],
    arrival_price: float,
    cap_price: dict[int, float] | None = None,
    row_price: list[float] | None = None,
) -> float:
    """Parts <= sum(price * budget) / cheapest route priced at these (non-negative) prices.

    With products every part takes a route of its own product: the cheapest of them all
    (with that product's price per part, signed where a cycle's proportion rows give it)
    bounds the cost of any part.
    """
    lam = {i: max(0.0, v) for i, v in loader_price.items()}
    mu = {b: max(0.0, v) for b, v in machine_price.items()}
    alpha = max(0.0, arrival_price)
    beta: dict[int, float] = {p: max(0.0, v) for p, v in (cap_price or {}).items()}
    extra = 0.0
    if beta and m.product_caps is not None:
        extra += sum(v * m.product_caps[p] for p, v in beta.items())
    for (coef, rhs), v in zip(m.product_rows, row_price or [], strict=False):
        v = max(0.0, v)
        for p, c in enumerate(coef):
            if c:
                beta[p] = beta.get(p, 0.0) + v * c
        extra += v * rhs
    cost = []
    for k, arc in enumerate(m.arcs):
        c = lam.get(arc.i, 0.0) * m.loader_cost[arc.i][k] if arc.i in m.loader_cost else 0.0
        if arc.b in mu:
            c += mu[arc.b] * m.machine_cost[(arc.p, arc.b)]
        cost.append(c)
    route = min(
        _cheapest_route(m, cost, alpha + beta[p] if p in beta else alpha, p)
        for p in range(len(m.n_layers))
    )
    if math.isinf(route):
        return 0.0  # no route at all: nothing can be finished
    budget = (
        alpha * m.arrival_budget
        + sum(v * m.loader_budget[i] for i, v in lam.items())
        + sum(v * m.machine_budget[b] for b, v in mu.items())
    )
    if beta:
        budget += extra
    if route <= _EPS:
        return math.inf  # these prices do not limit every route
    return budget / route


def _simplex_max(c: np.ndarray, A: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray]:
    """max c.x s.t. A x <= b, x >= 0, with b >= 0 (x = 0 is feasible); returns (value, duals).

    Dense tableau, Bland's rule (no cycling on the many degenerate flow rows). The duals are
    only used as prices for :func:`_certified`, which checks them.
    """
    m, nv = A.shape
    tab = np.zeros((m + 1, nv + m + 1))
    tab[:m, :nv] = A
    tab[:m, nv : nv + m] = np.eye(m)
    tab[:m, -1] = b
    tab[m, :nv] = -c
    basis = list(range(nv, nv + m))
    for _ in range(50 * (m + nv) + 100):
        entering = next((k for k in range(nv + m) if tab[m, k] < -_EPS), -1)
        if entering < 0:
            break
        col = tab[:m, entering]
        ratios = [(tab[r, -1] / col[r], basis[r], r) for r in range(m) if col[r] > _EPS]
        if not ratios:
            return math.inf, np.zeros(m)  # unbounded: cannot happen with our budgets
        _ratio, _var, row = min(ratios)
        tab[row] /= tab[row, entering]
        for r in range(m + 1):
            if r != row and tab[r, entering] != 0.0:
                tab[r] -= tab[r, entering] * tab[row]
        basis[row] = entering
    return float(tab[m, -1]), tab[m, nv : nv + m].copy()


def _lp_limit(
    m: _Model, loaders: list[int], with_machines: bool, with_arrivals: bool
) -> tuple[float, float]:
    """Most parts under the chosen resources' budgets, over every split of the routes.

    Returns (certified, primal): the bound from the optimal prices (see :func:`_certified`),
    and the linear programme's own optimum, which it equals up to rounding.
    """
    arcs = m.arcs
    if not arcs:
        return 0.0, 0.0
    n_arcs = len(arcs)
    n_products = len(m.n_layers)
    nv = n_arcs + n_products  # arc flows, then N_p (parts of product p delivered)
    rows: list[np.ndarray] = []
    rhs: list[float] = []
    kinds: list[tuple[str, int]] = []
    # Flow, per product: out of a machine <= into it, N_p <= into Conveyor_Out (docs/bound.md).
    for p in range(n_products):
        for b in m.product_machines[p]:
            row = np.zeros(nv)
            for k, arc in enumerate(arcs):
                if arc.p != p:
                    continue
                if arc.a == b:
                    row[k] += 1.0
                if arc.b == b:
                    row[k] -= 1.0
            rows.append(row)
            rhs.append(0.0)
            kinds.append(("flow", b))
    for p in range(n_products):
        row = np.zeros(nv)
        row[n_arcs + p] = 1.0
        for k, arc in enumerate(arcs):
            if arc.b == m.out_station and arc.p == p:
                row[k] -= 1.0
        rows.append(row)
        rhs.append(0.0)
        kinds.append(("flow", m.out_station))
    for i in loaders:
        row = np.zeros(nv)
        for k, arc in enumerate(arcs):
            if arc.i == i:
                row[k] = m.loader_cost[i][k]
        rows.append(row)
        rhs.append(m.loader_budget[i])
        kinds.append(("loader", i))
    if with_machines:
        for b in m.machines:
            row = np.zeros(nv)
            for k, arc in enumerate(arcs):
                if arc.b == b:
                    row[k] = m.machine_cost[(arc.p, b)]
            rows.append(row)
            rhs.append(m.machine_budget[b])
            kinds.append(("machine", b))
    if with_arrivals:
        row = np.zeros(nv)
        row[n_arcs:] = 1.0
        rows.append(row)
        rhs.append(m.arrival_budget)
        kinds.append(("arrivals", 0))
        if m.product_caps is not None:
            for p in range(n_products):
                row = np.zeros(nv)
                row[n_arcs + p] = 1.0
                rows.append(row)
                rhs.append(m.product_caps[p])
                kinds.append(("product", p))
        for r, (coef, bound) in enumerate(m.product_rows):
            row = np.zeros(nv)
            row[n_arcs:] = coef
            rows.append(row)
            rhs.append(bound)
            kinds.append(("proportion", r))
    c = np.zeros(nv)
    c[n_arcs:] = 1.0
    # Scale rows to similar magnitudes for the float pivots (the prices are rescaled back).
    A = np.array(rows)
    scale = np.maximum(np.abs(A).max(axis=1), 1.0)
    primal, duals = _simplex_max(c, A / scale[:, None], np.array(rhs) / scale)
    duals = duals / scale
    loader_price = {i: float(duals[r]) for r, (kind, i) in enumerate(kinds) if kind == "loader"}
    machine_price = {b: float(duals[r]) for r, (kind, b) in enumerate(kinds) if kind == "machine"}
    arrival_price = sum(float(duals[r]) for r, (kind, _) in enumerate(kinds) if kind == "arrivals")
    cap_price = {p: float(duals[r]) for r, (kind, p) in enumerate(kinds) if kind == "product"}
    row_price = [float(duals[r]) for r, (kind, _) in enumerate(kinds) if kind == "proportion"]
    certified = _certified(m, loader_price, machine_price, arrival_price, cap_price, row_price)
    return certified, primal


def _floor(count: float) -> int:
    """Parts are whole: the largest integer not above a (float-rounded) count."""
    return max(0, math.floor(count + 1e-7 * max(1.0, abs(count))))


def throughput_bound(config: LineConfig, episode_seconds: float = 7200.0) -> ThroughputBound:
    """Upper bound on the parts finished (and per hour) in an episode of the given length."""
    T = float(episode_seconds)
    if not (math.isfinite(T) and T > 0):
        raise ValueError(f"episode_seconds must be a positive finite number, got {episode_seconds}")
    m = _model(config, T)
    values: list[tuple[str, float, str]] = []
    values.append(("arrivals", m.arrival_budget, "first arrival at 0, then the shortest interval"))
    routes = config.product_routes
    for k in range(config.steps):
        if any(k not in route for route in routes):
            continue  # a product that skips the step: its machines alone limit nothing
        step_machines = [b for b in m.machines if m.machine_step[b] == k]
        # Every part takes one of them; a part of any product costs at least the cheapest.
        count = sum(
            m.machine_budget[b] / min(cost for (_p, at), cost in m.machine_cost.items() if at == b)
            for b in step_machines
        )
        values.append(
            (f"machines of step {k + 1}", count, "unload + processing + load, and the handover")
        )
    for i in m.loaders_with_arcs:
        count = _certified(m, {i: 1.0}, {}, 0.0)
        if math.isfinite(count):
            values.append(
                (f"loader {i + 1}", count, "its least share: handling, drives out and back")
            )
    if len(m.loaders_with_arcs) > 1:
        count, _ = _lp_limit(m, m.loaders_with_arcs, with_machines=False, with_arrivals=False)
        values.append(("loaders sharing the work", count, "the most favourable split (LP)"))
    combined, _ = _lp_limit(m, m.loaders_with_arcs, with_machines=True, with_arrivals=True)
    values.append(("all resources together", combined, "loaders, machines and arrivals (LP)"))

    # Every term is a valid bound; the least is the bound (the combined LP is never above the
    # others in exact arithmetic, the minimum guards against its rounding).
    terms = []
    for name, count, note in values:
        if not math.isfinite(count):
            continue  # prices that leave some route free (a solver slip): no limit, skip it
        whole = _floor(count)
        terms.append(BoundTerm(name, whole, whole * 3600.0 / T, note, count))
    best = min(t.max_finished for t in terms)
    binding = next(t.name for t in terms if t.max_finished == best)
    if m.first_delivery > T:
        binding = "start-up"  # the episode ends before the first part can be through the line
    long_run = _long_run_per_hour(config)
    return ThroughputBound(
        per_hour=best * 3600.0 / T,
        max_finished=best,
        episode_seconds=T,
        limits={t.name: t.per_hour for t in terms},
        binding=binding,
        terms=tuple(terms),
        first_delivery_seconds=m.first_delivery,
        long_run_per_hour=long_run,
    )


def _long_run_per_hour(config: LineConfig) -> float:
    """The combined limit's rate without start-up and run-out: what per_hour tends to."""
    m = _model(config, 1.0, long_run=True)
    rate, _ = _lp_limit(m, m.loaders_with_arcs, with_machines=True, with_arrivals=True)
    if not math.isfinite(rate):
        rate = m.arrival_budget
    return rate * 3600.0
