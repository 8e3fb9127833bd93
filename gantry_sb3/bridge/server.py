"""``--listen HOST:PORT``: parsing, the bind policy, and uvicorn serving in a thread.

The server binds 127.0.0.1 unless told otherwise; any address that is not a loopback one needs
a bearer token (``--token``), since the routes steer a production line's twin.
"""

from __future__ import annotations

import ipaddress
import socket
import threading
import time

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
