"""``--listen HOST:PORT``: parsing, the bind policy, and uvicorn serving in a thread.

The server binds 127.0.0.1 unless told otherwise; any address that is not a loopback one needs
a bearer token (``--token``), since the routes steer a production line's twin.
"""

from __future__ import annotations

import asyncio
import ipaddress
import socket
import threading
import time
from typing import Any

DEFAULT_HOST = "127.0.0.1"


class ListenError(ValueError):
    """A ``--listen`` value the server refuses; one line."""


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[V6]:PORT`` or ``PORT`` (on 127.0.0.1); port 0 picks a free one."""
    text = text.strip()
    if text.startswith("["):
        host, sep, port = text[1:].partition("]:")
        if not sep:
            raise ListenError(f"--listen {text!r}: expected [IPv6]:PORT")
    elif ":" in text:
        host, _, port = text.rpartition(":")
    else:
        host, port = DEFAULT_HOST, text
    host = host or DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        raise ListenError(f"--listen {text!r}: the port {port!r} is not a number") from None
    if not 0 <= number <= 65535:
        raise ListenError(f"--listen {text!r}: the port must be 0..65535")
    return host, number


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def check_exposure(host: str, token: str | None) -> None:
    """Refuse a non-loopback address without a token."""
    if token is not None and not token:
        raise ListenError("--token must not be empty")
    if not is_loopback(host) and token is None:
        raise ListenError(
            f"--listen {host}: not a loopback address; give --token TOKEN so that only clients "
            "with that bearer token can steer the line"
        )


def bind(host: str, port: int) -> socket.socket:
    """A listening socket (errors here, in the caller, as one line)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(128)
    except OSError as exc:
        sock.close()
        raise ListenError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    return sock


class _OneWrite:
    """A transport whose writes within one callback of the event loop leave in one ``send``.

    uvicorn writes an answer's status line and headers, then its body: two writes, two TCP
    segments, and so two wake-ups of a client that waits for the whole answer (its first read
    ends with the headers). Held until the current callback ends, they leave as one segment.
    """

    def __init__(self, transport: asyncio.Transport) -> None:
        self._transport = transport
        self._held: list[bytes] = []
        self._loop = asyncio.get_running_loop()

    def write(self, data: bytes | bytearray | memoryview) -> None:
        if not self._held:
            self._loop.call_soon(self._flush)
        self._held.append(bytes(data))

    def writelines(self, lines: Any) -> None:
        for data in lines:
            self.write(data)

    def _flush(self) -> None:
        if self._held:
            data = b"".join(self._held)
            self._held.clear()
            if not self._transport.is_closing():
                self._transport.write(data)

    def write_eof(self) -> None:
        self._flush()
        self._transport.write_eof()

    def close(self) -> None:
        self._flush()
        self._transport.close()

    def abort(self) -> None:
        self._held.clear()
        self._transport.abort()

    def get_write_buffer_size(self) -> int:
        return self._transport.get_write_buffer_size() + sum(map(len, self._held))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._transport, name)


def _one_write_protocol() -> type[asyncio.Protocol]:
    """uvicorn's HTTP/1.1 protocol (httptools if installed, else h11) over :class:`_OneWrite`."""
    from uvicorn.protocols.http.auto import AutoHTTPProtocol

    class OneWriteProtocol(AutoHTTPProtocol):  # type: ignore[misc, valid-type]
        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(_OneWrite(transport))  # type: ignore[arg-type]

    return OneWriteProtocol


class HttpServer:
    """uvicorn serving ``app`` on an already bound socket, in a daemon thread."""

    def __init__(self, app: object, sock: socket.socket) -> None:
        import uvicorn

        self.sock = sock
        host, port = sock.getsockname()[:2]
        self.url = f"http://{f'[{host}]' if ':' in host else host}:{port}"
        config = uvicorn.Config(
            app,  # type: ignore[arg-type]
            log_level="warning",
            access_log=False,
            lifespan="off",
            http=_one_write_protocol(),
            proxy_headers=False,  # no proxy in front: the client's own address is the peer's
            timeout_keep_alive=300,  # a twin may think long between two queries
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [sock]}, name="bridge-http", daemon=True
        )

    def start(self, wait: float = 10.0) -> HttpServer:
        self._thread.start()
        deadline = time.monotonic() + wait
        while not self._server.started and self._thread.is_alive():
            if time.monotonic() > deadline:
                raise ListenError(f"the HTTP server did not start within {wait:g} s")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=10.0)
        self.sock.close()
