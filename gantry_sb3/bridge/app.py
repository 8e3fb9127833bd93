"""The FastAPI app: the contract's three routes over an :class:`ExternalLink`.

Each route checks its body (pydantic, then the line's names and ranges), hands the request to
the link and waits for the answer that the line's thread sends back: up to ``SYNC_WAIT`` in the
loop's thread itself, then as an asyncio future resolved from the line's thread, so one event
loop serves every connection. ``POST /v1/query_agent``, every decision of the twin, takes a lean
path past FastAPI's machinery when its body is well formed (:class:`BridgeApp`). Refusals are
one line, ``{"error": "..."}``: 400 malformed JSON, 401 a missing or wrong bearer token, 404 an
unknown episode, 409 a loader that is not due or a request the episode contradicts, 422 a body
that does not fit the contract or the line, 503 when the server is stopping or the learner gave
no answer within the timeout.
"""

from __future__ import annotations

import _thread
import asyncio
import contextlib
import json
import secrets
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError
from starlette.types import Message, Receive, Scope, Send

from gantry_sb3.bridge.schema import (
    AgentAnswer,
    ErrorBody,
    LineStateBody,
    QueryAgent,
    SimEnd,
    SimEnded,
    SimStart,
    SimStarted,
)
from gantry_sb3.config.files import format_validation_error
from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.external import (
    BridgeError,
    ConflictError,
    Decision,
    Ended,
    EndRequest,
    ExternalLink,
    InvalidRequestError,
    LineState,
    NotDueError,
    QueryRequest,
    Started,
    UnavailableError,
    UnknownEpisodeError,
    action_names,
    final_outcomes,
)

STATUS = {
    InvalidRequestError: 422,
    UnknownEpisodeError: 404,
    NotDueError: 409,
    ConflictError: 409,
    UnavailableError: 503,
}
_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody, "description": what}
    for code, what in (
        (400, "malformed JSON"),
        (401, "missing or wrong bearer token (only with --token)"),
        (404, "unknown episode"),
        (409, "a loader that is not due, or a request the episode contradicts"),
        (422, "a body that does not fit the contract or the line"),
        (503, "the server is stopping, or no answer within the timeout"),
    )
}


_NO_ANSWER = object()  # what a query's future is settled with when the learner does not answer
SYNC_WAIT = 0.002  # seconds the loop's thread waits for an answer itself (see answer())


def _settle(future: asyncio.Future[Any], value: Any) -> None:
    if not future.done():
        future.set_result(value)


def _error(status: int, message: str, **headers: str) -> JSONResponse:
    return JSONResponse({"error": " ".join(message.split())}, status_code=status, headers=headers)


def _one_line(exc: RequestValidationError) -> tuple[int, str]:
    errors = exc.errors()
    if any(e.get("type") == "json_invalid" for e in errors):
        detail = next(e for e in errors if e.get("type") == "json_invalid")
        return 400, f"malformed JSON: {detail.get('ctx', {}).get('error', detail['msg'])}"
    first = errors[0] if errors else {"loc": (), "msg": "invalid body"}
    loc = ".".join(str(p) for p in first["loc"] if p != "body") or "body"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return 422, f"{loc}: {first['msg']}{more}"


Lean = Callable[[Scope, bytes], Awaitable["tuple[int, bytes] | None"]]


class BridgeApp(FastAPI):
    """FastAPI, with ``POST /v1/query_agent`` (every decision of the twin) on a lean path.

    The lean path reads the body, parses and validates it in one pass with the contract's own
    pydantic model (``model_validate_json``), then answers with bytes made once per action:
    FastAPI's routing, dependency solving and response model cost more than the rest of a
    round trip together. A body it does not take (not JSON, off the schema, a missing or wrong token) goes on
    to FastAPI unchanged, so every refusal is FastAPI's, word for word, and ``/docs`` shows the
    route as declared.
    """

    lean_query: Lean | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        lean = self.lean_query
        if (
            lean is not None
            and scope["type"] == "http"
            and scope["path"] == "/v1/query_agent"
            and scope["method"] == "POST"
        ):
            body = b""
            while True:
                message = await receive()
                if message["type"] != "http.request":
                    return  # the client went away
                body += message.get("body", b"")
                if not message.get("more_body", False):
                    break
            answered = await lean(scope, body)
            if answered is not None:
                status, payload = answered
                await send({
                    "type": "http.response.start",
                    "status": status,
                    "headers": [
                        (b"content-type", b"application/json"),
                        (b"content-length", str(len(payload)).encode()),
                    ],
                })  # fmt: skip
                await send({"type": "http.response.body", "body": payload})
                return
            receive = _replay(body, receive)
        await super().__call__(scope, receive, send)


def _replay(body: bytes, receive: Receive) -> Receive:
    """``receive`` with the body already read given back first."""
    given = False

    async def again() -> Message:
        nonlocal given
        if given:
            return await receive()
        given = True
        return {"type": "http.request", "body": body, "more_body": False}

    return again


def _error_bytes(message: str) -> bytes:
    """The body of ``_error``'s JSONResponse, byte for byte."""
    text = " ".join(message.split())
    return json.dumps({"error": text}, ensure_ascii=False, separators=(",", ":")).encode()


def _lean_query(
    decide: Callable[[QueryAgent], Awaitable[Decision]], token: str | None, names: list[str]
) -> Lean:
    """The lean path of ``/v1/query_agent``: (status, body), or None to leave it to FastAPI."""
    answers = [
        json.dumps({"action": a, "name": n}, ensure_ascii=False, separators=(",", ":")).encode()
        for a, n in enumerate(names)
    ]
    expected = f"bearer {token}".encode() if token is not None else None
    validate = QueryAgent.model_validate_json  # JSON parsed and checked in one pass

    async def lean(scope: Scope, body: bytes) -> tuple[int, bytes] | None:
        content_type = authorization = None  # the first of each, as Starlette reads them
        for key, value in scope["headers"]:
            if key == b"content-type" and content_type is None:
                content_type = value
            elif key == b"authorization" and authorization is None:
                authorization = value
        if content_type is None:
            return None
        kind, _, _ = content_type.partition(b";")
        if kind.strip().lower() != b"application/json":
            return None
        if expected is not None and (
            authorization is None
            or not secrets.compare_digest(authorization[:7].lower() + authorization[7:], expected)
        ):
            return None
        try:
            query = validate(body)
        except ValidationError:  # FastAPI says what is wrong, in its words
            return None
        try:
            decision = await decide(query)
        except BridgeError as exc:
            return STATUS.get(type(exc), 409), _error_bytes(str(exc))
        return 200, answers[decision.action]

    return lean


def create_app(link: ExternalLink, token: str | None = None, *, lean: bool = True) -> BridgeApp:
    """The contract's routes over ``link``; with ``token`` every route needs
    ``Authorization: Bearer <token>``. ``lean``: well-formed queries take the lean path
    (:class:`BridgeApp`); without it every request goes through FastAPI (the tests compare)."""
    app = BridgeApp(
        title="gantry-sb3 bridge",
        version="1",
        description=(
            "The study's interface to an external simulator: sim_start, query_agent for every "
            "decision, sim_end. See docs/bridge.md."
        ),
    )
    reader = link.reader
    bearer = HTTPBearer(auto_error=False)

    class _UnauthorizedError(Exception):
        pass

    async def authorize(  # async: a plain def would cost a worker-thread hop per request
        credentials: HTTPAuthorizationCredentials | None = Depends(bearer),  # noqa: B008
    ) -> None:
        if token is None:
            return
        given = credentials.credentials if credentials is not None else ""
        if not secrets.compare_digest(given.encode(), token.encode()):
            raise _UnauthorizedError

    @app.exception_handler(_UnauthorizedError)
    async def unauthorized(request: Request, exc: _UnauthorizedError) -> JSONResponse:
        return _error(401, "missing or wrong bearer token", **{"WWW-Authenticate": "Bearer"})

    @app.exception_handler(RequestValidationError)
    async def invalid_body(request: Request, exc: RequestValidationError) -> JSONResponse:
        return _error(*_one_line(exc))

    @app.exception_handler(BridgeError)
    async def refused(request: Request, exc: BridgeError) -> JSONResponse:
        return _error(STATUS.get(type(exc), 409), str(exc))

    async def answer(submit: Callable[[Callable[[Any], None]], Any]) -> Any:
        """Submit through the link and await what the line's thread replies.

        The event loop's thread first waits for the answer itself, up to ``SYNC_WAIT`` seconds
        (FIFO answers in some 50 us, a model in a few hundred): an answer within that leaves
        no future, timer and cross-thread wake-up of the loop to pay. Only then does it await
        the answer (another connection waits at most that long for the loop).
        """
        ready = _thread.allocate_lock()
        ready.acquire()
        guard = _thread.allocate_lock()
        box: list[Any] = []  # the answer, once given
        waiting: list[asyncio.Future[Any]] = []  # the future, once the loop awaits it
        loop = asyncio.get_running_loop()

        def reply(value: Any) -> None:  # called in the line's thread
            with guard:
                if box:
                    return  # answered already
                box.append(value)
                ready.release()
                future = waiting[0] if waiting else None
            if future is not None:
                # RuntimeError: the server's loop has stopped, nobody waits for this answer.
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(_settle, future, value)

        submit(reply)
        if ready.acquire(timeout=SYNC_WAIT):
            value = box[0]
        else:
            with guard:
                if not box:
                    waiting.append(loop.create_future())
            if waiting:
                future = waiting[0]
                # A timer rather than asyncio.wait_for: no extra task and waiter per request.
                timer = loop.call_later(link.answer_timeout, _settle, future, _NO_ANSWER)
                try:
                    value = await future
                finally:
                    timer.cancel()
            else:
                value = box[0]
        if value is _NO_ANSWER:
            raise UnavailableError(f"no answer from the learner within {link.answer_timeout:g} s")
        if isinstance(value, BridgeError):
            raise value
        return value

    deps = [Depends(authorize)] if token is not None else []  # none: no per-request cost

    def _state(st: LineStateBody) -> LineState:
        return reader.state(
            [ls.__dict__ for ls in st.loaders],
            st.machines,
            st.conveyor_in.queue,
            st.expected_finish,
        )

    @app.post("/v1/sim_start", response_model=SimStarted, responses=_ERRORS, dependencies=deps)
    async def sim_start(body: SimStart) -> SimStarted:
        """Start an episode on the line given (its layout must be the server's)."""
        try:
            line = LineConfig(**body.line)
        except ValidationError as exc:
            raise InvalidRequestError(format_validation_error(exc, "line", "sim_start")) from None
        except TypeError as exc:
            raise InvalidRequestError(f"sim_start: line: {exc}") from None
        started: Started = await answer(lambda reply: link.start(line, body.seed, reply))
        return SimStarted(
            episode=started.episode,
            stations=started.stations,
            actions=started.actions,
            seed=started.seed,
            episode_seconds=started.episode_seconds,
        )

    async def decide(body: QueryAgent) -> Decision:
        loader = reader.loader(body.loader)
        outcome, step = reader.outcome(body.last_outcome, body.last_step, "query")
        state = _state(body.state)
        return await answer(
            lambda reply: link.query(
                QueryRequest(
                    body.episode, loader, body.time, outcome, step, state, reply, body.was_blocked
                )
            )
        )

    @app.post("/v1/query_agent", response_model=AgentAnswer, responses=_ERRORS, dependencies=deps)
    async def query_agent(body: QueryAgent) -> AgentAnswer:
        """A loader asks for its next action; the answer is a global action id."""
        decision = await decide(body)
        return AgentAnswer(action=decision.action, name=decision.name)

    if lean:
        app.lean_query = _lean_query(decide, token, action_names(reader.layout))

    @app.post("/v1/sim_end", response_model=SimEnded, responses=_ERRORS, dependencies=deps)
    async def sim_end(body: SimEnd) -> SimEnded:
        """End the episode: the twin's clock and the parts it finished."""
        final = final_outcomes(reader, [f.model_dump() for f in body.final_outcomes])
        blocked = body.blocked_seconds
        if blocked is not None and len(blocked) != reader.layout.n_loaders:
            raise InvalidRequestError(
                f"blocked_seconds: {len(blocked)} value(s), the line has "
                f"{reader.layout.n_loaders} loaders"
            )
        final_state = _state(body.state) if body.state is not None else None
        ended: Ended = await answer(
            lambda reply: link.end(
                EndRequest(
                    body.episode,
                    body.time,
                    body.finished,
                    reply,
                    final,
                    body.destroyed,
                    tuple(blocked) if blocked is not None else None,
                    final_state,
                )
            )
        )
        return SimEnded(
            episode=ended.episode,
            throughput_per_hour=ended.throughput_per_hour,
            next_episode=ended.next_episode,
        )

    return app
