"""The built-in line as an external simulator: it speaks the contract over HTTP (one keep-alive
connection, :mod:`~gantry_sb3.bridge.wire`), for the tests, the benchmark, and as a worked
example.

It sends every field it knows, the optional ones too (planned action ends and processing ends,
blocking during the action, the outcomes of actions that completed exactly at the end, blocked
time and scrapped parts), so a server that trains from it sees what in-process training sees.

    python -m gantry_sb3.bridge.client --url http://127.0.0.1:8765 [-p PRESET | -c FILE]
        [--episodes N] [--minutes M] [--seed S] [--token T]

Without ``--episodes`` it runs until the server takes no more episodes; without ``--seed`` each
episode uses the seed the server offers (the in-process training's sequence).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from typing import Any

from gantry_sb3.bridge.wire import Connection, WireError
from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.backend import Kind, MachineState, RewardType
from gantry_sb3.sim.line import Line

_KIND = {Kind.IDLE: "idle", Kind.DRIVE: "drive", Kind.LOAD: "load", Kind.UNLOAD: "unload",
         Kind.WAIT: "wait"}  # fmt: skip
_MACHINE = {MachineState.EMPTY: "empty", MachineState.PROCESSING: "processing",
            MachineState.FINISHED: "finished", MachineState.FAILED: "failed"}  # fmt: skip
_OUTCOME = {RewardType.NONE: "none", RewardType.LOAD: "load", RewardType.UNLOAD: "unload",
            RewardType.DELIVER: "deliver", RewardType.WAIT_BLOCKING: "wait_blocking",
            RewardType.INVALID: "invalid"}  # fmt: skip


class ClientError(RuntimeError):
    """The server refused a request, or could not be reached; one line."""


@dataclass(frozen=True)
class EpisodeResult:
    episode: str
    seed: int | None
    sim_time: float
    finished: int
    queries: int
    throughput_per_hour: float
    next_episode: bool


class BuiltinLineClient:
    """Runs episodes of the built-in :class:`Line` for ``line_config`` against a server."""

    def __init__(
        self,
        url: str,
        line_config: LineConfig | None = None,
        *,
        token: str | None = None,
        timeout: float = 120.0,
        line_section: dict[str, Any] | None = None,
    ) -> None:
        self.config = line_config if line_config is not None else LineConfig()
        # The section as the user wrote it, else every field (the server parses it alike).
        self.section = (
            line_section if line_section is not None else self.config.model_dump(mode="json")
        )
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        try:
            self.http = Connection(url, headers, timeout)
        except WireError as exc:
            raise ClientError(str(exc)) from None
        self.line = Line(self.config, 0)
        names = self.line.station_names
        self._names = names
        self._machines = list(range(1, self.line.n_stations - 1))

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> BuiltinLineClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def post(self, route: str, body: dict[str, Any]) -> dict[str, Any]:
        try:
            status, _, answer = self.http.request("POST", route, json.dumps(body).encode())
        except WireError as exc:
            raise ClientError(f"{route}: {exc}") from None
        try:
            data = json.loads(answer)
        except ValueError:
            data = None
        if status != 200:
            text = answer.decode("utf-8", "replace")
            reason = data.get("error", text) if isinstance(data, dict) else text
            raise ClientError(f"{route}: {status} {' '.join(str(reason).split())}")
        if not isinstance(data, dict):
            raise ClientError(f"{route}: the answer is not a JSON object: {answer[:80]!r}")
        return data

    def state(self) -> dict[str, Any]:
        """The line's STATE in the contract's names, with the optional planned times."""
        line = self.line
        names = self._names
        steps = line.n_steps
        loaders = []
        for j in range(line.n_loaders):
            kind = line.loader_kind(j)
            g = line.gripper(j)
            loaders.append({
                "station": names[line.loader_pos(j)],
                "action": _KIND[kind],
                "target": names[line.loader_target(j)] if kind == Kind.DRIVE else None,
                "blocked": line.loader_blocked(j),
                "gripper": None if g < 0 else ("finished" if g == steps else g + 1),
                "action_end": line.action_end(j),
            })  # fmt: skip
        machine = line.machine
        finish = line.expected_finish
        return {
            "loaders": loaders,
            "machines": {names[s]: _MACHINE[machine[s]] for s in self._machines},
            "conveyor_in": {"queue": line.ci_count},
            "expected_finish": {
                names[s]: finish[s] for s in self._machines if machine[s] == MachineState.PROCESSING
            },
        }

    def run_episode(self, minutes: float | None = None, seed: int | None = None) -> EpisodeResult:
        started = self.post("/v1/sim_start", {"line": self.section, "seed": seed})
        episode = started["episode"]
        if minutes is not None:
            horizon = minutes * 60.0
        else:
            horizon = started.get("episode_seconds") or 1200.0
        line = self.line
        line.reset(started.get("seed") if started.get("seed") is not None else 0)
        queries = 0
        while True:
            i = line.next_request(horizon)
            if i < 0:
                break
            c = line.completion[i]
            first = c.action < 0
            body = {
                "episode": episode,
                "loader": i,
                "time": line.time,
                "last_outcome": "none" if first else _OUTCOME[c.reward_type],
                "last_step": c.step + 1 if not first and c.reward_type == RewardType.UNLOAD else None,
                "state": self.state(),
                "was_blocked": False if first else c.blocked,
            }  # fmt: skip
            line.apply(i, self.post("/v1/query_agent", body)["action"])
            queries += 1
        final = []
        for i in range(line.n_loaders):
            c = line.pending_completion(i)
            if c is not None:
                unload = c.reward_type == RewardType.UNLOAD
                final.append({
                    "loader": i,
                    "last_outcome": _OUTCOME[c.reward_type],
                    "last_step": c.step + 1 if unload else None,
                })  # fmt: skip
        stats = line.stats()
        ended = self.post(
            "/v1/sim_end",
            {
                "episode": episode,
                "time": line.time,
                "finished": line.finished,
                "final_outcomes": final,
                "destroyed": stats.destroyed,
                "blocked_seconds": stats.blocked_time,
                "state": self.state(),
            },
        )
        return EpisodeResult(
            episode,
            started.get("seed"),
            line.time,
            line.finished,
            queries,
            ended["throughput_per_hour"],
            ended["next_episode"],
        )

    def run(
        self,
        episodes: int | None = None,
        minutes: float | None = None,
        seed: int | None = None,
        on_episode: Any = None,
    ) -> list[EpisodeResult]:
        """Episodes until ``episodes`` ran or the server takes no more; ``seed`` S gives
        episode k the seed S + k (else the server's offer)."""
        results: list[EpisodeResult] = []
        while episodes is None or len(results) < episodes:
            k = len(results)
            result = self.run_episode(minutes, None if seed is None else seed + k)
            results.append(result)
            if on_episode is not None:
                on_episode(result)
            if not result.next_episode:
                break
        return results


def wait_until_up(url: str, timeout: float = 60.0) -> None:
    """Wait for a server to accept connections (its OpenAPI document answers)."""
    deadline = time.monotonic() + timeout
    while True:
        http = Connection(url, timeout=2.0)
        try:
            if http.request("GET", "/openapi.json")[0] == 200:
                return
        except WireError:
            pass
        finally:
            http.close()
        if time.monotonic() > deadline:
            raise ClientError(f"no server at {url} within {timeout:g} s")
        time.sleep(0.2)


def main(argv: list[str] | None = None) -> int:
    from gantry_sb3.config.files import ConfigError, load_raw, validate_section

    p = argparse.ArgumentParser(
        prog="python -m gantry_sb3.bridge.client",
        description="Run the built-in line as an external simulator against a gantry-sb3 server.",
    )
    p.add_argument("--url", default="http://127.0.0.1:8765")
    p.add_argument("-p", "--preset")
    p.add_argument("-c", "--config")
    p.add_argument("--episodes", type=int)
    p.add_argument("--minutes", type=float, help="episode length (default: the server's)")
    p.add_argument("--seed", type=int, help="episode k uses seed S+k (default: the server's)")
    p.add_argument("--token")
    p.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the server")
    args = p.parse_args(argv)
    try:
        data, origin = load_raw(args.preset, args.config)
        config = validate_section(LineConfig, data, "line", origin)
        wait_until_up(args.url, args.wait)
        with BuiltinLineClient(
            args.url, config, token=args.token, line_section=data.get("line") or {}
        ) as client:

            def report(r: EpisodeResult) -> None:
                print(
                    f"episode {r.episode}: {r.finished} parts in {r.sim_time:g} s, "
                    f"{r.throughput_per_hour:.1f}/h, {r.queries} queries",
                    flush=True,
                )

            client.run(args.episodes, args.minutes, args.seed, on_episode=report)
    except (ConfigError, ClientError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
