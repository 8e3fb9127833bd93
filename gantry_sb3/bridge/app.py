"""The FastAPI app: the contract's three routes over an :class:`ExternalLink`.

Each route checks its body (pydantic, then the line's names and ranges), hands the request to
the link and awaits the answer that the line's thread sends back (an asyncio future resolved
from that thread), so one event loop serves every connection without blocking. Refusals are
one line, ``{"error": "..."}``: 400 malformed JSON, 401 a missing or wrong bearer token, 404 an
unknown episode, 409 a loader that is not due or a request the episode contradicts, 422 a body
that does not fit the contract or the line, 503 when the server is stopping or the learner gave
no answer within the timeout.
"""

from __future__ import annotations

import asyncio
import contextlib
import secrets
from collections.abc import Callable
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError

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


def create_app(link: ExternalLink, token: str | None = None) -> FastAPI:
    """The contract's routes over ``link``; with ``token`` every route needs
    ``Authorization: Bearer <token>``."""
    app = FastAPI(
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
        """Submit through the link and await what the line's thread replies."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[Any] = loop.create_future()

        def settle(value: Any) -> None:
            if not future.done():
                future.set_result(value)

        def reply(value: Any) -> None:  # called in the line's thread
            # RuntimeError: the server's loop has stopped, nobody waits for this answer.
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(settle, value)

        submit(reply)
        try:
            value = await asyncio.wait_for(future, link.answer_timeout)
        except TimeoutError:
            raise UnavailableError(
                f"no answer from the learner within {link.answer_timeout:g} s"
            ) from None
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

    @app.post("/v1/query_agent", response_model=AgentAnswer, responses=_ERRORS, dependencies=deps)
    async def query_agent(body: QueryAgent) -> AgentAnswer:
        """A loader asks for its next action; the answer is a global action id."""
        loader = reader.loader(body.loader)
        outcome, step = reader.outcome(body.last_outcome, body.last_step, "query")
        state = _state(body.state)
        decision: Decision = await answer(
            lambda reply: link.query(
                QueryRequest(
                    body.episode, loader, body.time, outcome, step, state, reply, body.was_blocked
                )
            )
        )
        return AgentAnswer(action=decision.action, name=decision.name)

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
