"""A look-ahead planner: the peer an operations-research user would try before RL.

At each request, :class:`RolloutPlanner` tries every action the simulator would carry out for
the requesting loader (plus wait): it forks the line (:meth:`~gantry_sb3.sim.line.Line.clone`),
starts the action on the fork, lets a base policy (the heuristic) decide for every loader for
``horizon`` simulated seconds, and scores the outcome by parts finished plus the progress of the
workpieces in the line. The best score wins if it beats the base policy's own choice by a
margin, so at horizon 0 the planner *is* the base policy. It needs the built-in line's exact
fork, so it plays :class:`~gantry_sb3.sim.line.Line`, not any backend.

On a stochastic line (random arrivals or processing times, failures) the forks must not peek at
the line's real future: each candidate is scored on ``samples`` futures whose random streams are
drawn afresh from the planner's own seeded generator (the same futures for every candidate, so
candidates are compared on common random numbers). What the line has already drawn, such as the
end of a running machine's processing, is known to the forks, as it is to the heuristic.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import numpy as np

from gantry_sb3.sim.backend import MachineState
from gantry_sb3.sim.bound import throughput_bound
from gantry_sb3.sim.controllers import FifoController, HeuristicController
from gantry_sb3.sim.episode import Episode
from gantry_sb3.sim.line import Line

PROCESSING, FINISHED = MachineState.PROCESSING, MachineState.FINISHED


def line_value(line: Line) -> float:
    """Parts finished, plus each workpiece's share of the work already done on it.

    A workpiece counts ``k / (K + 1)`` after k of the line's K steps, plus the share of the
    processing done while a machine works on it (delivery is the last of the K + 1 stages). On
    a line with products K is the length of the workpiece's own route.
    """
    if line.layout.has_products:
        return _product_line_value(line)
    stages = line.n_steps + 1
    done = 0.0
    for i in range(line.n_loaders):
        g = line.gripper(i)
        if g >= 0:
            done += g
    machine = line.machine
    steps = line.station_step
    proc = line.layout.config.step_processing_times
    for s in range(1, line.n_stations - 1):
        state = machine[s]
        if state == PROCESSING:
            # the share of the processing done so far (a failure's repair aside)
            left = (line.expected_finish[s] - line.time) / proc[steps[s]]
            done += steps[s] + min(max(1.0 - left, 0.0), 1.0)
        elif state == FINISHED:
            done += steps[s] + 1
    return line.finished + done / stages


def _product_line_value(line: Line) -> float:
    """:func:`line_value` where each workpiece's stages are those of its product's route."""
    layout = line.layout
    # Per product: the stages done once a step is done (index: step), the route's stages.
    done_at = []
    for route in layout.routes:
        at = [0] * line.n_steps
        for j, k in enumerate(route):
            at[k] = j + 1
        done_at.append(at)
    stages = [len(route) + 1 for route in layout.routes]
    value = float(line.finished)
    for i in range(line.n_loaders):
        g = line.gripper(i)
        if g >= 0:
            p = line.gripper_product(i)
            route = layout.routes[p]
            value += (route.index(g) if g < line.n_steps else len(route)) / stages[p]
    machine = line.machine
    steps = line.station_step
    proc = line.layout.config.product_processing_times
    for s in range(1, line.n_stations - 1):
        state = machine[s]
        if state != PROCESSING and state != FINISHED:
            continue
        p = line.product(s)
        k = steps[s]
        before = done_at[p][k] - 1  # stages done before this step
        if state == PROCESSING:
            left = (line.expected_finish[s] - line.time) / proc[p][k]
            value += (before + min(max(1.0 - left, 0.0), 1.0)) / stages[p]
        else:
            value += (before + 1) / stages[p]
    return value


class RolloutPlanner:
    """Pick, at each request, the action whose forked future under the base policy scores best.

    :param horizon: simulated seconds each fork looks ahead (0: the base policy itself)
    :param samples: sampled futures per candidate on a stochastic line (K); 1 on a deterministic one
    :param seed: seeds the sampled futures, so a run is deterministic for a seed
    :param margin: how much more (in parts) a fork must score than the base policy's choice
        to be taken instead: one-step look-ahead with a truncated horizon otherwise keeps
        deviating for small, inconsistent gains and can cycle (a loader driving to and fro,
        seen on the all-stations line with failures)
    :param stall_seconds: a watchdog: when no part has been delivered for this long, every
        loader follows the base policy until the next delivery (scored forks can still lead the
        line into a hold-up that the base policy itself would not enter, seen on failure lines).
        Default: five of the line's fastest possible cycles (from the proven bound's long-run
        rate), at least a minute
    :param base: builds the base policy (default the heuristic)
    """

    def __init__(
        self,
        horizon: float = 120.0,
        samples: int = 2,
        seed: int = 0,
        margin: float = 0.25,
        stall_seconds: float | None = None,
        base: Callable[[], FifoController] = HeuristicController,
    ) -> None:
        if not horizon >= 0 or horizon == float("inf"):
            raise ValueError(f"horizon must be a finite number of seconds >= 0, got {horizon}")
        if samples < 1:
            raise ValueError(f"samples must be at least 1, got {samples}")
        if not margin >= 0:
            raise ValueError(f"margin must be a number of parts >= 0, got {margin}")
        self.horizon = float(horizon)
        self.samples = int(samples)
        self.margin = float(margin)
        self._stall_given = stall_seconds
        self.stall_seconds = math.inf if stall_seconds is None else float(stall_seconds)
        self.seed = seed
        self._make_base = base
        self._base = base()
        self._rng = np.random.default_rng(seed)
        self._stochastic = False
        self._deviated: list[bool] = []
        self._finished, self._progress_at = 0, 0.0
        self.rollouts = 0  # forks played, for the benchmark's cost figures

    def reset(self, line: Line) -> None:
        self._base = self._make_base()
        self._base.reset(line)
        self._rng = np.random.default_rng(self.seed)
        self._deviated = [False] * line.n_loaders
        self._finished, self._progress_at = line.finished, line.time
        cfg = line.layout.config
        if self._stall_given is None:
            rate = throughput_bound(cfg, 3600.0).long_run_per_hour
            cycle = 3600.0 / rate if 0 < rate < math.inf else 60.0
            self.stall_seconds = max(60.0, 5.0 * cycle)
        self._stochastic = cfg.seeded

    def decide(self, line: Line, loader: int) -> int:
        # The base policy decides on every request, so its bookkeeping (reservations) follows
        # the line as it would on its own, and its choice is the default.
        if line.finished != self._finished:  # progress: the watchdog starts again
            self._finished, self._progress_at = line.finished, line.time
        stalled = line.time - self._progress_at >= self.stall_seconds
        if self.horizon <= 0 or self._deviated[loader] or stalled or self._contended(line, loader):
            # The guards (see the parameters): once after a deviation (a truncated look-ahead
            # can chain deviations into a cycle), a stalled line, a track conflict.
            self._deviated[loader] = False
            return self._base.decide(line, loader)
        before = copy.deepcopy(self._base)  # alternatives are played without its new plan
        choice = self._base.decide(line, loader)
        candidates = [a for a in range(line.actions.n) if line.is_valid(loader, a)]
        if len(candidates) <= 1:
            return choice
        seeds: list[int | None] = [None]
        if self._stochastic:
            seeds = [int(s) for s in self._rng.integers(2**63, size=self.samples)]
        best, best_score = choice, self._score(line, loader, choice, seeds, self._base)
        for action in candidates:
            if action == choice:
                continue
            score = self._score(line, loader, action, seeds, before)
            if score > best_score + (self.margin if best == choice else 0.0):
                best, best_score = action, score
        if best != choice:
            self._deviated[loader] = True
            # Go on as the winning fork did: with the base policy's bookkeeping from before its
            # own choice, so the line's future is the one that was scored.
            self._base = before
        return best

    @staticmethod
    def _contended(line: Line, loader: int) -> bool:
        """Whether the loader is in a track conflict with a neighbour (one blocked the other).

        There the base policy's give-way rule keeps the line going; scored forks, which each
        resolve the conflict a little differently, were seen to keep re-entering it instead.
        """
        if line.completion[loader].blocked or line.is_blocking(loader):
            return True
        return any(
            0 <= j < line.n_loaders and line.completion[j].blocked for j in (loader - 1, loader + 1)
        )

    def _score(
        self,
        line: Line,
        loader: int,
        action: int,
        seeds: list[int | None],
        base: FifoController,
    ) -> float:
        total = 0.0
        for seed in seeds:
            fork = line.clone(seed)
            fork.apply(loader, action)
            player = copy.deepcopy(base)
            Episode(fork, line.time + self.horizon, [player] * line.n_loaders).next_decision()
            end = line.time + self.horizon
            # Earlier deliveries are worth more: a delivery at the fork's start counts twice.
            early = sum(end - t for t in fork.deliveries[line.finished :]) / self.horizon
            total += line_value(fork) + early
            self.rollouts += 1
        return total / len(seeds)
