"""Action restrictions: which of a loader's local actions are forbidden in a state.

Each rule is evaluated on the loader's *local view* (its own position and gripper, its work
area's stations, its neighbours' positions) and can be switched on or off
(``RestrictionConfig.enabled``; all 13 by default; the study's list is 1-11, with 12 added
for its restricted work areas, and the presets of its all-stations experiments pin 1-11 and 13):

   1 load when the gripper is full
   2 load from an empty station (an empty machine, or Conveyor_In with nothing queued)
   3 load from a machine that has not finished (processing or failed)
   4 load at Conveyor_Out
   5 load a workpiece when every machine of its next step is occupied (the machines of that
     step inside the work area that take its product; a step with none there is rule 12's
     business)
   6 unload with an empty gripper
   7 unload at Conveyor_In
   8 unload into an occupied machine
   9 unload into a machine of the wrong step, or one that does not take the workpiece's product
     (also: an unfinished workpiece at Conveyor_Out; a finished one there is the delivery and
     allowed)
  10 drive to the station where the loader already is
  11 drive to a station behind a neighbouring loader (loader 2 at Station_C bars loader 1
     from D, E, F): the neighbour would block the drive
  12 load a workpiece whose next step lies outside the work area (the loader could never
     unload it: its gripper stays full for the rest of the episode, and a neighbour that
     needs the loader to make way may stall with it, as learned policies did on the
     all-stations line without this rule)
  13 (ours, not in the study) drive towards a neighbour that is blocked by this loader: a
     head-on drive the line's deadlock rule always cuts short, so it can never succeed. A
     greedy policy that keeps choosing it holds both loaders forever (seen on the
     all-stations line, docs/results-budget0.3.md); switch it off for the study's rules

On a line with products the rules follow each workpiece's route: its next step is the next
one on its product's route, and the machines of that step are only those that accept the product
(rules 5 and 12); an unload into a machine that does not accept the held product is rule 9's
wrong step. At a station without a workpiece rule 5 does not apply and rule 12 only where no
product could go on from there (rule 2 bars the load anyway).

No rule concerns waiting, so wait stays allowed and the mask is never empty.

Two masks come out of this (:class:`ActionRules`):
  *penalty mask*      the allowed actions; the restricted ones get the penalty P(s).
  *exploration mask*  the allowed actions random exploration may pick. With
                      ``prune_idle_wait`` it also drops wait where no passive change can end it
                      early (nothing processing or failed in the work area, Conveyor_In's
                      availability cannot change, the neighbours are absent or waiting): such a
                      wait just idles until the timeout. Wait is kept when nothing else is left.

With rules 1-10 on, every allowed action is one the simulator considers valid
(:meth:`~gantry_sb3.sim.backend.LineBackend.is_valid`).
"""

from __future__ import annotations

import numpy as np

from gantry_sb3.config.env import Restriction, RestrictionConfig
from gantry_sb3.sim.backend import Kind, LineBackend, MachineState

# Module-level aliases of the enum members: a global lookup is cheaper than an enum attribute.
EMPTY, PROCESSING, FINISHED, FAILED = MachineState
WAIT = Kind.WAIT


# The rules by name: module-level aliases of the members (a global lookup is cheap on the hot
# path, an enum attribute is not).
(
    LOAD_FULL_GRIPPER, LOAD_EMPTY_STATION, LOAD_UNFINISHED_MACHINE, LOAD_AT_CONVEYOR_OUT,
    LOAD_NEXT_STEP_OCCUPIED, UNLOAD_EMPTY_GRIPPER, UNLOAD_AT_CONVEYOR_IN, UNLOAD_INTO_OCCUPIED,
    UNLOAD_WRONG_STEP, DRIVE_TO_OWN_STATION, DRIVE_BEHIND_NEIGHBOUR, LOAD_NEXT_STEP_OUTSIDE_AREA,
    DRIVE_INTO_BLOCKED_NEIGHBOUR,
) = Restriction  # fmt: skip


class LocalActions:
    """A loader's local action ids: drive to each station of its work area, load, unload, wait.

    A station outside the area (a conveyor the loader cannot reach, too) has no action at all.
    """

    def __init__(self, line: LineBackend, loader: int) -> None:
        self.loader = loader
        self.lo, self.hi = line.areas[loader]
        self.n_drives = self.hi - self.lo + 1
        self.load = self.n_drives
        self.unload = self.n_drives + 1
        self.wait = self.n_drives + 2
        self.n = self.n_drives + 3
        ga = line.actions
        self.to_global: list[int] = [*range(self.lo, self.hi + 1), ga.load, ga.unload, ga.wait]
        names = line.station_names
        self.names: list[str] = [
            *(f"drive {names[s]}" for s in range(self.lo, self.hi + 1)),
            "load",
            "unload",
            "wait",
        ]
        self._n_global = ga.n

    def to_local(self, global_action: int) -> int:
        """Local id of a global action, -1 if the loader has no such action."""
        if global_action < self._n_global - 3:
            return global_action - self.lo if self.lo <= global_action <= self.hi else -1
        return global_action - (self._n_global - 3) + self.n_drives


class ActionRules:
    """The enabled restrictions of one loader on one line, as masks over its local actions.

    :meth:`update` refreshes :attr:`mask` (allowed) and :attr:`explore` in place for the line's
    current state; :meth:`violations` names the rules an action breaks (the slow, readable
    reference the fast masks are tested against).
    """

    def __init__(
        self, line: LineBackend, loader: int, config: RestrictionConfig | None = None
    ) -> None:
        self.config = config if config is not None else RestrictionConfig()
        self.line = line
        self.loader = loader
        self.actions = acts = LocalActions(line, loader)
        on = [False] * (len(Restriction) + 1)
        for r in self.config.enabled:
            on[r] = True
        self._on = on
        self._prune = self.config.prune_idle_wait
        n = line.n_stations
        self._last = n - 1
        self._left = loader - 1
        self._right = loader + 1 if loader + 1 < line.n_loaders else -1
        lo, hi = acts.lo, acts.hi
        steps = line.station_step
        # Per station of the area: next step of the workpiece one would load there, the machines
        # of that step inside the area, and whether the area holds any destination for it.
        self._next_step = [-1] * n
        self._dests: list[list[int]] = [[] for _ in range(n)]
        self._outside = [False] * n
        for s in range(lo, hi + 1):
            if s == self._last:
                continue
            k = 0 if s == 0 else steps[s] + 1
            self._next_step[s] = k
            if k == line.n_steps:
                self._outside[s] = hi != self._last
            else:
                self._dests[s] = [d for d in line.step_stations[k] if lo <= d <= hi]
                self._outside[s] = not self._dests[s]
        # The same per product (index -1, the last row, where a station holds no workpiece:
        # no destinations, outside only if it is for every product).
        layout = line.layout
        self._products = layout.has_products
        self._accepts = layout.accepts
        self._dests_by: list[list[list[int]]] = []
        self._outside_by: list[list[bool]] = []
        if self._products:
            for p in range(layout.n_products):
                dests: list[list[int]] = [[] for _ in range(n)]
                outside = [False] * n
                for s in range(lo, hi + 1):
                    if s == self._last:
                        continue
                    k = layout.next_step[p][0 if s == 0 else steps[s] + 1]
                    if k < 0:  # step of s not on p's route: p is never there
                        continue
                    if k == line.n_steps:
                        outside[s] = hi != self._last
                    else:
                        takes = layout.accepts[p]
                        dests[s] = [d for d in line.step_stations[k] if lo <= d <= hi and takes[d]]
                        outside[s] = not dests[s]
                self._dests_by.append(dests)
                self._outside_by.append(outside)
            self._dests_by.append([[] for _ in range(n)])
            self._outside_by.append(
                [all(self._outside_by[p][s] for p in range(layout.n_products)) for s in range(n)]
            )
        self._area_machines = [s for s in range(max(lo, 1), min(hi, n - 2) + 1)]
        self._has_ci = lo == 0
        self.mask = np.ones(acts.n, dtype=bool)
        self.explore = np.ones(acts.n, dtype=bool)
        self._penalties: dict[tuple[bytes, float], np.ndarray] = {}

    # ------------------------------------------------------------------ fast masks
    def update(self) -> None:
        """Recompute :attr:`mask` and :attr:`explore` for the line's current state."""
        line = self.line
        on = self._on
        acts = self.actions
        m = self.mask
        m.fill(True)
        lo = acts.lo
        pos = line.loader_pos(self.loader)
        g = line.gripper(self.loader)
        machine = line.machine
        last = self._last
        if on[DRIVE_TO_OWN_STATION]:
            m[pos - lo] = False
        if on[DRIVE_BEHIND_NEIGHBOUR]:
            if self._right >= 0:
                p = line.loader_pos(self._right)
                if p < acts.hi:
                    m[p + 1 - lo : acts.n_drives] = False
            if self._left >= 0:
                p = line.loader_pos(self._left)
                if p > lo:
                    m[0 : p - lo] = False
        if on[DRIVE_INTO_BLOCKED_NEIGHBOUR]:
            me = self.loader
            if self._right >= 0 and line.blocked_by(self._right) == me:
                m[pos + 1 - lo : acts.n_drives] = False
            if self._left >= 0 and line.blocked_by(self._left) == me:
                m[0 : pos - lo] = False
        # load
        if pos == last:
            bad = on[LOAD_AT_CONVEYOR_OUT] or (on[LOAD_FULL_GRIPPER] and g >= 0)
        else:
            bad = on[LOAD_FULL_GRIPPER] and g >= 0
            if pos == 0:
                bad = bad or (on[LOAD_EMPTY_STATION] and line.ci_count == 0)
            else:
                st = machine[pos]
                bad = bad or (
                    on[LOAD_EMPTY_STATION]
                    if st == EMPTY
                    else on[LOAD_UNFINISHED_MACHINE] and st != FINISHED
                )
            if self._products:
                p = line.product(pos)
                dests, outside = self._dests_by[p][pos], self._outside_by[p][pos]
            else:
                dests, outside = self._dests[pos], self._outside[pos]
            if not bad and on[LOAD_NEXT_STEP_OCCUPIED] and dests:
                bad = all(machine[d] != EMPTY for d in dests)
            bad = bad or (on[LOAD_NEXT_STEP_OUTSIDE_AREA] and outside)
        if bad:
            m[acts.load] = False
        # unload
        if g < 0:
            bad = (
                on[UNLOAD_EMPTY_GRIPPER]
                or (on[UNLOAD_AT_CONVEYOR_IN] and pos == 0)
                or (on[UNLOAD_INTO_OCCUPIED] and 0 < pos < last and machine[pos] != EMPTY)
            )
        elif pos == 0:
            bad = on[UNLOAD_AT_CONVEYOR_IN]
        elif pos == last:
            bad = on[UNLOAD_WRONG_STEP] and g != line.n_steps
        else:
            bad = (on[UNLOAD_INTO_OCCUPIED] and machine[pos] != EMPTY) or (
                on[UNLOAD_WRONG_STEP]
                and (
                    line.station_step[pos] != g
                    or (
                        self._products and not self._accepts[line.gripper_product(self.loader)][pos]
                    )
                )
            )
        if bad:
            m[acts.unload] = False
        e = self.explore
        e[:] = m
        if self._prune and self._idle_wait():
            e[acts.wait] = False
            if not e.any():
                e[acts.wait] = True

    def _idle_wait(self) -> bool:
        """Whether a wait now could only end by its timeout, as far as the local view shows."""
        line = self.line
        machine = line.machine
        for s in self._area_machines:
            st = machine[s]
            if st in (PROCESSING, FAILED):
                return False
        if self._has_ci and line.ci_count == 0:
            return False  # the next arrival makes Conveyor_In available
        for j in (self._left, self._right):
            if j >= 0 and (line.loader_kind(j) != WAIT or line.loader_blocked(j)):
                return False
        return True

    def penalty(self, value: float) -> np.ndarray:
        """P(s): ``value`` for every restricted action, 0 for the allowed ones (float32, new array).

        A loader has few distinct masks: copying a cached vector is cheaper than building it.
        """
        key = (self.mask.tobytes(), value)
        vec = self._penalties.get(key)
        if vec is None:
            if len(self._penalties) > 4096:
                self._penalties.clear()
            vec = self._penalties[key] = np.logical_not(self.mask) * np.float32(value)
        return vec.copy()

    # ------------------------------------------------------------------ reference
    def violations(self, action: int) -> list[Restriction]:
        """The enabled rules that local ``action`` breaks in the line's current state."""
        line = self.line
        acts = self.actions
        pos = line.loader_pos(self.loader)
        g = line.gripper(self.loader)
        last = self._last
        is_machine = 0 < pos < last
        state = line.machine[pos]
        hits: list[Restriction] = []
        R = Restriction
        if action < acts.n_drives:
            s = acts.lo + action
            if s == pos:
                hits.append(R.DRIVE_TO_OWN_STATION)
            behind_right = self._right >= 0 and s > line.loader_pos(self._right)
            behind_left = self._left >= 0 and s < line.loader_pos(self._left)
            if behind_right or behind_left:
                hits.append(R.DRIVE_BEHIND_NEIGHBOUR)
            me = self.loader
            towards_right = self._right >= 0 and s > pos and line.blocked_by(self._right) == me
            towards_left = self._left >= 0 and s < pos and line.blocked_by(self._left) == me
            if towards_right or towards_left:
                hits.append(R.DRIVE_INTO_BLOCKED_NEIGHBOUR)
        elif action == acts.load:
            if g >= 0:
                hits.append(R.LOAD_FULL_GRIPPER)
            if (pos == 0 and line.ci_count == 0) or (is_machine and state == EMPTY):
                hits.append(R.LOAD_EMPTY_STATION)
            if is_machine and state in (PROCESSING, FAILED):
                hits.append(R.LOAD_UNFINISHED_MACHINE)
            if pos == last:
                hits.append(R.LOAD_AT_CONVEYOR_OUT)
            else:
                if self._products:
                    p = line.product(pos)
                    dests, outside = self._dests_by[p][pos], self._outside_by[p][pos]
                else:
                    dests, outside = self._dests[pos], self._outside[pos]
                if dests and all(line.machine[d] != EMPTY for d in dests):
                    hits.append(R.LOAD_NEXT_STEP_OCCUPIED)
                if outside:
                    hits.append(R.LOAD_NEXT_STEP_OUTSIDE_AREA)
        elif action == acts.unload:
            if g < 0:
                hits.append(R.UNLOAD_EMPTY_GRIPPER)
            if pos == 0:
                hits.append(R.UNLOAD_AT_CONVEYOR_IN)
            if is_machine and state != EMPTY:
                hits.append(R.UNLOAD_INTO_OCCUPIED)
            wrong_out = pos == last and g != line.n_steps
            wrong_machine = is_machine and (
                line.station_step[pos] != g
                or (
                    g >= 0
                    and self._products
                    and not self._accepts[line.gripper_product(self.loader)][pos]
                )
            )
            if g >= 0 and (wrong_out or wrong_machine):
                hits.append(R.UNLOAD_WRONG_STEP)
        on = self._on
        return [r for r in hits if on[r]]
