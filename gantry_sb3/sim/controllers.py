"""Hand-written controllers: the study's FIFO job queue and a random valid policy.

A controller decides for any requesting loader of a
:class:`~gantry_sb3.sim.backend.LineBackend` and reads it only through the protocol's read API;
one instance may serve all loaders (it then also coordinates them through its reservations) or
only some of them, as co-player next to learning agents. Its ``reset(line)`` comes first, at the
start of every episode (the request loop, :class:`~gantry_sb3.sim.episode.Episode`, calls it).
"""

from __future__ import annotations

import math

import numpy as np

from gantry_sb3.sim.backend import Kind, LineBackend, MachineState

EMPTY, PROCESSING, FINISHED = MachineState.EMPTY, MachineState.PROCESSING, MachineState.FINISHED
DRIVE = Kind.DRIVE


class FifoController:
    """The study's reference: a job queue served oldest first.

    Rules (the study leaves the details open; these are ours):
      * A *job* is a workpiece ready for transport: the head of Conveyor_In's queue (ready since
        it became the head) or a machine's finished workpiece (ready since it finished). Its
        destination is any machine of the workpiece's next step, or Conveyor_Out once finished.
      * A requesting loader with an empty gripper takes the oldest job it can carry out inside
        its work area: source and a free, unreserved destination both in its area. It reserves
        both, so two loaders served by this controller never chase the same job.
      * It then drives to the source, loads, drives to the destination (the nearest free machine
        of the step if the reserved one was taken meanwhile), and unloads.
      * With no job it can carry out, it waits, unless a neighbour is blocked by it: then it
        gives way, one station further away from that neighbour (inside its own area). It also
        makes room when it stands between a neighbour and a job only that neighbour can carry
        out (a finished workpiece whose next transfer lies outside its own area): without this,
        two idle loaders on a line whose areas share machines can wait for each other forever.
      * On a line with products, a workpiece's next step is the next one on its product's route
        and its destinations are the machines of that step that accept the product.
    """

    def __init__(self) -> None:
        self._src: list[int] = []
        self._dst: list[int] = []
        self._products = False
        self._next_step: list[list[int]] = []
        self._accepts: list[list[bool]] = []
        self._takers: list[list[list[int]]] = []

    def reset(self, line: LineBackend) -> None:
        self._src = [-1] * line.n_loaders
        self._dst = [-1] * line.n_loaders
        layout = line.layout
        self._products = layout.has_products
        self._next_step = layout.next_step
        self._accepts = layout.accepts
        # The machines of each step that take each product (every machine without products).
        self._takers = [
            [[s for s in stations if takes[s]] for stations in line.step_stations]
            for takes in layout.accepts
        ]

    def _next(self, line: LineBackend, s: int) -> tuple[int, int]:
        """(next step, product) of the workpiece at station s (Conveyor_In: its queue's head)."""
        if self._products:
            p = line.product(s)
            return self._next_step[p][line.station_step[s] + 1 if s else 0], p
        return (line.station_step[s] + 1 if s else 0), 0

    def _free_destination(
        self, line: LineBackend, i: int, step: int, pos: int, product: int = 0
    ) -> int:
        """Nearest free, unreserved destination for a workpiece of ``product`` whose next step
        is ``step``."""
        lo, hi = line.areas[i]
        last = line.n_stations - 1
        if step == line.n_steps:
            return last if hi == last else -1
        best, best_d = -1, math.inf
        reserved = self._dst
        machine = line.machine
        for s in self._takers[product][step]:
            if lo <= s <= hi and machine[s] == EMPTY and s not in reserved:
                d = line.travel_time(pos, s)
                if d < best_d:
                    best, best_d = s, d
        return best

    def decide(self, line: LineBackend, i: int) -> int:
        acts = line.actions
        pos = line.loader_pos(i)
        done = line.completion[i]
        if done.blocked and done.kind == DRIVE and line.is_blocking(i):
            # Our drive ended in a head-on deadlock (see the line's deadlock rule): back off,
            # or both loaders would keep pushing against each other.
            way = self._give_way(line, i, pos)
            if way != acts.wait:
                return way
        g = line.gripper(i)
        if g >= 0:
            self._src[i] = -1
            dst = self._dst[i]
            products = self._products
            ok = dst >= 0 and (
                (g == line.n_steps and dst == line.n_stations - 1)
                or (
                    line.station_step[dst] == g
                    and line.machine[dst] == EMPTY
                    and (not products or self._accepts[line.gripper_product(i)][dst])
                )
            )
            if not ok:
                p = line.gripper_product(i) if products else 0
                self._dst[i] = -1
                dst = self._free_destination(line, i, g, pos, p)
                if dst < 0:
                    return self._idle(line, i, pos)
                self._dst[i] = dst
            return acts.unload if pos == dst else dst
        src = self._src[i]
        if src >= 0 and not self._loadable(line, src):
            src = self._src[i] = -1
        if src < 0:
            self._dst[i] = -1
            src, dst = self._choose_job(line, i, pos)
            if src < 0:
                return self._idle(line, i, pos)
            self._src[i], self._dst[i] = src, dst
        return acts.load if pos == src else src

    def _idle(self, line: LineBackend, i: int, pos: int) -> int:
        way = self._give_way(line, i, pos)
        return way if way != line.actions.wait else self._make_room(line, i, pos)

    def _make_room(self, line: LineBackend, i: int, pos: int) -> int:
        """A drive out of a neighbour's way to a job it cannot reach past loader i, else wait.

        The job is a loadable station in the neighbour's area on loader i's side of it, that
        loader i cannot serve itself (its next transfer is not in i's area) while the neighbour
        has a free destination for it.
        """
        lo, hi = line.areas[i]
        for j, side in ((i + 1, -1), (i - 1, +1)):
            if not 0 <= j < line.n_loaders or line.gripper(j) >= 0:
                continue
            jlo, jhi = line.areas[j]
            for s in range(jlo, jhi + 1):
                if (side < 0 and s > pos) or (side > 0 and s < pos):
                    continue  # the neighbour reaches s without passing loader i
                if not self._loadable(line, s) or self._can_serve(line, i, s):
                    continue
                plain = (line.station_step[s] + 1 if s else 0, 0)
                nxt, p = self._next(line, s) if self._products else plain
                if self._free_destination(line, j, nxt, s, p) < 0:
                    continue
                away = min(s - 1, pos - 1) if side < 0 else max(s + 1, pos + 1)
                if lo <= away <= hi:
                    return away
        return line.actions.wait

    def _can_serve(self, line: LineBackend, i: int, s: int) -> bool:
        """Whether loader i could carry the workpiece at station s on (source and a destination)."""
        if self._products:
            nxt, p = self._next(line, s)
            return self._free_destination(line, i, nxt, s, p) >= 0
        return self._free_destination(line, i, line.station_step[s] + 1 if s else 0, s) >= 0

    @staticmethod
    def _give_way(line: LineBackend, i: int, pos: int) -> int:
        lo, hi = line.areas[i]
        for j, away in ((i - 1, pos + 1), (i + 1, pos - 1)):
            if 0 <= j < line.n_loaders and line.blocked_by(j) == i and lo <= away <= hi:
                return away
        return line.actions.wait

    @staticmethod
    def _loadable(line: LineBackend, s: int) -> bool:
        if s == 0:
            return line.ci_count > 0
        return line.machine[s] == FINISHED

    @staticmethod
    def _reach(line: LineBackend, i: int) -> tuple[int, int]:
        """The stations of loader i's area between its neighbours (as far as they will go).

        A station behind a neighbour would make the two loaders cross, which the track does
        not allow: they would push against each other.
        """
        lo, hi = line.areas[i]
        if i > 0:
            lo = max(lo, line.occupied(i - 1)[1] + 1)
        if i < line.n_loaders - 1:
            hi = min(hi, line.occupied(i + 1)[0] - 1)
        return lo, hi

    def _choose_job(self, line: LineBackend, i: int, pos: int) -> tuple[int, int]:
        """The oldest job loader i can carry out now, as (source, destination); else (-1, -1).

        Sources in track order, Conveyor_In first; of jobs ready at the same time the first one.
        """
        lo, hi = self._reach(line, i)
        others = [s for j, s in enumerate(self._src) if j != i]
        ready = line.ready_since
        best = best_dst = -1
        best_t = math.inf
        if lo == 0 and line.ci_count > 0 and 0 not in others:
            nxt, p = self._next(line, 0) if self._products else (0, 0)
            dst = self._free_destination(line, i, nxt, 0, p)
            if dst >= 0:
                best, best_dst, best_t = 0, dst, ready[0]
        machine = line.machine
        step = line.station_step
        products = self._products
        for s in range(max(lo, 1), min(hi, line.n_stations - 2) + 1):
            # A job no older than the best so far cannot win: its destination is not needed.
            if machine[s] == FINISHED and ready[s] < best_t and s not in others:
                if products:
                    nxt, p = self._next(line, s)
                    dst = self._free_destination(line, i, nxt, s, p)
                else:
                    dst = self._free_destination(line, i, step[s] + 1, s)
                if dst >= 0:
                    best, best_dst, best_t = s, dst, ready[s]
        return best, best_dst


class RandomController:
    """Uniformly random among the actions the simulator considers valid (wait is always valid)."""

    def __init__(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self, line: LineBackend) -> None:
        pass

    def decide(self, line: LineBackend, i: int) -> int:
        valid = [a for a in range(line.actions.n) if line.is_valid(i, a)]
        return valid[int(self._rng.integers(len(valid)))]


class HeuristicController(FifoController):
    """What a plant engineer adds to FIFO: be where the next job will be.

    Rules, on top of FIFO's job order, reservations and work areas:
      * With nothing to do, a loader gives way if a neighbour is blocked by it; otherwise it
        drives to the machine of its area that will finish next (and whose workpiece it could
        carry on) and waits there, so the load starts the moment processing ends.
      * Everything else is FIFO: oldest job first, nearest free destination.
    We tried "most downstream job first" (with nearest-source tie-break) as well: on these lines
    it loses to plain FIFO order (it starves Conveyor_In), so it is not used.
    """

    def _idle(self, line: LineBackend, i: int, pos: int) -> int:
        way = super()._idle(line, i, pos)
        if way != line.actions.wait:
            return way
        # Wait only between the neighbours: driving into one to wait behind it can jam three
        # loaders for good (the middle one can back off neither way).
        lo, hi = self._reach(line, i)
        others = [s for j, s in enumerate(self._src) if j != i]
        best, best_t = -1, math.inf
        for s in range(max(lo, 1), min(hi, line.n_stations - 2) + 1):
            if line.machine[s] != PROCESSING or s in others:
                continue
            nxt, p = self._next(line, s) if self._products else (line.station_step[s] + 1, 0)
            if self._free_destination(line, i, nxt, s, p) < 0 and nxt != line.n_steps:
                continue
            if line.expected_finish[s] < best_t:
                best, best_t = s, line.expected_finish[s]
        if best < 0 or best == pos:
            return line.actions.wait
        return best
