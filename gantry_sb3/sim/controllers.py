"""Hand-written controllers: the study's FIFO job queue and a random valid policy.

A controller decides for any requesting loader of a :class:`~gantry_sb3.sim.line.Line`; one
instance may serve all loaders (it then also coordinates them through its reservations) or
only some of them, as co-player next to learning agents.
"""

from __future__ import annotations

import numpy as np

from gantry_sb3.sim.line import EMPTY, FINISHED, Line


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
        gives way, one station further away from that neighbour (inside its own area).
    """

    def __init__(self) -> None:
        self._src: list[int] = []
        self._dst: list[int] = []

    def reset(self, line: Line) -> None:
        self._src = [-1] * line.n_loaders
        self._dst = [-1] * line.n_loaders

    def _ensure(self, line: Line) -> None:
        if len(self._src) != line.n_loaders:
            self.reset(line)

    def _free_destination(self, line: Line, i: int, step: int, pos: int) -> int:
        """Nearest free, unreserved destination for a workpiece whose next step is ``step``."""
        lo, hi = line.areas[i]
        last = line.n_stations - 1
        if step == line.n_steps:
            return last if hi == last else -1
        best, best_d = -1, 1e18
        reserved = self._dst
        cum = line.cum
        for s in line.step_stations[step]:
            if lo <= s <= hi and line.machine[s] == EMPTY and s not in reserved:
                d = abs(cum[s] - cum[pos])
                if d < best_d:
                    best, best_d = s, d
        return best

    def decide(self, line: Line, i: int) -> int:
        self._ensure(line)
        acts = line.actions
        pos = line.loader_pos(i)
        g = line.gripper(i)
        if g >= 0:
            self._src[i] = -1
            dst = self._dst[i]
            ok = dst >= 0 and (
                (g == line.n_steps and dst == line.n_stations - 1)
                or (line.station_step[dst] == g and line.machine[dst] == EMPTY)
            )
            if not ok:
                self._dst[i] = -1
                dst = self._free_destination(line, i, g, pos)
                if dst < 0:
                    return self._idle(line, i, pos)
                self._dst[i] = dst
            return acts.unload if pos == dst else dst
        src = self._src[i]
        if src >= 0 and not self._loadable(line, src):
            src = self._src[i] = -1
        if src < 0:
            self._dst[i] = -1
            src, dst = self._oldest_job(line, i, pos)
            if src < 0:
                return self._idle(line, i, pos)
            self._src[i], self._dst[i] = src, dst
        return acts.load if pos == src else src

    @staticmethod
    def _idle(line: Line, i: int, pos: int) -> int:
        lo, hi = line.areas[i]
        for j, away in ((i - 1, pos + 1), (i + 1, pos - 1)):
            if 0 <= j < line.n_loaders and line.blocked_by(j) == i and lo <= away <= hi:
                return away
        return line.actions.wait

    @staticmethod
    def _loadable(line: Line, s: int) -> bool:
        if s == 0:
            return line.ci_count > 0
        return line.machine[s] == FINISHED

    def _oldest_job(self, line: Line, i: int, pos: int) -> tuple[int, int]:
        lo, hi = line.areas[i]
        best_src, best_dst, best_t = -1, -1, 1e18
        others = [s for j, s in enumerate(self._src) if j != i]
        if lo == 0 and line.ci_count > 0 and 0 not in others:
            dst = self._free_destination(line, i, 0, 0)
            if dst >= 0:
                best_src, best_dst, best_t = 0, dst, line.ci_head_since
        machine = line.machine
        ready = line.ready_since
        for s in range(max(lo, 1), min(hi, line.n_stations - 2) + 1):
            if machine[s] == FINISHED and ready[s] < best_t and s not in others:
                dst = self._free_destination(line, i, line.station_step[s] + 1, s)
                if dst >= 0:
                    best_src, best_dst, best_t = s, dst, ready[s]
        return best_src, best_dst


class RandomController:
    """Uniformly random among the actions the simulator considers valid (wait is always valid)."""

    def __init__(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self, line: Line) -> None:
        pass

    def decide(self, line: Line, i: int) -> int:
        valid = [a for a in range(line.actions.n) if line.is_valid(i, a)]
        return valid[int(self._rng.integers(len(valid)))]
