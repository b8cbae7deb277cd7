"""Serving the page: uvicorn in a daemon thread of the trainer's process, on a socket bound before it starts."""

from __future__ import annotations

import asyncio
import secrets
import socket
import threading
import time
from typing import Any

__all__ = ["PageServer", "new_token"]


def new_token() -> str:
    """A fresh session token (128 random bits, URL-safe)."""
    return secrets.token_urlsafe(16)


class PageServer:
    """Serve ``app`` on ``host:port`` (port 0: a free one) in a background thread.

    The socket is bound in the constructor, so a taken port fails at once with ``OSError`` and
    :attr:`port` is known before anything is served.
    """

    def __init__(self, app: Any, *, host: str = "127.0.0.1", port: int = 0) -> None:
        import uvicorn

        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        # small JSON answers on kept-alive connections: without this, Nagle's algorithm and delayed ACKs add
        # ~40 ms to every request (measured: 44 → under 5 ms); accepted sockets inherit it on Linux
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            self.sock.bind((host, int(port)))
        except OSError:
            self.sock.close()
            raise
        self.sock.listen(64)
        self.host = host
        self.port = int(self.sock.getsockname()[1])
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self._serve, name="aopi-page", daemon=True)

    def _serve(self) -> None:
        asyncio.run(self.server.serve(sockets=[self.sock]))

    def start(self, timeout_s: float = 10.0) -> PageServer:
        self.thread.start()
        t0 = time.monotonic()
        while not self.server.started and self.thread.is_alive() and time.monotonic() - t0 < timeout_s:
            time.sleep(0.01)
        if not self.server.started:
            raise RuntimeError("the page server did not start")
        return self

    def url(self, token: str) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/?token={token}"

    def stop(self, timeout_s: float = 5.0) -> None:
        self.server.should_exit = True
        if self.thread.is_alive():
            self.thread.join(timeout_s)
        self.sock.close()
