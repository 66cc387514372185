"""Serve a pseudo-terminal device over TCP, so that `socket://HOST:PORT` reaches it.

The simulated front panel speaks through a pty; `station sim --socket` exposes it on a
port like the turntable, which is how a station file written for `socket://` URLs (the
embedded default, profiles/station-sim.yaml) finds it. One client at a time: the next
connection replaces the previous one, as re-plugging a serial cable would.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import termios
import threading
import tty

log = logging.getLogger(__name__)


class PtyTcpBridge:
    def __init__(self, pty_path: str, host: str = "127.0.0.1", port: int = 0) -> None:
        self._fd = os.open(pty_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self._fd, termios.TCSANOW)
        self._server = socket.create_server((host, port))
        self._server.setblocking(False)
        self.host, self.port = self._server.getsockname()[:2]
        self.url = f"socket://{self.host}:{self.port}"
        self._client: socket.socket | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"pty-tcp-{self.port}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            watch = [self._server, self._fd] + ([self._client] if self._client else [])
            ready = select.select(watch, [], [], 0.05)[0]
            if self._server in ready:
                client, _ = self._server.accept()
                if self._client is not None:
                    self._client.close()
                self._client = client
            if self._fd in ready:
                try:
                    data = os.read(self._fd, 4096)
                except (BlockingIOError, OSError):
                    data = b""
                if data and self._client is not None:
                    try:
                        self._client.sendall(data)
                    except OSError:
                        self._drop_client()
            if self._client is not None and self._client in ready:
                try:
                    data = self._client.recv(4096)
                except OSError:
                    data = b""
                if not data:
                    self._drop_client()
                else:
                    os.write(self._fd, data)

    def _drop_client(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._drop_client()
        self._server.close()
        os.close(self._fd)
