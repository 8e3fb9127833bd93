"""Observations: flat float32 vectors of features in [0, 1], built into preallocated buffers.

Local observation of loader i (the study's per-agent state), in this order:
  own position        one-hot over the stations of i's work area            ``pos=<station>``
  own gripper         one-hot: empty, next step 1..K, finished               ``grip=...``
  own blocked flag                                                           ``blocked``
  per neighbour (left, then right; a loader without that neighbour has no block):
    position          one-hot over the neighbour's work area                 ``L<j>.pos=...``
    current action    one-hot kind: idle, drive, load, unload, wait          ``L<j>.do=...``
    drive target      one-hot over the neighbour's work area (zeros unless driving)
    blocked flag                                                             ``L<j>.blocked``
  per station of i's work area, left to right:
    Conveyor_In       1 if a workpiece is queued (its availability)          ``Conveyor_In.available``
    machine           one-hot empty, processing, finished (+ failed when failures are on)
    Conveyor_Out      nothing (it always accepts)

On a line with two or more products the workpiece features carry the product, one-hot over
``line.products`` (all zeros where there is no workpiece): after the own gripper
``grip.product=<name>``, after Conveyor_In's availability its queue head's
``Conveyor_In.product=<name>``, after each machine's state its workpiece's
``<machine>.product=<name>``. The gripper's "next step" follows the product's route.

Global observation (ablation; also the single-agent view's state): for every loader its
position, gripper, current action, drive target and blocked flag (as above, positions over its
own work area), then Conveyor_In's availability and every machine's state.

Anticipating observation (``EnvConfig.observation: anticipating``): the local observation,
then the times it cannot show (the single-agent view, with this option, adds every loader's
remaining action time, the queue and every machine's remaining time to its global observation):
  per neighbour (left, then right):
    remaining action  (planned end of its action - now) / longest action     ``L<j>.remaining``
    brings            1 if it holds a workpiece it can unload in i's area    ``L<j>.brings``
  Conveyor_In         queue length / conveyor_in_capacity (in i's area)      ``Conveyor_In.queue``
  per machine of i's work area, left to right:
    remaining         (expected finish - now) / longest processing time      ``<machine>.remaining``
                      while processing; 1 while failed (the repair time is random and not
                      readable: "not soon"); 0 when empty or finished
Scales come from the line: the longest processing time is the largest step time (of any
product) plus the processing spread; the longest action (:func:`longest_action`) the largest of
load, unload, wait timeout, idle time and the drive overhead plus the longest drive (over the
track, or across a work area with one stop). On the built-in line no value needs clipping; every
value is clipped to [0, 1] all the same (another backend's times). The remaining action time is
the backend's :meth:`~gantry_sb3.sim.backend.LineBackend.action_end` (a wait: its timeout; a
drive: arrival through its planned stop, a blocked one as if its way cleared now); an idle
neighbour reads 0. "Brings" shows a hand-over before it happens: a station of the next step of
the neighbour's workpiece (or Conveyor_Out once finished) lies in both areas and takes its
product.

Names come from :meth:`describe`; feature names are unique. Features lie in [0, 1] (the local
and global ones are 0 or 1), so the space is ``Box(0, 1, (size,), float32)``.
"""

from __future__ import annotations

from typing import get_args

import numpy as np
from gymnasium import spaces

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.sim.backend import Kind, LineBackend, MachineState

DRIVE = Kind.DRIVE

_KINDS = ("idle", "drive", "load", "unload", "wait")  # Kind + 1

PROCESSING, FAILED = MachineState.PROCESSING, MachineState.FAILED

#: Observation kinds by name: the values of ``EnvConfig.observation``, defined there.
KINDS: tuple[str, ...] = get_args(EnvConfig.model_fields["observation"].annotation)


class _Features:
    """A growing list of named features; hands out each block's offset."""

    def __init__(self) -> None:
        self.names: list[str] = []

    def add(self, names: list[str]) -> int:
        off = len(self.names)
        self.names.extend(names)
        return off


class _StationBlock:
    """The states of a range of stations: CI availability, machine states, nothing for CO."""

    def __init__(self, line: LineBackend, stations: range, feats: _Features) -> None:
        self.ci_off = -1
        self.machines: list[tuple[int, int]] = []  # (station, offset of its one-hot)
        states = ["empty", "processing", "finished"]
        if line.layout.failures:
            states.append("failed")
        last = line.n_stations - 1
        names = line.station_names
        products = _product_names(line)
        self.products: list[tuple[int, int]] = []  # (station, offset of its product one-hot)
        for s in stations:
            if s == 0:
                self.ci_off = feats.add([f"{names[0]}.available"])
            elif s != last:
                self.machines.append((s, feats.add([f"{names[s]}.{st}" for st in states])))
            if products and s != last:
                self.products.append((s, feats.add([f"{names[s]}.product={p}" for p in products])))

    def fill(self, line: LineBackend, buf: np.ndarray) -> None:
        if self.ci_off >= 0 and line.ci_count > 0:
            buf[self.ci_off] = 1.0
        machine = line.machine
        for s, off in self.machines:
            buf[off + machine[s]] = 1.0
        for s, off in self.products:
            p = line.product(s)
            if p >= 0:
                buf[off + p] = 1.0


def _product_names(line: LineBackend) -> list[str]:
    """The products a workpiece feature tells apart: none on a line with fewer than two."""
    layout = line.layout
    return list(layout.product_names) if layout.has_products and layout.n_products > 1 else []


class _LoaderBlock:
    """One loader: position, gripper content (own or global view), current action (others), blocked.

    A loader's position and drive target always lie in its work area, so one-hots span only that.
    """

    def __init__(
        self,
        line: LineBackend,
        loader: int,
        feats: _Features,
        prefix: str,
        gripper: bool,
        action: bool,
    ) -> None:
        self.loader = loader
        self.lo, hi = line.areas[loader]
        names = line.station_names
        area = range(self.lo, hi + 1)
        self.pos_off = feats.add([f"{prefix}pos={names[s]}" for s in area])
        self.grip_off = self.kind_off = self.target_off = -1
        self.product_off = -1
        if gripper:
            grip = ["empty", *(f"step{k + 1}" for k in range(line.n_steps)), "finished"]
            self.grip_off = feats.add([f"{prefix}grip={g}" for g in grip]) + 1  # -1 = empty
            products = _product_names(line)
            if products:
                self.product_off = feats.add([f"{prefix}grip.product={p}" for p in products])
        if action:
            self.kind_off = feats.add([f"{prefix}do={k}" for k in _KINDS]) + 1  # IDLE = -1
            self.target_off = feats.add([f"{prefix}target={names[s]}" for s in area])
        self.blocked_off = feats.add([f"{prefix}blocked"])

    def fill(self, line: LineBackend, buf: np.ndarray) -> None:
        j = self.loader
        buf[self.pos_off + line.loader_pos(j) - self.lo] = 1.0
        if self.grip_off >= 0:
            buf[self.grip_off + line.gripper(j)] = 1.0
            if self.product_off >= 0:
                p = line.gripper_product(j)
                if p >= 0:
                    buf[self.product_off + p] = 1.0
        if self.kind_off >= 0:
            kind = line.loader_kind(j)
            buf[self.kind_off + kind] = 1.0
            if kind == DRIVE:
                buf[self.target_off + line.loader_target(j) - self.lo] = 1.0
        if line.loader_blocked(j):
            buf[self.blocked_off] = 1.0


class _TimingBlock:
    """Remaining times and queue lengths (the anticipating features, see the module docstring).

    ``stations``: whose Conveyor_In queue and machine times to show; ``loaders``: whose remaining
    action time; ``area``: the observing loader's work area, for the "brings" flags of those
    loaders (None: no flags, as in the global view, which shows every gripper).
    """

    def __init__(
        self,
        line: LineBackend,
        stations: range,
        loaders: list[int],
        area: tuple[int, int] | None,
        feats: _Features,
    ) -> None:
        layout = line.layout
        cfg = layout.config
        names = line.station_names
        last = line.n_stations - 1
        self.action_scale = 1.0 / longest_action(line)
        longest_processing = max(max(times) for times in cfg.product_processing_times)
        self.processing_scale = 1.0 / (longest_processing + cfg.processing_spread)
        self.ci_scale = 1.0 / cfg.conveyor_in_capacity
        self.products = layout.has_products
        # (loader, offset, offset of its brings flag, the flag by gripper value + 1 and product)
        self.loaders: list[tuple[int, int, int, list[list[bool]]]] = []
        for j in loaders:
            off = feats.add([f"L{j + 1}.remaining"])
            brings_off, brings = -1, []
            if area is not None:
                brings_off = feats.add([f"L{j + 1}.brings"])
                brings = _unloads_into(line, line.areas[j], area)
            self.loaders.append((j, off, brings_off, brings))
        self.ci_off = -1
        self.machines: list[tuple[int, int]] = []  # (station, offset)
        for s in stations:
            if s == 0:
                self.ci_off = feats.add([f"{names[0]}.queue"])
            elif s != last:
                self.machines.append((s, feats.add([f"{names[s]}.remaining"])))

    def fill(self, line: LineBackend, buf: np.ndarray) -> None:
        now = line.time
        for j, off, brings_off, brings in self.loaders:
            buf[off] = min(max((line.action_end(j) - now) * self.action_scale, 0.0), 1.0)
            if brings_off >= 0:
                g = line.gripper(j)
                if g >= 0 and brings[g + 1][line.gripper_product(j) if self.products else 0]:
                    buf[brings_off] = 1.0
        if self.ci_off >= 0:
            buf[self.ci_off] = min(line.ci_count * self.ci_scale, 1.0)
        if self.machines:
            machine = line.machine
            finish = line.expected_finish
            scale = self.processing_scale
            for s, off in self.machines:
                state = machine[s]
                if state == PROCESSING:
                    buf[off] = min(max((finish[s] - now) * scale, 0.0), 1.0)
                elif state == FAILED:
                    buf[off] = 1.0


def longest_action(line: LineBackend) -> float:
    """The scale of the remaining action times: the longest a loader's action can still take.

    The largest of load, unload, the wait timeout, the idle time, a drive (or a no-op drive)
    over the whole track and a drive across a work area that stops once on the way (with
    kinematics two profiles can take longer than one over the track), each drive with its
    overhead.
    """
    cfg = line.layout.config
    travel = line.travel_time
    drives = [travel(0, line.n_stations - 1)]
    for lo, hi in line.areas:
        drives.extend(travel(lo, s) + travel(s, hi) for s in range(lo, hi + 1))
    return max(
        cfg.load_time,
        cfg.unload_time,
        cfg.wait_timeout,
        cfg.idle_time,
        cfg.drive_overhead + max(drives),
    )


def _unloads_into(
    line: LineBackend, own: tuple[int, int], other: tuple[int, int]
) -> list[list[bool]]:
    """``[gripper value + 1][product]`` (gripper: empty, next step 1..K, finished): whether a
    loader of area ``own`` can unload such a workpiece at a station that also lies in area
    ``other`` (one of that step that takes the product)."""
    layout = line.layout
    both = range(max(own[0], other[0]), min(own[1], other[1]) + 1)
    last = line.n_stations - 1
    steps = [*range(line.n_steps), line.n_steps]  # n_steps: finished, for Conveyor_Out
    flags = [[False] * layout.n_products]  # empty gripper
    for k in steps:
        flags.append(
            [
                any(
                    (s == last if k == line.n_steps else line.station_step[s] == k) and accepts[s]
                    for s in both
                )
                for accepts in layout.accepts
            ]
        )
    return flags


class Observation:
    """Builds one kind of observation of a line into a reused buffer."""

    def __init__(self, line: LineBackend, blocks: list, feats: _Features) -> None:
        self.line = line
        self._blocks = blocks
        self._names = feats.names
        self.size = len(feats.names)
        self._buf = np.zeros(self.size, dtype=np.float32)
        self.space = spaces.Box(0.0, 1.0, (self.size,), dtype=np.float32)

    def describe(self) -> list[str]:
        """Feature names, in vector order."""
        return list(self._names)

    def build(self) -> np.ndarray:
        """The observation of the line's current state (a fresh array the caller may keep)."""
        buf = self._buf
        buf.fill(0.0)
        line = self.line
        for block in self._blocks:
            block.fill(line, buf)
        return buf.copy()


def local_observation(line: LineBackend, loader: int, anticipating: bool = False) -> Observation:
    """Loader ``loader``'s local state, with ``anticipating`` its times after it (see the
    module docstring)."""
    feats = _Features()
    blocks: list = [_LoaderBlock(line, loader, feats, "", gripper=True, action=False)]
    neighbours = [j for j in (loader - 1, loader + 1) if 0 <= j < line.n_loaders]
    for j in neighbours:
        blocks.append(_LoaderBlock(line, j, feats, f"L{j + 1}.", gripper=False, action=True))
    lo, hi = area = line.areas[loader]
    blocks.append(_StationBlock(line, range(lo, hi + 1), feats))
    if anticipating:
        blocks.append(_TimingBlock(line, range(lo, hi + 1), neighbours, area, feats))
    return Observation(line, blocks, feats)


def global_observation(line: LineBackend, anticipating: bool = False) -> Observation:
    """The full line state: every loader, every station; with ``anticipating`` every loader's
    remaining action time, Conveyor_In's queue and every machine's remaining time after it."""
    feats = _Features()
    blocks: list = []
    for j in range(line.n_loaders):
        blocks.append(_LoaderBlock(line, j, feats, f"L{j + 1}.", gripper=True, action=True))
    stations = range(line.n_stations)
    blocks.append(_StationBlock(line, stations, feats))
    if anticipating:
        blocks.append(_TimingBlock(line, stations, list(range(line.n_loaders)), None, feats))
    return Observation(line, blocks, feats)


def make_observation(kind: str, line: LineBackend, loader: int) -> Observation:
    """The observation of kind ``kind`` (one of :data:`KINDS`) for the view of ``loader``."""
    if kind == "local":
        return local_observation(line, loader)
    if kind == "global":
        return global_observation(line)
    if kind == "anticipating":
        return local_observation(line, loader, anticipating=True)
    raise ValueError(f"unknown observation {kind!r}; expected one of {', '.join(KINDS)}")
