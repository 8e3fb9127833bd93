"""A reference client of gantry-sb3's HTTP interface: a small SimPy model of the study's line.

Copy it to connect your own simulator: it uses SimPy and the standard library (PyYAML too for
``--config``), not gantry-sb3. Conveyor_In, work steps of machines (3 x 2: Station_A/B, C/D,
E/F), Conveyor_Out on one track; I-loaders drive, load, unload and wait in their work areas and
never pass. When a loader needs a decision, the model sends the line's STATE to
``POST /v1/query_agent`` and carries out the answer; what it cannot carry out runs as a timed
no-op, reported as ``invalid`` at the next query. An episode is ``/v1/sim_start``, the queries,
``/v1/sim_end`` at the horizon.

    gantry-sb3 train -p exp2-restricted --listen 127.0.0.1:8765 --episodes 20    # terminal 1
    python examples/simpy_line.py --episodes 20                                  # terminal 2

The line (``EXP2_LINE``, the preset exp2-restricted, or ``--config FILE``'s ``line`` section) is
sent to the server as is; missing keys take the study's values (``DEFAULTS``) on both sides.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import random
import sys
from dataclasses import dataclass
from urllib.parse import urlsplit

import simpy

EXP2_LINE = {
    "steps": 3,
    "machines_per_step": 2,
    "loaders": [{"area": ["Conveyor_In", "Station_D"]}, {"area": ["Station_C", "Conveyor_Out"]}],
}
DEFAULTS = {  # the study's line: seconds, and the failure model (off unless enabled)
    "drive_overhead": 0.0, "load_time": 2.5, "unload_time": 2.5, "processing_times": 10.0,
    "processing_spread": 0.0, "arrival_interval": 10.0, "conveyor_in_capacity": 4,
    "wait_timeout": 10.0, "wait_wakes_on": "any", "idle_time": 1.0,
    "failures": {"enabled": False, "mtbf": 270.0, "mttr": 30.0, "erlang_k": 2},
}  # fmt: skip


class ProtocolError(Exception):
    """The server refused a request, or answered something outside the contract."""


# ---- the line's layout ---------------------------------------------------------------------


class Layout:
    """Stations, work steps, travel times and work areas of a line section."""

    def __init__(self, line: dict) -> None:
        failures = {**DEFAULTS["failures"], **line.get("failures", {})}
        self.cfg = cfg = {**DEFAULTS, **line, "failures": failures}
        per_step = cfg["machines_per_step"]
        machines = per_step if isinstance(per_step, list) else [per_step] * cfg["steps"]
        self.step = [None]  # work step of each station, 1-based; None for the conveyors
        for k, m in enumerate(machines):
            self.step += [k + 1] * m
        self.step.append(None)
        self.n = n = len(self.step)
        stations = [f"Station_{chr(65 + i)}" for i in range(n - 2)]  # up to Station_Z
        self.names = ["Conveyor_In", *stations, "Conveyor_Out"]

        def study_segment(i: int) -> float:  # travel time from station i to i + 1
            if i in (0, n - 2):
                return 1.5 if i == 0 else 2.0
            return 1.25 if self.step[i] == self.step[i + 1] else 1.75

        self.position = [0.0]  # travel time from Conveyor_In: a drive takes the difference
        for t in cfg.get("travel_times") or [study_segment(i) for i in range(n - 1)]:
            self.position.append(self.position[-1] + t)
        index = {name: s for s, name in enumerate(self.names)}
        self.areas = [(index[ld["area"][0]], index[ld["area"][1]]) for ld in cfg["loaders"]]
        self.starts: list[int] = []  # given, else the first free station of the area
        for ld, (lo, _) in zip(cfg["loaders"], self.areas, strict=True):
            first_free = max(lo, self.starts[-1] + 1) if self.starts else lo
            self.starts.append(index[ld["start"]] if ld.get("start") else first_free)
        times = cfg["processing_times"]
        self.processing = times if isinstance(times, list) else [times] * cfg["steps"]
        # Global action ids of the contract: drive to station 0..n-1, load, unload, wait
        self.LOAD, self.UNLOAD, self.WAIT = n, n + 1, n + 2


# ---- the simulation ------------------------------------------------------------------------


@dataclass
class Loader:
    index: int
    pos: int  # the station it stands at (while driving: the last one it left behind)
    area: tuple[int, int]
    kind: str = "idle"  # idle (asking for a decision), drive, load, unload, wait
    target: int | None = None
    blocked_by: int | None = None  # the neighbour whose station it cannot enter
    gripper: int | str | None = None  # the held workpiece's next step (1-based) or "finished"


@dataclass
class Machine:
    state: str = "empty"  # empty, processing, finished, failed
    ttf: float = float("inf")  # processing time left until its next failure


class SimPyLine:
    """One episode of the line in SimPy, its loaders asking ``agent`` for every decision."""

    def __init__(self, layout: Layout, agent: AgentClient, episode_id: str, seed: int) -> None:
        self.lay, self.cfg, self.agent, self.episode_id = layout, layout.cfg, agent, episode_id
        self.env = simpy.Environment()
        # Separate streams: one source's draws do not shift another's when decisions differ
        self.rng_arrival, self.rng_proc, self.rng_fail = (
            random.Random(f"{seed}-{s}") for s in "apf"
        )
        self.machines = {s: Machine() for s in range(1, layout.n - 1)}
        if self.cfg["failures"]["enabled"]:
            for m in self.machines.values():
                m.ttf = self.rng_fail.expovariate(1.0 / self.cfg["failures"]["mtbf"])
        self.queue = 0  # workpieces at Conveyor_In
        self.loaders = [Loader(i, s, layout.areas[i]) for i, s in enumerate(layout.starts)]
        self.occupant: list[int | None] = [None] * layout.n  # who stands at (or enters) a station
        for ld in self.loaders:
            self.occupant[ld.pos] = ld.index
        self.finished = self.scrapped = self.decisions = 0
        self.invalid = [0] * len(self.loaders)  # no-ops per loader
        self.changed = self.env.event()  # fires (with the station) at each observable change
        self.released = self.env.event()  # fires when a loader leaves a station
        self.room = self.env.event()  # fires when Conveyor_In has room again
        self.env.process(self.arrivals())
        for ld in self.loaders:
            self.env.process(self.loader_process(ld))

    def run(self, seconds: float) -> SimPyLine:
        self.env.run(until=seconds)  # requests due exactly at the horizon are not served
        return self

    def fire(self, name: str, value: int | None = None) -> None:
        """Trigger the event ``self.<name>`` (waking whoever waits for it) and renew it."""
        event = getattr(self, name)
        setattr(self, name, self.env.event())
        event.succeed(value)

    def notify(self, station: int) -> None:
        """An observable change at ``station``: it ends the waits it concerns."""
        self.fire("changed", station)

    # -- sources and machines
    def arrivals(self):
        interval = self.cfg["arrival_interval"]
        while True:
            while self.queue >= self.cfg["conveyor_in_capacity"]:
                yield self.room  # the source waits until a loader takes a workpiece
            self.queue += 1
            if self.queue == 1:
                self.notify(0)  # Conveyor_In becomes available
            dt = self.rng_arrival.uniform(*interval) if isinstance(interval, list) else interval
            yield self.env.timeout(dt)

    def processing(self, s: int):
        m, f = self.machines[s], self.cfg["failures"]
        p, spread = self.lay.processing[self.lay.step[s] - 1], self.cfg["processing_spread"]
        p = self.rng_proc.uniform(p - spread, p + spread) if spread else p
        if m.ttf < p:  # it fails after ttf seconds of processing; the repair scraps the part
            yield self.env.timeout(m.ttf)
            m.state = "failed"
            self.notify(s)
            repair = self.rng_fail.gammavariate(f["erlang_k"], f["mttr"] / f["erlang_k"])
            yield self.env.timeout(repair)  # Erlang(k) with mean mttr
            m.state, m.ttf = "empty", self.rng_fail.expovariate(1.0 / f["mtbf"])
            self.scrapped += 1
        else:
            m.ttf -= p
            yield self.env.timeout(p)
            m.state = "finished"
        self.notify(s)

    # -- loaders
    def state(self) -> dict:
        """STATE of the contract: every loader, every machine, Conveyor_In's queue."""
        names = self.lay.names
        return {
            "loaders": [
                {
                    "station": names[ld.pos],
                    "action": ld.kind,
                    "target": names[ld.target] if ld.target is not None else None,
                    "blocked": ld.blocked_by is not None,
                    "gripper": ld.gripper,
                }
                for ld in self.loaders
            ],
            "machines": {names[s]: m.state for s, m in self.machines.items()},
            "conveyor_in": {"queue": self.queue},
        }

    def loader_process(self, ld: Loader):
        outcome, step = "none", None
        while True:
            ld.kind, ld.target = "idle", None
            now, state = self.env.now, self.state()
            action = self.agent.query(self.episode_id, ld.index, now, outcome, step, state)
            self.decisions += 1
            outcome, step = yield from self.carry_out(ld, action)

    def carry_out(self, ld: Loader, action: int):
        """Run one action; return (outcome, work step of a correct unload)."""
        lay, cfg, now = self.lay, self.cfg, self.env.now
        lo, hi = ld.area
        if action < lay.n:
            ld.kind, ld.target = "drive", action
            if action == ld.pos or not lo <= action <= hi:
                ld.target = ld.pos  # a no-op: it does not move
                drive = cfg["drive_overhead"] + abs(lay.position[action] - lay.position[ld.pos])
                return (yield from self.no_op(ld, max(drive, cfg["idle_time"])))
            self.notify(ld.pos)
            yield from self.drive(ld, action)
            if self.env.now - now < cfg["idle_time"]:  # it could not move at all
                yield self.env.timeout(cfg["idle_time"] - (self.env.now - now))
            return "none", None
        if action == lay.WAIT:
            ld.kind = "wait"
            self.notify(ld.pos)
            blocking = self.is_blocking(ld)
            timeout = self.env.timeout(cfg["wait_timeout"])
            while True:
                change = self.changed
                fired = yield timeout | change
                if timeout in fired:
                    break
                area_only = cfg["wait_wakes_on"] == "area"
                if self.env.now > now and (not area_only or lo <= change.value <= hi):
                    break
            return ("wait_blocking" if blocking or self.is_blocking(ld) else "none"), None
        s, machine = ld.pos, self.machines.get(ld.pos)
        if action == lay.LOAD:
            ld.kind = "load"
            ok = ld.gripper is None and (
                (s == 0 and self.queue > 0) or (machine is not None and machine.state == "finished")
            )
            if not ok:
                return (yield from self.no_op(ld, cfg["load_time"]))
            self.notify(s)
            yield self.env.timeout(cfg["load_time"])
            if s == 0:
                self.queue -= 1
                self.fire("room")
                ld.gripper = 1
            else:
                machine.state = "empty"
                nxt = lay.step[s] + 1
                ld.gripper = nxt if nxt <= len(lay.processing) else "finished"
            return "load", None
        ld.kind = "unload"
        deliver = s == lay.n - 1 and ld.gripper == "finished"
        into = machine is not None and machine.state == "empty" and ld.gripper == lay.step[s]
        if not (deliver or into):
            return (yield from self.no_op(ld, cfg["unload_time"]))
        self.notify(s)
        yield self.env.timeout(cfg["unload_time"])
        ld.gripper = None
        if deliver:
            self.finished += 1
            return "deliver", None
        machine.state = "processing"  # now, not when the process starts: the next query shows it
        self.env.process(self.processing(s))
        return "unload", lay.step[s]

    def no_op(self, ld: Loader, seconds: float):
        self.invalid[ld.index] += 1
        self.notify(ld.pos)
        yield self.env.timeout(seconds)
        return "invalid", None

    def is_blocking(self, ld: Loader) -> bool:
        return any(other.blocked_by == ld.index for other in self.loaders)

    def drive(self, ld: Loader, target: int):
        """Station by station: enter the next one only when no neighbour stands at or enters
        it, so loaders never meet and never pass. Of two loaders blocked by each other, the
        second one ends its drive where it is (it asks for a new decision)."""
        if self.cfg["drive_overhead"]:
            yield self.env.timeout(self.cfg["drive_overhead"])
        direction = 1 if target > ld.pos else -1
        while ld.pos != target:
            nxt = ld.pos + direction
            while self.occupant[nxt] is not None:
                other = self.loaders[self.occupant[nxt]]
                if other.blocked_by == ld.index:  # head-on: this one gives way
                    self.set_blocked(ld, None)
                    return
                self.set_blocked(ld, other.index)
                yield self.released
            self.set_blocked(ld, None)
            self.occupant[nxt] = ld.index
            yield self.env.timeout(abs(self.lay.position[nxt] - self.lay.position[ld.pos]))
            self.occupant[ld.pos], ld.pos = None, nxt
            self.fire("released")  # wake the loaders blocked in front of the station left

    def set_blocked(self, ld: Loader, by: int | None) -> None:
        if ld.blocked_by != by:
            ld.blocked_by = by
            self.notify(ld.pos)


# ---- the agent server --------------------------------------------------------------------


class AgentClient:
    """The contract's three routes over one keep-alive connection (or the tests' ``transport``)."""

    def __init__(self, url: str, token: str | None = None, transport=None) -> None:
        auth = {"Authorization": f"Bearer {token}"} if token else {}
        self.headers = {"Content-Type": "application/json", **auth}
        u = urlsplit(url)  # one connection, one request at a time: every decision waits
        self.http, self.path = http.client.HTTPConnection(u.netloc, timeout=30), u.path.rstrip("/")
        self.send = transport or self.send_http
        self.n_actions = 0

    def send_http(self, route: str, body: bytes, headers: dict) -> tuple[int, str, str]:
        self.http.request("POST", self.path + route, body, headers)
        r = self.http.getresponse()
        return r.status, r.getheader("content-type", ""), r.read().decode()

    def post(self, route: str, body: dict) -> dict:
        try:
            status, kind, text = self.send(route, json.dumps(body).encode(), self.headers)
        except (OSError, http.client.HTTPException) as exc:
            self.http.close()
            raise ProtocolError(f"{route}: {exc}") from exc
        if status >= 400:  # the reason: {"error": ...}, else the body's text
            reason = json.loads(text).get("error", text) if "json" in kind else text
            raise ProtocolError(f"{route}: {status} {' '.join(str(reason).split())}")
        return json.loads(text)

    def start(self, line: dict, seed: int, layout: Layout) -> dict:
        answer = self.post("/v1/sim_start", {"line": line, "seed": seed})
        if answer.get("stations") != layout.names:
            raise ProtocolError(f"the server's stations {answer.get('stations')} are not ours")
        self.n_actions = layout.n + 3
        return answer  # episode, stations, actions (and, from gantry-sb3, episode_seconds)

    def query(self, episode: str, loader: int, time: float, outcome: str, step, state) -> int:
        body = {"episode": episode, "loader": loader, "time": time, "last_outcome": outcome,
                "last_step": step, "state": state}  # fmt: skip
        action = self.post("/v1/query_agent", body).get("action")
        if not isinstance(action, int) or not 0 <= action < self.n_actions:
            raise ProtocolError(
                f"/v1/query_agent: action {action!r} is not 0..{self.n_actions - 1}"
            )
        return action

    def end(self, episode: str, time: float, sim: SimPyLine) -> dict:
        body = {"episode": episode, "time": time, "finished": sim.finished}
        return self.post("/v1/sim_end", {**body, "destroyed": sim.scrapped})  # destroyed: added


def run_episodes(args: argparse.Namespace, transport=None) -> list[float]:
    """Play ``args.episodes`` episodes against the server; the server's throughput of each."""
    line = EXP2_LINE
    if args.config:
        import yaml

        with open(args.config, encoding="utf-8") as f:
            line = (yaml.safe_load(f) or {}).get("line")
        if not isinstance(line, dict):
            raise ValueError(f"{args.config} has no line section")
    layout = Layout(line)
    agent = AgentClient(args.url, args.token, transport)
    results = []
    with contextlib.closing(agent.http):
        for k in range(args.episodes):
            started = agent.start(line, args.seed + k, layout)
            # The episode's length: --hours, else what the server expects, else 20 minutes
            seconds = args.hours * 3600.0 if args.hours else started.get("episode_seconds") or 1200
            sim = SimPyLine(layout, agent, started["episode"], args.seed + k).run(seconds)
            ended = agent.end(started["episode"], seconds, sim)
            results.append(float(ended["throughput_per_hour"]))
            print(f"episode {k + 1}/{args.episodes}: {sim.finished} parts in {seconds / 3600:g} h "
                  f"({results[-1]:.1f}/h), {sim.decisions} decisions, invalid {sim.invalid}, "
                  f"scrapped {sim.scrapped}", flush=True)  # fmt: skip
            if ended.get("next_episode") is False:  # the server's budget is spent
                break
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8765", help="the agent server")
    parser.add_argument("--token", default=None, help="bearer token, if the server asks for one")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--hours", type=float, help="hours per episode (default: the server's)")
    parser.add_argument("--seed", type=int, default=0, help="episode k uses seed + k")
    parser.add_argument("--config", help="a YAML file whose line section replaces EXP2_LINE")
    args = parser.parse_args(argv)
    if args.episodes < 1 or (args.hours is not None and not args.hours > 0):
        print("error: --episodes must be at least 1 and --hours positive", file=sys.stderr)
        return 2
    try:
        run_episodes(args)
    except (ProtocolError, OSError, ValueError, KeyError) as exc:
        what = f"the server's answer lacks {exc}" if isinstance(exc, KeyError) else exc
        print(f"error: {what}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
