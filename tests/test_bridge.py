"""The HTTP bridge's contract: routes, refusals, timeouts, security, the OpenAPI document, serve.

The app runs in-process (FastAPI's TestClient); the line's thread is FIFO answering every
loader (``serve_episodes``), or a gate the test opens. Training through the bridge is in
``tests/test_bridge_training.py``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from gantry_sb3.bridge.app import create_app
from gantry_sb3.bridge.client import BuiltinLineClient
from gantry_sb3.bridge.serve import serve_episodes, serving_controller
from gantry_sb3.bridge.server import (
    ListenError,
    check_exposure,
    is_loopback,
    parse_listen,
)
from gantry_sb3.config.files import load_line_config
from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.backend import LineBackend
from gantry_sb3.sim.controllers import FifoController
from gantry_sb3.sim.external import ExternalLink

LINE = load_line_config("exp2-restricted")
SECTION = {
    "loaders": [{"area": ["Conveyor_In", "Station_D"]}, {"area": ["Station_C", "Conveyor_Out"]}]
}


class GatedFifo(FifoController):
    """FIFO that waits for ``gate`` before each decision (a learner busy elsewhere)."""

    def __init__(self) -> None:
        super().__init__()
        self.gate = threading.Event()
        self.gate.set()

    def decide(self, line: LineBackend, i: int) -> int:
        self.gate.wait(10)
        return super().decide(line, i)


@pytest.fixture
def served() -> Iterator[tuple[TestClient, ExternalLink, GatedFifo]]:
    link = ExternalLink(LINE, timeout=0.5, episode_seconds=600.0, answer_timeout=0.5)
    fifo = GatedFifo()
    thread = threading.Thread(target=serve_episodes, args=(link, fifo), daemon=True)
    thread.start()
    with TestClient(create_app(link)) as client:
        yield client, link, fifo
    link.close()
    thread.join(5)
    assert not thread.is_alive()


def state(**change: Any) -> dict[str, Any]:
    """The line's state at t=0 in the contract's form (loader 1 at Station_C)."""
    body: dict[str, Any] = {
        "loaders": [
            {"station": "Conveyor_In", "action": "idle", "target": None, "blocked": False,
             "gripper": None},
            {"station": "Station_C", "action": "idle", "target": None, "blocked": False,
             "gripper": None},
        ],
        "machines": {f"Station_{x}": "empty" for x in "ABCDEF"},
        "conveyor_in": {"queue": 1},
    }  # fmt: skip
    body.update(change)
    return body


def query(episode: str, loader: int = 0, t: float = 0.0, **change: Any) -> dict[str, Any]:
    body = {
        "episode": episode,
        "loader": loader,
        "time": t,
        "last_outcome": "none",
        "last_step": None,
        "state": state(),
    }
    body.update(change)
    return body


def start(client: TestClient) -> str:
    r = client.post("/v1/sim_start", json={"line": SECTION, "seed": None})
    assert r.status_code == 200, r.text
    return r.json()["episode"]


def refused(r: Any, status: int, *words: str) -> str:
    assert r.status_code == status, r.text
    message = r.json()["error"]
    assert "\n" not in message and message
    for w in words:
        assert w in message, message
    return message


# ---------------------------------------------------------------------------------- the routes
def test_an_episode_start_query_end(served: tuple[TestClient, ExternalLink, GatedFifo]) -> None:
    client, _, _ = served
    r = client.post("/v1/sim_start", json={"line": SECTION, "seed": 7})
    assert r.status_code == 200
    started = r.json()
    assert started["stations"][0] == "Conveyor_In" and started["stations"][-1] == "Conveyor_Out"
    assert started["actions"][0][:2] == ["drive Conveyor_In", "drive Station_A"]
    assert started["actions"][1][-3:] == ["load", "unload", "wait"]
    assert started["seed"] == 7 and started["episode_seconds"] == 600.0
    ep = started["episode"]
    a = client.post("/v1/query_agent", json=query(ep)).json()
    # FIFO at Conveyor_In with a queued workpiece loads it: the global id of load is n = 8.
    assert a == {"action": 8, "name": "load"}
    r = client.post("/v1/sim_end", json={"episode": ep, "time": 360.0, "finished": 3})
    assert r.json() == {"episode": ep, "throughput_per_hour": 30.0, "next_episode": True}
    # The episode is gone: later requests naming it are 404 with the reason.
    refused(client.post("/v1/query_agent", json=query(ep)), 404, "ended by sim_end")


# ---------------------------------------------------------------------------------- refusals
def test_malformed_json_is_400(served: tuple[TestClient, ExternalLink, GatedFifo]) -> None:
    client, _, _ = served
    r = client.post(
        "/v1/query_agent",
        content=b'{"episode": "x", ',
        headers={"content-type": "application/json"},
    )
    refused(r, 400, "malformed JSON")


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"loader": "0"}, ("loader",)),  # a string, not an integer
        ({"loader": True}, ("loader",)),
        ({"time": -1.0}, ("time",)),
        ({"last_outcome": "teleported"}, ("last_outcome",)),
        ({"last_step": 0}, ("last_step",)),
        ({"state": {"loaders": []}}, ("state.machines",)),  # missing fields
        ({"colour": "red"}, ("colour", "Extra inputs")),  # a misspelt field is not ignored
        ({"state": state(conveyor_in={"queue": -2})}, ("queue",)),
    ],
)
def test_bodies_off_the_schema_are_422(
    served: tuple[TestClient, ExternalLink, GatedFifo], change: dict, words: tuple[str, ...]
) -> None:
    client, _, _ = served
    ep = start(client)
    refused(client.post("/v1/query_agent", json=query(ep, **change)), 422, *words)


def _loaders(**first: Any) -> list[dict[str, Any]]:
    loaders = state()["loaders"]
    loaders[0] = {**loaders[0], **first}
    return loaders


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"loader": 2}, ("loader 2 out of range 0..1",)),
        ({"state": state(loaders=_loaders(station="Station_Z"))}, ("unknown station",)),
        ({"state": state(loaders=_loaders(station="Station_E"))}, ("outside loader 0's work area",)),
        ({"state": state(loaders=_loaders(action="drive"))}, ("needs its target",)),
        ({"state": state(loaders=_loaders(gripper=4))}, ("gripper",)),
        ({"state": state(loaders=state()["loaders"][:1])}, ("1 loader(s), the line has 2",)),
        ({"state": state(machines={"Station_A": "empty"})}, ("no state for Station_B",)),
        ({"state": state(machines={**state()["machines"], "Station_A": "failed"})},
         ("the line has no failures",)),
        ({"last_outcome": "unload"}, ("last_step", "1..3")),
    ],
)  # fmt: skip
def test_bodies_that_do_not_fit_the_line_are_422(
    served: tuple[TestClient, ExternalLink, GatedFifo], change: dict, words: tuple[str, ...]
) -> None:
    client, _, _ = served
    ep = start(client)
    refused(client.post("/v1/query_agent", json=query(ep, **change)), 422, *words)
    # Nothing was taken: the episode goes on.
    assert client.post("/v1/query_agent", json=query(ep)).status_code == 200


def test_the_lean_query_path_answers_as_fastapi_does() -> None:
    """POST /v1/query_agent takes a lean path (BridgeApp); whatever it does not take goes on to
    FastAPI. Both give the same status and body, refusals and answers alike."""
    import json

    link = ExternalLink(LINE, timeout=5)
    thread = threading.Thread(target=serve_episodes, args=(link, FifoController()), daemon=True)
    thread.start()
    json_type = {"content-type": "application/json"}
    with (
        TestClient(create_app(link, token="s3cret")) as lean,
        TestClient(create_app(link, token="s3cret", lean=False)) as plain,
    ):
        assert type(lean.app).lean_query is None and lean.app.lean_query is not None  # type: ignore[attr-defined]
        assert plain.app.lean_query is None  # type: ignore[attr-defined]
        auth = {"Authorization": "Bearer s3cret"}
        r = lean.post("/v1/sim_start", json={"line": SECTION}, headers=auth)
        ep = r.json()["episode"]
        good = json.dumps(query(ep)).encode()
        lean_query = lean.app.lean_query  # type: ignore[attr-defined]
        taken: list[bool] = []

        async def spied(scope: Any, body: bytes) -> Any:
            answer = await lean_query(scope, body)
            taken.append(answer is not None)
            return answer

        lean.app.lean_query = spied  # type: ignore[attr-defined]
        ok = {**json_type, **auth}
        # (body, headers, whether the lean path answers it itself)
        cases: list[tuple[bytes, dict[str, str], bool]] = [
            (good, ok, True),  # answered (both paths: FIFO on the same state)
            (good, {**json_type, "authorization": "bearer s3cret"}, True),  # any case of scheme
            (good, {"content-type": "application/json; charset=utf-8", **auth}, True),
            (good, json_type, False),  # no token
            (good, {**json_type, "Authorization": "Bearer s3cre"}, False),
            (good, {**json_type, "Authorization": "Basic s3cret"}, False),
            (good, auth, False),  # no content type
            (good, {"content-type": "text/plain", **auth}, False),
            (b'{"episode": "x", ', ok, False),
            (b"", ok, False),
            (b"[1, 2]", ok, False),
            (b'{"episode": 1}', ok, False),
            (json.dumps(query(ep, time=float("nan"))).encode(), ok, False),
            (json.dumps(query(ep, colour="red")).encode(), ok, False),
            (json.dumps(query(ep, loader=5)).encode(), ok, True),  # the line's checks: 422
            (json.dumps(query("nope")).encode(), ok, True),  # the link's: 404
            (json.dumps(query(ep, state=state(loaders=_loaders(station="Station_E")))).encode(),
             ok, True),
        ]  # fmt: skip
        for body, headers, lean_answers in cases:
            taken.clear()
            a = lean.post("/v1/query_agent", content=body, headers=headers)
            assert taken == [lean_answers], (body, headers)
            b = plain.post("/v1/query_agent", content=body, headers=headers)
            assert (a.status_code, a.content) == (b.status_code, b.content), (body, headers)
            assert a.headers["content-type"] == b.headers["content-type"] == "application/json"
            assert a.headers.get("www-authenticate") == b.headers.get("www-authenticate")
        statuses = {
            lean.post("/v1/query_agent", content=b, headers=h).status_code for b, h, _ in cases
        }
        assert statuses == {200, 400, 401, 404, 422}
    link.close()
    thread.join(5)


def test_a_line_of_another_layout_or_invalid_is_refused(
    served: tuple[TestClient, ExternalLink, GatedFifo],
) -> None:
    client, _, _ = served
    refused(client.post("/v1/sim_start", json={"line": {"steps": 2}}), 409, "stations differ")
    refused(client.post("/v1/sim_start", json={"line": {"steps": 0}}), 422, "line.steps")
    # Times may differ (the twin's are its own).
    r = client.post("/v1/sim_start", json={"line": {**SECTION, "load_time": 3.0}})
    assert r.status_code == 200


def test_unknown_episode_is_404(served: tuple[TestClient, ExternalLink, GatedFifo]) -> None:
    client, _, _ = served
    refused(client.post("/v1/query_agent", json=query("nope")), 404, "never started")
    refused(client.post("/v1/sim_end", json={"episode": "nope", "time": 1.0, "finished": 0}), 404)


def test_conflicts_are_409(served: tuple[TestClient, ExternalLink, GatedFifo]) -> None:
    client, _, _ = served
    ep = start(client)
    refused(client.post("/v1/sim_start", json={"line": SECTION}), 409, f"episode {ep} is running")
    assert client.post("/v1/query_agent", json=query(ep, t=5.0)).status_code == 200
    refused(client.post("/v1/query_agent", json=query(ep, loader=1, t=4.0)), 409, "before")
    refused(client.post("/v1/sim_end", json={"episode": ep, "time": 1.0, "finished": 0}), 409)


def test_a_query_from_a_loader_that_is_not_due_is_409(
    served: tuple[TestClient, ExternalLink, GatedFifo],
) -> None:
    client, _, fifo = served
    ep = start(client)
    fifo.gate.clear()  # the learner is busy: loader 0's query stays open
    first: list[Any] = []
    t = threading.Thread(
        target=lambda: first.append(client.post("/v1/query_agent", json=query(ep)))
    )
    t.start()
    deadline = time.monotonic() + 5
    while 0 not in served[1]._open and time.monotonic() < deadline:
        time.sleep(0.01)
    refused(client.post("/v1/query_agent", json=query(ep)), 409, "loader 0 is not due")
    refused(
        client.post("/v1/sim_end", json={"episode": ep, "time": 1.0, "finished": 0}),
        409,
        "still wait for an answer",
    )
    fifo.gate.set()
    t.join(5)
    assert first[0].status_code == 200


def test_a_client_that_disappears_is_dropped_after_the_timeout(
    served: tuple[TestClient, ExternalLink, GatedFifo],
) -> None:
    client, link, _ = served
    ep = start(client)
    assert client.post("/v1/query_agent", json=query(ep)).status_code == 200
    time.sleep(link.timeout + 0.6)  # no request: dropped
    refused(client.post("/v1/query_agent", json=query(ep, loader=1)), 404, "dropped after 0.5 s")
    ep2 = start(client)  # the server goes on
    assert client.post("/v1/query_agent", json=query(ep2)).status_code == 200


def test_no_answer_within_the_timeout_is_503(
    served: tuple[TestClient, ExternalLink, GatedFifo],
) -> None:
    client, _, fifo = served
    ep = start(client)
    fifo.gate.clear()
    refused(client.post("/v1/query_agent", json=query(ep)), 503, "no answer")
    fifo.gate.set()


def test_a_closed_server_answers_503(served: tuple[TestClient, ExternalLink, GatedFifo]) -> None:
    client, link, _ = served
    link.close("training is over")
    refused(client.post("/v1/sim_start", json={"line": SECTION}), 503, "training is over")


def test_a_budget_that_is_spent_refuses_new_episodes() -> None:
    link = ExternalLink(LINE, timeout=5, episodes=1)
    thread = threading.Thread(target=serve_episodes, args=(link, FifoController()), daemon=True)
    thread.start()
    with TestClient(create_app(link)) as client:
        ep = start(client)
        client.post("/v1/query_agent", json=query(ep))
        r = client.post("/v1/sim_end", json={"episode": ep, "time": 10.0, "finished": 0})
        assert r.json()["next_episode"] is False
        refused(client.post("/v1/sim_start", json={"line": SECTION}), 409, "no more episodes")
    link.close()
    thread.join(5)


# ---------------------------------------------------------------------------------- security
def test_a_token_is_required_when_given() -> None:
    link = ExternalLink(LINE, timeout=5)
    with TestClient(create_app(link, token="s3cret")) as client:
        r = client.post("/v1/sim_start", json={"line": SECTION})
        refused(r, 401, "bearer token")
        assert r.headers["www-authenticate"] == "Bearer"
        wrong = {"Authorization": "Bearer guess"}
        refused(client.post("/v1/sim_start", json={"line": SECTION}, headers=wrong), 401)
        right = {"Authorization": "Bearer s3cret"}
        thread = threading.Thread(target=serve_episodes, args=(link, FifoController()))
        thread.start()
        assert (
            client.post("/v1/sim_start", json={"line": SECTION}, headers=right).status_code == 200
        )
    link.close()
    thread.join(5)


def test_listen_addresses() -> None:
    assert parse_listen("8765") == ("127.0.0.1", 8765)  # loopback by default
    assert parse_listen(":8765") == ("127.0.0.1", 8765)
    assert parse_listen("0.0.0.0:80") == ("0.0.0.0", 80)
    assert parse_listen("[::1]:9") == ("::1", 9)
    for bad in ("host:http", "1.2.3.4:70000", "[::1]9"):
        with pytest.raises(ListenError):
            parse_listen(bad)
    assert is_loopback("127.0.0.2") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("example.org")
    check_exposure("127.0.0.1", None)
    check_exposure("0.0.0.0", "t")
    with pytest.raises(ListenError, match="give --token"):
        check_exposure("0.0.0.0", None)


def test_serve_refuses_a_non_loopback_address_without_a_token(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from gantry_sb3.cli.app import app

    r = CliRunner().invoke(app, ["serve", str(tmp_path), "--listen", "0.0.0.0:0"])
    assert r.exit_code == 2
    assert r.output.startswith("error: --listen 0.0.0.0: not a loopback address")
    assert len(r.output.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------- schema
def test_the_openapi_document_is_the_contract() -> None:
    doc = TestClient(create_app(ExternalLink(LINE))).get("/openapi.json").json()
    schemas = doc["components"]["schemas"]

    def body(route: str) -> dict[str, Any]:
        op = doc["paths"][route]["post"]
        ref = op["requestBody"]["content"]["application/json"]["schema"]["$ref"]
        return schemas[ref.rsplit("/", 1)[1]]

    def answer(route: str) -> dict[str, Any]:
        op = doc["paths"][route]["post"]
        assert {"404", "409", "422", "503"} <= set(op["responses"])
        ref = op["responses"]["200"]["content"]["application/json"]["schema"]["$ref"]
        return schemas[ref.rsplit("/", 1)[1]]

    assert {"/v1/sim_start", "/v1/query_agent", "/v1/sim_end"} <= set(doc["paths"])
    start_body = body("/v1/sim_start")
    assert {"line", "seed"} <= set(start_body["properties"]) and "line" in start_body["required"]
    assert {"episode", "stations", "actions"} <= set(answer("/v1/sim_start")["required"])
    q = body("/v1/query_agent")
    assert set(q["required"]) == {"episode", "loader", "time", "last_outcome", "last_step", "state"}
    assert set(q["properties"]["last_outcome"]["enum"]) == {
        "none", "load", "unload", "deliver", "wait_blocking", "invalid"
    }  # fmt: skip
    st = schemas["LineStateBody"]
    assert set(st["required"]) == {"loaders", "machines", "conveyor_in"}
    ls = schemas["LoaderState"]
    assert set(ls["required"]) == {"station", "action", "target", "blocked", "gripper"}
    assert set(ls["properties"]["action"]["enum"]) == {"idle", "drive", "load", "unload", "wait"}
    assert schemas["ConveyorIn"]["required"] == ["queue"]
    machine = st["properties"]["machines"]["additionalProperties"]
    assert set(machine["enum"]) == {"empty", "processing", "finished", "failed"}
    assert set(answer("/v1/query_agent")["required"]) == {"action", "name"}
    assert {"episode", "time", "finished"} <= set(body("/v1/sim_end")["required"])
    assert {"episode", "throughput_per_hour"} <= set(answer("/v1/sim_end")["required"])
    assert TestClient(create_app(ExternalLink(LINE))).get("/docs").status_code == 200


# ---------------------------------------------------------------------------------- serve
@pytest.mark.parametrize(
    "env", [{}, {"rule_hint": ["fifo", "heuristic"]}], ids=["study", "rule-hints"]
)
def test_served_models_play_as_in_evaluate(env: dict[str, Any]) -> None:
    """Greedy, masked models answering the built-in line over HTTP reach evaluate's figures
    (with rule hints, the advice is computed on our side from the twin's STATE)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from gantry_sb3.bridge.server import HttpServer, bind
    from gantry_sb3.config.run import load_run_config
    from gantry_sb3.learning.evaluation import evaluate_models
    from gantry_sb3.learning.models import build_model
    from gantry_sb3.wrappers import AgentView, SharedLine

    cfg = load_run_config("exp2-restricted", None, {"agent": {"buffer_size": 100}, "env": env})
    shared = SharedLine(cfg.line, cfg.env, seed=0)
    views = [AgentView(shared, i) for i in range(2)]
    models = [
        build_model(
            cfg.agent,
            DummyVecEnv([lambda v=views[i]: v]),
            penalty=cfg.env.penalty,
            seed=i,
            tensorboard_log=None,
        )
        for i in range(2)
    ]
    link = ExternalLink(cfg.line, timeout=10)
    controller = serving_controller(models, cfg.env, sarl=False)
    thread = threading.Thread(target=serve_episodes, args=(link, controller), daemon=True)
    thread.start()
    http = HttpServer(create_app(link), bind("127.0.0.1", 0)).start()
    try:
        with BuiltinLineClient(http.url, cfg.line) as client:
            served = client.run(episodes=2, minutes=3, seed=10_000)
    finally:
        link.close()
        http.stop()
        thread.join(5)
    expected = evaluate_models(models, cfg.line, cfg.env, episodes=2, hours=3 / 60, seed=10_000)
    assert [r.throughput_per_hour for r in served] == [
        e.throughput_per_hour for e in expected.episodes
    ]
    assert [r.sim_time for r in served] == [e.sim_time for e in expected.episodes]
    assert [r.seed for r in served] == [10_000, 10_001]


def test_defaults_line_section_is_accepted(
    served: tuple[TestClient, ExternalLink, GatedFifo],
) -> None:
    client, _, _ = served
    full = LineConfig(**SECTION).model_dump(mode="json")
    assert client.post("/v1/sim_start", json={"line": full}).status_code == 200


# ---------------------------------------------------------------------------------- derivations
class CheckingFifo(FifoController):
    """FIFO on the external line that compares what the line derived with the twin's truth."""

    def __init__(self, twin: Any) -> None:
        super().__init__()
        self.twin = twin
        self.checked = 0

    def decide(self, line: LineBackend, i: int) -> int:
        twin = self.twin
        assert line.time == twin.time
        for s in range(1, line.n_stations - 1):
            assert line.machine[s] == twin.machine[s]
            if line.machine[s] == 2:  # finished: since when it waits (FIFO's job order)
                assert line.ready_since[s] == twin.ready_since[s], s
            if line.machine[s] == 1:  # processing: its planned end
                assert line.expected_finish[s] == twin.expected_finish[s], s
        assert line.ready_since[0] == twin.ready_since[0] or twin.ci_count == 0
        for j in range(line.n_loaders):
            assert line.blocked_by(j) == twin.blocked_by(j)
            assert line.is_blocking(j) == twin.is_blocking(j)
            assert line.gripper(j) == twin.gripper(j)
            if twin.loader_kind(j) != 0:  # not driving: what it occupies is its station
                assert line.occupied(j) == twin.occupied(j)
        ours, theirs = line.completion[i], twin.completion[i]
        assert ours._replace(blocked=False) == theirs._replace(blocked=False)
        self.checked += 1
        return super().decide(line, i)


def test_what_state_lacks_is_derived_as_the_built_in_line_has_it() -> None:
    """A twin sending only the contract's fields (no optional ones): the derived ready times,
    planned ends, blocking and completions are the built-in line's, so FIFO plays the same."""
    from gantry_sb3.bridge.client import _KIND, _MACHINE, _OUTCOME
    from gantry_sb3.sim import Line
    from gantry_sb3.sim.backend import RewardType
    from gantry_sb3.sim.external import EndRequest, QueryRequest

    twin = Line(LINE, 3)
    link = ExternalLink(LINE, timeout=5)
    fifo = CheckingFifo(twin)
    thread = threading.Thread(target=serve_episodes, args=(link, fifo), daemon=True)
    thread.start()

    def call(submit: Any) -> Any:
        box: list[Any] = []
        done = threading.Event()
        submit(lambda value: (box.append(value), done.set()))
        assert done.wait(5)
        assert not isinstance(box[0], Exception), box[0]
        return box[0]

    names = twin.station_names
    episode = call(lambda reply: link.start(LINE, 3, reply))
    while (i := twin.next_request(1200.0)) >= 0:
        c = twin.completion[i]
        loaders = [
            {"station": names[twin.loader_pos(j)], "action": _KIND[twin.loader_kind(j)],
             "target": names[twin.loader_target(j)] if twin.loader_kind(j) == 0 else None,
             "blocked": twin.loader_blocked(j),
             "gripper": None if twin.gripper(j) < 0 else (
                 "finished" if twin.gripper(j) == twin.n_steps else twin.gripper(j) + 1)}
            for j in range(twin.n_loaders)
        ]  # fmt: skip
        machines = {names[s]: _MACHINE[twin.machine[s]] for s in range(1, twin.n_stations - 1)}
        state = link.reader.state(loaders, machines, twin.ci_count)
        outcome = RewardType.NONE if c.action < 0 else c.reward_type
        assert _OUTCOME[outcome]
        answer = call(
            lambda reply, i=i, c=c, state=state, outcome=outcome: link.query(
                QueryRequest(episode.episode, i, twin.time, outcome, c.step, state, reply)
            )
        )
        twin.apply(i, answer.action)
    ended = call(
        lambda reply: link.end(EndRequest(episode.episode, twin.time, twin.finished, reply))
    )
    link.close()
    thread.join(5)
    reference = Line(LINE, 3).run(FifoController(), 1200.0)
    assert fifo.checked > 500
    assert ended.throughput_per_hour == reference.throughput_per_hour > 0


# ---------------------------------------------------------------------------------- the client
def test_the_clients_connection_reads_any_framing_and_reconnects() -> None:
    """The built-in client's keep-alive connection (bridge.wire): answers by Content-Length,
    chunked and closed; a server that closed the kept-alive connection gets the request anew
    on a new one, once: closed again without an answer, the request fails."""
    import socket

    from gantry_sb3.bridge.wire import Connection, WireError

    answers = [
        b"HTTP/1.1 200 OK\r\nContent-Length: 2\r\n\r\nab",
        b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n3\r\ncde\r\n1;x=y\r\nf\r\n0\r\n\r\n",
        b"HTTP/1.1 422 Unprocessable\r\nContent-Length: 3\r\nConnection: close\r\n\r\nbad",
        b"HTTP/1.1 200 OK\r\nContent-Length: 1\r\n\r\ng",  # on a new connection
        b"HTTP/1.0 200 OK\r\n\r\nuntil closed",
        b"HTTP/1.1 200 OK\r\ncontent-length: 1\r\n\r\ni",  # a new connection, kept
        None,  # it closes the kept one without an answer: the client sends anew, on a new one
        b"HTTP/1.1 200 OK\r\ncontent-length: 1\r\n\r\nh",
        None,
        None,  # that one closed too: the request fails
    ]
    requests: list[bytes] = []
    server = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        pending = list(answers)
        while pending:
            conn, _ = server.accept()
            with conn:
                while pending:
                    data = conn.recv(65536)
                    if not data:
                        break
                    requests.append(data)
                    answer = pending.pop(0)
                    if answer is None:
                        break
                    conn.sendall(answer)
                    if b"close" in answer or answer.startswith(b"HTTP/1.0"):
                        break

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    http = Connection(f"http://127.0.0.1:{server.getsockname()[1]}/base", {"X-Token": "t"})
    assert http.request("POST", "/a", b"{}")[::2] == (200, b"ab")
    assert http.request("POST", "/b", b"{}")[::2] == (200, b"cdef")
    status, headers, body = http.request("POST", "/c", b"{}")
    assert (status, headers["connection"], body) == (422, "close", b"bad")
    assert http.request("GET", "/d")[::2] == (200, b"g")
    assert http.request("GET", "/e")[::2] == (200, b"until closed")
    assert http.request("POST", "/i", b"{}")[::2] == (200, b"i")
    assert http.request("POST", "/f", b"{}")[::2] == (200, b"h")  # sent twice
    with pytest.raises(WireError, match="connection closed"):
        http.request("POST", "/g", b"{}")  # sent twice, closed twice
    thread.join(5)
    port = server.getsockname()[1]
    server.close()
    first = requests[0].decode()
    assert first.startswith("POST /base/a HTTP/1.1\r\n") and "X-Token: t\r\n" in first
    assert first.endswith("Content-Length: 2\r\n\r\n{}")
    paths = [r.split(b" ", 2)[1] for r in requests]
    assert paths == [
        b"/base/" + p for p in (b"a", b"b", b"c", b"d", b"e", b"i", b"f", b"f", b"g", b"g")
    ]
    with pytest.raises(WireError, match="cannot connect"):
        Connection(f"http://127.0.0.1:{port}").request("GET", "/")
