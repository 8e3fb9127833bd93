"""A small HTTP/1.1 client on one keep-alive socket, for the built-in line as a client.

A decision is one round trip: the twin waits for the answer before it simulates on, so the
client's cost per request is part of every decision's latency. httpx (about 650 us of CPU per
POST here) and ``http.client`` (about 170 us) parse more than this exchange needs; this client
(about 50 us) writes the request in one ``send`` with ``TCP_NODELAY`` and reads the answer by
its ``Content-Length`` (chunked answers and answers framed by closing are read too). What it
sends and reads is plain HTTP/1.1, so any server of the contract answers it.
"""

from __future__ import annotations

import socket
from urllib.parse import urlsplit


class WireError(OSError):
    """The server could not be reached, or its answer is not HTTP/1.1 as expected."""


class Connection:
    """``POST``/``GET`` over one connection to ``url``'s host, reconnecting when the server has
    closed it (a request that never reached the server is sent again, once)."""

    def __init__(
        self, url: str, headers: dict[str, str] | None = None, timeout: float = 120.0
    ) -> None:
        parts = urlsplit(url)
        if parts.scheme != "http" or not parts.hostname:
            raise WireError(f"{url}: only http://HOST[:PORT] URLs are supported")
        self.host = parts.hostname
        self.port = parts.port or 80
        self.prefix = parts.path.rstrip("/")
        self.timeout = timeout
        host = f"[{self.host}]" if ":" in self.host else self.host
        extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())
        self._head = f"Host: {host}:{self.port}\r\n{extra}".encode("latin-1")
        self._sock: socket.socket | None = None
        self._buf = b""

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._buf = b""

    def _connect(self) -> socket.socket:
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        except OSError as exc:
            raise WireError(f"cannot connect to {self.host}:{self.port}: {exc}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self._buf = b""
        return sock

    def request(
        self, method: str, path: str, body: bytes = b"", content_type: str = "application/json"
    ) -> tuple[int, dict[str, str], bytes]:
        """(status, headers with lower-case names, body)."""
        start = f"{method} {self.prefix}{path} HTTP/1.1\r\n".encode("latin-1")
        length = f"Content-Type: {content_type}\r\nContent-Length: {len(body)}\r\n\r\n"
        message = b"".join((start, self._head, length.encode("latin-1"), body))
        for attempt in (1, 2):
            reused = self._sock is not None
            sock = self._sock if self._sock is not None else self._connect()
            try:
                sock.sendall(message)
                return self._response(sock, method)
            except (_ClosedError, BrokenPipeError, ConnectionResetError) as exc:
                nothing_read = not self._buf
                self.close()
                if not (reused and nothing_read and attempt == 1):
                    what = exc if not isinstance(exc, _ClosedError) else "connection closed"
                    raise WireError(f"{self.host}:{self.port}: {what}") from None
                # The server had closed the kept-alive connection before it read this request.
            except (OSError, ValueError) as exc:  # a timeout, a refusal, a garbled answer
                self.close()
                if isinstance(exc, WireError):
                    raise
                raise WireError(f"{self.host}:{self.port}: {exc}") from None
        raise AssertionError("unreachable")

    def _fill(self, sock: socket.socket, got_some: bool) -> None:
        data = sock.recv(65536)
        if not data:
            if got_some:
                raise WireError("the server closed the connection in the middle of an answer")
            raise _ClosedError
        self._buf += data

    def _response(self, sock: socket.socket, method: str) -> tuple[int, dict[str, str], bytes]:
        while (end := self._buf.find(b"\r\n\r\n")) < 0:
            self._fill(sock, bool(self._buf))
        head = self._buf[:end].decode("latin-1").split("\r\n")
        self._buf = self._buf[end + 4 :]
        version, _, rest = head[0].partition(" ")
        if not version.startswith("HTTP/1."):
            raise WireError(f"not an HTTP/1.x answer: {head[0][:80]!r}")
        status = int(rest[:3])
        headers = {}
        for line in head[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        if method == "HEAD" or status in (204, 304) or 100 <= status < 200:
            body = b""
        elif "chunked" in headers.get("transfer-encoding", "").lower():
            body = self._chunked(sock)
        elif "content-length" in headers:
            n = int(headers["content-length"])
            while len(self._buf) < n:
                self._fill(sock, True)
            body, self._buf = self._buf[:n], self._buf[n:]
        else:  # framed by closing
            while True:
                data = sock.recv(65536)
                if not data:
                    break
                self._buf += data
            body, self._buf = self._buf, b""
            headers["connection"] = "close"
        if headers.get("connection", "").lower() == "close" or version == "HTTP/1.0":
            self.close()
        return status, headers, body

    def _chunked(self, sock: socket.socket) -> bytes:
        parts = []
        while True:
            while (end := self._buf.find(b"\r\n")) < 0:
                self._fill(sock, True)
            size = int(self._buf[:end].split(b";")[0], 16)
            self._buf = self._buf[end + 2 :]
            if size == 0:  # trailers, then an empty line
                while (end := self._buf.find(b"\r\n")) != 0:
                    if end < 0:
                        self._fill(sock, True)
                    else:
                        self._buf = self._buf[end + 2 :]
                self._buf = self._buf[2:]
                return b"".join(parts)
            while len(self._buf) < size + 2:
                self._fill(sock, True)
            parts.append(self._buf[:size])
            self._buf = self._buf[size + 2 :]


class _ClosedError(Exception):
    """The server closed the connection before it answered anything."""
