"""Observations: flat float32 vectors of 0/1 features, built into preallocated buffers.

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

Global observation (ablation; also the single-agent view's state): for every loader its
position, gripper, current action, drive target and blocked flag (as above, positions over its
own work area), then Conveyor_In's availability and every machine's state.

Names come from :meth:`describe`; feature names are unique. All features are 0 or 1, so the
space is ``Box(0, 1, (size,), float32)``.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from gantry_sb3.sim.backend import Kind, LineBackend

DRIVE = Kind.DRIVE

_KINDS = ("idle", "drive", "load", "unload", "wait")  # Kind + 1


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
        for s in stations:
            if s == 0:
                self.ci_off = feats.add([f"{names[0]}.available"])
            elif s != last:
                self.machines.append((s, feats.add([f"{names[s]}.{st}" for st in states])))

    def fill(self, line: LineBackend, buf: np.ndarray) -> None:
        if self.ci_off >= 0 and line.ci_count > 0:
            buf[self.ci_off] = 1.0
        machine = line.machine
        for s, off in self.machines:
            buf[off + machine[s]] = 1.0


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
        if gripper:
            grip = ["empty", *(f"step{k + 1}" for k in range(line.n_steps)), "finished"]
            self.grip_off = feats.add([f"{prefix}grip={g}" for g in grip]) + 1  # -1 = empty
        if action:
            self.kind_off = feats.add([f"{prefix}do={k}" for k in _KINDS]) + 1  # IDLE = -1
            self.target_off = feats.add([f"{prefix}target={names[s]}" for s in area])
        self.blocked_off = feats.add([f"{prefix}blocked"])

    def fill(self, line: LineBackend, buf: np.ndarray) -> None:
        j = self.loader
        buf[self.pos_off + line.loader_pos(j) - self.lo] = 1.0
        if self.grip_off >= 0:
            buf[self.grip_off + line.gripper(j)] = 1.0
        if self.kind_off >= 0:
            kind = line.loader_kind(j)
            buf[self.kind_off + kind] = 1.0
            if kind == DRIVE:
                buf[self.target_off + line.loader_target(j) - self.lo] = 1.0
        if line.loader_blocked(j):
            buf[self.blocked_off] = 1.0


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


def local_observation(line: LineBackend, loader: int) -> Observation:
    """Loader ``loader``'s local state (see the module docstring)."""
    feats = _Features()
    blocks: list = [_LoaderBlock(line, loader, feats, "", gripper=True, action=False)]
    for j in (loader - 1, loader + 1):
        if 0 <= j < line.n_loaders:
            blocks.append(_LoaderBlock(line, j, feats, f"L{j + 1}.", gripper=False, action=True))
    lo, hi = line.areas[loader]
    blocks.append(_StationBlock(line, range(lo, hi + 1), feats))
    return Observation(line, blocks, feats)


def global_observation(line: LineBackend) -> Observation:
    """The full line state: every loader, every station."""
    feats = _Features()
    blocks: list = []
    for j in range(line.n_loaders):
        blocks.append(_LoaderBlock(line, j, feats, f"L{j + 1}.", gripper=True, action=True))
    blocks.append(_StationBlock(line, range(line.n_stations), feats))
    return Observation(line, blocks, feats)


def make_observation(kind: str, line: LineBackend, loader: int) -> Observation:
    """``local`` or ``global`` observation for the view of ``loader``."""
    if kind == "local":
        return local_observation(line, loader)
    if kind == "global":
        return global_observation(line)
    raise ValueError(f"unknown observation {kind!r}; expected 'local' or 'global'")
