"""The SimPy reference client (examples/simpy_line.py) against a fake agent server.

The fake server (an httpx MockTransport, behind the client's ``transport``) checks every request against the contract of issue 15
(docs/bridge.md): the bodies' fields and types, STATE, and that each reported outcome is what
the previous answer could achieve in the previous STATE. It answers random actions, or a small
rule on STATE alone, whose throughput is compared with the same rule on the built-in line. The
last test drives `gantry-sb3 train --listen` itself over loopback.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import random
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("simpy", reason="the SimPy client needs simpy (pip install simpy)")
httpx = pytest.importorskip("httpx", reason="the SimPy client needs httpx (pip install httpx)")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "simpy_line.py"
OUTCOMES = {"none", "load", "unload", "deliver", "wait_blocking", "invalid"}
KINDS = {"idle", "drive", "load", "unload", "wait"}
MACHINE_STATES = {"empty", "processing", "finished", "failed"}


def load_client() -> Any:
    spec = importlib.util.spec_from_file_location("simpy_line", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["simpy_line"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


client = load_client()

Policy = Callable[[dict[str, Any], int, "Line"], int]


class Line:
    """What the server side knows of the line: names, steps and areas, from the YAML section
    (parsed with gantry-sb3's own config, not the client's)."""

    def __init__(self, section: dict[str, Any]) -> None:
        from gantry_sb3.config.line import LineConfig

        cfg = LineConfig.model_validate(section)
        self.names = cfg.station_names
        self.n = len(self.names)
        self.steps = cfg.steps
        # 1-based work step of each station, None for the conveyors
        self.step = [k + 1 if k >= 0 else None for k in cfg.station_steps]
        self.areas = cfg.areas
        self.load_time, self.unload_time = cfg.load_time, cfg.unload_time


def via(transport: Any) -> Callable[[str, bytes, dict[str, str]], tuple[int, str, str]]:
    """The client's ``transport`` (route, body, headers) -> (status, content type, text) over an
    httpx transport: the request as the client's HTTP connection would send it."""
    http = httpx.Client(base_url="http://agent", transport=transport)

    def send(route: str, body: bytes, headers: dict[str, str]) -> tuple[int, str, str]:
        r = http.post(route, content=body, headers=headers)
        return r.status_code, r.headers.get("content-type", ""), r.text

    return send


def expect(condition: bool, what: str) -> None:
    if not condition:
        raise AssertionError(f"contract: {what}")


def check_state(state: Any, line: Line) -> None:
    expect(set(state) == {"loaders", "machines", "conveyor_in"}, f"STATE keys {sorted(state)}")
    loaders = state["loaders"]
    expect(len(loaders) == len(line.areas), "one STATE entry per loader")
    positions = []
    for i, ld in enumerate(loaders):
        expect(set(ld) == {"station", "action", "target", "blocked", "gripper"}, f"loader {ld}")
        expect(ld["station"] in line.names and ld["action"] in KINDS, f"loader {i}: {ld}")
        expect(ld["target"] is None or ld["target"] in line.names, f"target {ld['target']}")
        expect(isinstance(ld["blocked"], bool), "blocked is a bool")
        g = ld["gripper"]
        expect(
            g is None or g == "finished" or (type(g) is int and 1 <= g <= line.steps),
            f"gripper {g!r}",
        )
        pos = line.names.index(ld["station"])
        lo, hi = line.areas[i]
        expect(lo <= pos <= hi, f"loader {i} at {ld['station']}, outside its area")
        positions.append(pos)
    expect(positions == sorted(set(positions)), f"loaders meet or pass: {positions}")
    machines = state["machines"]
    expect(list(machines) == line.names[1:-1], f"machines {list(machines)}")
    expect(set(machines.values()) <= MACHINE_STATES, f"machine states {machines}")
    queue = state["conveyor_in"]["queue"]
    expect(set(state["conveyor_in"]) == {"queue"} and type(queue) is int and queue >= 0, "queue")


class FakeServer:
    """The contract's three routes, checking every request; ``policy`` answers the queries."""

    def __init__(self, policy: Policy, budget: int | None = None) -> None:
        self.policy = policy
        self.budget = budget  # episodes the server takes (None: any number)
        self.line: Line | None = None
        self.episodes: dict[str, dict[str, Any]] = {}
        self.queries = 0
        self.outcomes: dict[str, int] = dict.fromkeys(OUTCOMES, 0)
        self.transport = via(httpx.MockTransport(self.handle))

    def handle(self, request: Any) -> Any:
        expect(request.method == "POST", "every route is a POST")
        expect(request.headers["content-type"] == "application/json", "JSON bodies")
        body = json.loads(request.content)
        route = {
            "/v1/sim_start": self.sim_start,
            "/v1/query_agent": self.query_agent,
            "/v1/sim_end": self.sim_end,
        }[request.url.path]
        return httpx.Response(200, json=route(body))

    def sim_start(self, body: dict[str, Any]) -> dict[str, Any]:
        expect(set(body) == {"line", "seed"}, f"sim_start keys {sorted(body)}")
        expect(body["seed"] is None or type(body["seed"]) is int, "seed")
        self.line = line = Line(body["line"])
        episode = f"ep{len(self.episodes)}"
        self.episodes[episode] = {"last": {}, "delivered": 0, "open": True}
        names = line.names
        actions = [
            [*(f"drive {names[s]}" for s in range(lo, hi + 1)), "load", "unload", "wait"]
            for lo, hi in line.areas
        ]
        # episode_seconds: one of gantry-sb3's added fields, which a client may ignore
        return {"episode": episode, "stations": names, "actions": actions, "episode_seconds": 900}

    def query_agent(self, body: dict[str, Any]) -> dict[str, Any]:
        keys = {"episode", "loader", "time", "last_outcome", "last_step", "state"}
        expect(set(body) == keys, f"query_agent keys {sorted(body)}")
        line = self.line
        assert line is not None
        ep = self.episodes[body["episode"]]
        expect(ep["open"], "query after sim_end")
        i, t, outcome, step = body["loader"], body["time"], body["last_outcome"], body["last_step"]
        expect(type(i) is int and 0 <= i < len(line.areas), f"loader {i}")
        expect(isinstance(t, (int, float)) and t >= 0, f"time {t}")
        expect(outcome in OUTCOMES, f"last_outcome {outcome}")
        state = body["state"]
        check_state(state, line)
        me = state["loaders"][i]
        expect(me["action"] == "idle", "the asking loader is idle")
        expect((step is not None) == (outcome == "unload"), "last_step only for an unload")
        previous = ep["last"].get(i)
        if previous is None:
            expect(outcome == "none" and t == 0.0, "every loader's first query is at 0, 'none'")
        else:
            self.check_outcome(line, i, previous, t, outcome, step, me, state["machines"])
        if outcome == "deliver":
            ep["delivered"] += 1
        self.outcomes[outcome] += 1
        self.queries += 1
        action = self.policy(state, i, line)
        ep["last"][i] = (t, action, state)
        return {"action": action, "name": str(action)}

    @staticmethod
    def check_outcome(
        line: Line,
        i: int,
        previous: Any,
        t: float,
        outcome: str,
        step: Any,
        me: Any,
        machines: dict[str, str],
    ) -> None:
        t0, action, before = previous
        was = before["loaders"][i]
        expect(t > t0, f"loader {i}: every action takes time ({t0} -> {t})")
        pos = line.names.index(was["station"])
        lo, hi = line.areas[i]
        n = line.n
        if action < n:  # drive
            if action == pos or not lo <= action <= hi:
                expect(outcome == "invalid", f"drive {action} from {pos} is invalid, got {outcome}")
            else:
                expect(outcome == "none", f"a drive achieves nothing to reward, got {outcome}")
                expect(me["gripper"] == was["gripper"], "a drive keeps the gripper")
        elif action == n:  # load
            if was["gripper"] is not None:
                expect(outcome == "invalid", "load with a full gripper is invalid")
            if outcome == "load":
                expect(was["gripper"] is None and me["gripper"] is not None, "load fills it")
                expect(t - t0 >= line.load_time - 1e-9, "a load takes load_time")
            if pos == 0 and was["gripper"] is None and before["conveyor_in"]["queue"] > 0:
                expect(outcome == "load", "load at a non-empty Conveyor_In succeeds")
        elif action == n + 1:  # unload
            if was["gripper"] is None:
                expect(outcome == "invalid", "unload with an empty gripper is invalid")
            if outcome in ("unload", "deliver"):
                expect(me["gripper"] is None, "unload empties the gripper")
                expect(t - t0 >= line.unload_time - 1e-9, "an unload takes unload_time")
            if outcome == "unload":
                expect(step == line.step[pos] == was["gripper"], f"last_step {step} at {pos}")
                # At the unload's own query, as on the built-in line (the server's mirror takes
                # this query as the start of processing).
                expect(machines[was["station"]] == "processing", "processing from the unload on")
            if outcome == "deliver":
                expect(pos == n - 1 and was["gripper"] == "finished", "deliver at Conveyor_Out")
        else:  # wait
            expect(outcome in ("none", "wait_blocking"), f"a wait gives {outcome}")

    def sim_end(self, body: dict[str, Any]) -> dict[str, Any]:
        added = {"final_outcomes", "destroyed", "blocked_seconds"}
        expect(
            {"episode", "time", "finished"} <= set(body) <= {"episode", "time", "finished", *added},
            f"sim_end keys {sorted(body)}",
        )
        expect(type(body.get("destroyed", 0)) is int, "destroyed")
        ep = self.episodes[body["episode"]]
        assert self.line is not None
        # Parts delivered at the very end are reported by no further query
        delivered = ep["delivered"]
        expect(delivered <= body["finished"] <= delivered + len(self.line.areas), "finished")
        ep["open"] = False
        ep["time"] = body["time"]
        return {
            "episode": body["episode"],
            "throughput_per_hour": body["finished"] * 3600.0 / body["time"],
            "next_episode": self.budget is None or len(self.episodes) < self.budget,
        }


def random_policy(seed: int) -> Policy:
    rng = random.Random(seed)
    return lambda state, i, line: rng.randrange(line.n + 3)


def rule_policy(state: dict[str, Any], i: int, line: Line) -> int:
    """Fetch the nearest workpiece that has a free destination in the area, deliver it to the
    nearest one; give way to a blocked neighbour; else wait. Reads STATE only."""
    me, names, n = state["loaders"][i], line.names, line.n
    lo, hi = line.areas[i]
    pos = names.index(me["station"])
    machines = state["machines"]
    others = {names.index(ld["station"]) for j, ld in enumerate(state["loaders"]) if j != i}

    def free_for(step: Any) -> list[int]:
        if step == "finished" or step == line.steps + 1:
            return [n - 1] if hi == n - 1 else []
        return [
            s for s in range(lo, hi + 1) if line.step[s] == step and machines[names[s]] == "empty"
        ]

    def go(stations: list[int], then: int) -> int | None:
        reachable = [s for s in stations if s not in others]
        if not reachable:
            return None
        best = min(reachable, key=lambda s: abs(s - pos))
        return then if best == pos else best

    if me["gripper"] is not None:
        choice = go(free_for(me["gripper"]), n + 1)
    else:
        sources = [0] if lo == 0 and state["conveyor_in"]["queue"] and free_for(1) else []
        sources += [
            s
            for s in range(max(lo, 1), min(hi, n - 2) + 1)
            if machines[names[s]] == "finished" and free_for(line.step[s] + 1)
        ]
        choice = go(sources, n)
    if choice is not None:
        return choice
    for j in (i - 1, i + 1):  # a neighbour blocked by this loader: step out of its way
        if 0 <= j < len(state["loaders"]) and state["loaders"][j]["blocked"]:
            away = pos + (1 if j < i else -1)
            if lo <= away <= hi:
                return away
    return n + 2


def play(
    policy: Policy, hours: float, episodes: int = 1, seed: int = 0
) -> tuple[FakeServer, list[float]]:
    server = FakeServer(policy)
    args = argparse.Namespace(
        url="http://agent", token=None, episodes=episodes, hours=hours, seed=seed, config=None
    )
    return server, client.run_episodes(args, server.transport)


def test_random_answers_keep_to_the_contract(capsys: pytest.CaptureFixture[str]) -> None:
    server, results = play(random_policy(1), hours=0.5, episodes=2)
    assert len(results) == 2 and len(server.episodes) == 2
    assert not any(ep["open"] for ep in server.episodes.values())
    assert server.queries > 1000
    # Random global actions: many can't be carried out, and each such one is reported
    assert server.outcomes["invalid"] > server.queries / 10
    assert server.outcomes["load"] > 0 and server.outcomes["unload"] > 0
    assert "episode 2/2" in capsys.readouterr().out


def test_failures_and_another_line_keep_to_the_contract(tmp_path: Path) -> None:
    config = tmp_path / "line.yaml"
    config.write_text(
        "line:\n  steps: 2\n  machines_per_step: [1, 3]\n  processing_spread: 2.0\n"
        "  arrival_interval: [6.0, 14.0]\n  failures: {enabled: true, mtbf: 60.0, mttr: 20.0}\n"
        "  loaders:\n    - {area: [Conveyor_In, Station_C]}\n"
        "    - {area: [Station_B, Conveyor_Out]}\n"
    )
    server = FakeServer(rule_policy)
    args = argparse.Namespace(
        url="http://agent", token="s3cret", episodes=1, hours=1.0, seed=3, config=str(config)
    )
    seen = []
    transport = via(
        httpx.MockTransport(
            lambda r: seen.append(r.headers.get("authorization")) or server.handle(r)
        )
    )
    client.run_episodes(args, transport)
    assert set(seen) == {"Bearer s3cret"}
    assert server.outcomes["deliver"] > 0


def test_the_rule_runs_the_line_as_on_the_built_in_one() -> None:
    """The same rule on STATE, on the SimPy line and on gantry-sb3's own: similar throughput,
    below the proven bound. The two simulators are written apart (the SimPy one moves station
    by station), so they agree only roughly."""
    from gantry_sb3.config.line import LineConfig
    from gantry_sb3.sim import make_line, run_episode
    from gantry_sb3.sim.bound import throughput_bound

    hours = 1.0
    server, results = play(rule_policy, hours=hours)
    simpy_rate = results[0]

    cfg = LineConfig.model_validate(client.EXP2_LINE)
    line = Line(client.EXP2_LINE)
    builtin = make_line(cfg, 0)
    builtin.reset(0)

    class OnState:
        def reset(self, _line: Any) -> None: ...

        def decide(self, b: Any, i: int) -> int:
            return rule_policy(builtin_state(b, line), i, line)

    stats = run_episode(builtin, OnState(), until=hours * 3600.0)
    bound = throughput_bound(cfg, hours * 3600.0).per_hour
    assert stats.throughput_per_hour > 0.8 * bound  # the rule is a sound one on the built-in line
    assert simpy_rate <= bound
    assert abs(simpy_rate - stats.throughput_per_hour) <= 0.1 * stats.throughput_per_hour
    assert server.outcomes["invalid"] == 0  # the rule only asks for what can be done


def builtin_state(b: Any, line: Line) -> dict[str, Any]:
    """STATE of gantry-sb3's built-in line, as the contract defines it."""
    kinds = ["drive", "load", "unload", "wait", "idle"]  # Kind: -1 idle, 0 drive, ...
    machine = ["empty", "processing", "finished", "failed"]
    loaders = []
    for i in range(b.n_loaders):
        kind = kinds[int(b.loader_kind(i))]
        g = b.gripper(i)
        loaders.append(
            {
                "station": line.names[b.loader_pos(i)],
                "action": kind,
                "target": line.names[b.loader_target(i)] if kind == "drive" else None,
                "blocked": bool(b.loader_blocked(i)),
                "gripper": None if g < 0 else "finished" if g == line.steps else g + 1,
            }
        )
    return {
        "loaders": loaders,
        "machines": {line.names[s]: machine[b.machine[s]] for s in range(1, line.n - 1)},
        "conveyor_in": {"queue": b.ci_count},
    }


def test_server_refusals_and_bad_answers_are_one_line_errors(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def refuse(request: Any) -> Any:
        if request.url.path == "/v1/sim_start":
            return httpx.Response(422, json={"error": "line.steps: must be\npositive"})
        raise AssertionError("no query after a refused start")

    def out_of_range(request: Any) -> Any:
        body = json.loads(request.content)
        if request.url.path == "/v1/sim_start":
            return httpx.Response(
                200,
                json={"episode": "e", "stations": Line(body["line"]).names, "actions": []},
            )
        return httpx.Response(200, json={"action": 99, "name": "?"})

    real = client.AgentClient
    for transport, needle in (
        (via(httpx.MockTransport(refuse)), "/v1/sim_start: 422 line.steps: must be positive"),
        (via(httpx.MockTransport(out_of_range)), "action 99 is not 0..10"),
    ):
        monkeypatch.setattr(client, "AgentClient", _with_transport(real, transport))
        assert client.main(["--url", "http://agent", "--hours", "0.1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err
    assert client.main(["--episodes", "0"]) == 2
    assert capsys.readouterr().err.startswith("error: --episodes")
    # Nothing listens on this port (the client's own default URL, changed): connection refused
    monkeypatch.setattr(client, "AgentClient", real)
    assert client.main(["--url", "http://127.0.0.1:9", "--hours", "0.1"]) == 2
    assert capsys.readouterr().err.startswith("error: /v1/sim_start: ")


def _with_transport(real: Any, transport: Any) -> Any:
    """``real`` (the client's AgentClient) talking to ``transport``."""

    class Patched(real):  # type: ignore[misc, valid-type]
        def __init__(self, url: str, token: str | None = None, _transport: Any = None) -> None:
            super().__init__(url, token, transport)

    return Patched


def test_the_client_does_not_import_gantry_sb3() -> None:
    source = EXAMPLE.read_text()
    assert "gantry_sb3" not in source.replace("gantry-sb3", "")
    lines = len(source.splitlines())
    assert lines <= 410, f"the example should stay short enough to read ({lines} lines)"


def test_the_server_sets_the_episode_length_and_the_budget() -> None:
    server = FakeServer(random_policy(2), budget=2)
    args = argparse.Namespace(
        url="http://agent", token=None, episodes=5, hours=None, seed=0, config=None
    )
    results = client.run_episodes(args, server.transport)
    assert len(results) == 2 == len(server.episodes)  # it stops when the server says so
    assert [ep["time"] for ep in server.episodes.values()] == [900, 900]


def test_the_client_trains_gantry_sb3_over_http(tmp_path: Path) -> None:
    """End to end: `gantry-sb3 train --listen` on loopback, driven by the client."""
    import socket
    import subprocess
    import time

    from gantry_sb3.learning.rundir import read_metrics

    pytest.importorskip("gantry_sb3.bridge", reason="no HTTP server (gantry_sb3.bridge) yet")
    pytest.importorskip("fastapi", reason="the server needs the [bridge] extra")
    pytest.importorskip("uvicorn", reason="the server needs the [bridge] extra")
    with socket.socket() as s:  # a free loopback port
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = tmp_path / "tiny.yaml"
    config.write_text(
        "line:\n  steps: 3\n  machines_per_step: 2\n  loaders:\n"
        "    - {area: [Conveyor_In, Station_D]}\n    - {area: [Station_C, Conveyor_Out]}\n"
        "env: {episode_minutes: 2.0}\nagent: {learning_starts: 100, buffer_size: 5000}\n"
    )
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "gantry_sb3", "train", "-c", str(config), "--episodes", "3"]
    cmd += ["--listen", f"127.0.0.1:{port}", "--token", "t0k", "--run-dir", str(run)]
    server = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and server.poll() is None:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        assert server.poll() is None, server.communicate()[1]
        args = argparse.Namespace(
            url=f"http://127.0.0.1:{port}", token="t0k", episodes=5, hours=None, seed=0, config=None
        )
        results = client.run_episodes(args)
        _, err = server.communicate(timeout=120)
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
    assert server.returncode == 0, err
    assert len(results) == 3  # the server's budget, though the client offered 5
    rows = read_metrics(run / "metrics.csv")
    assert [r["throughput_per_hour"] for r in rows] == pytest.approx(results)
    assert (run / "agent_0" / "best.zip").is_file() and (run / "agent_1" / "final.zip").is_file()
