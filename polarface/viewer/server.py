"""A tiny local HTTP server for the viewer: 127.0.0.1 only, static files shipped with the package
(three.js included, so the page needs no network) plus the run's data (`polarface.viewer.data`).

Only requests naming this machine answer: a `Host` other than localhost / 127.0.0.1 / [::1] with the
server's port is refused (403), so a web page that rebinds its own DNS name to 127.0.0.1 cannot read
the run. A path with a NUL byte is a 400. A client that goes away (a closed or reset connection) is not
an error: nothing is printed; any other failure of a request is one line on stderr, not a traceback.
"""

from __future__ import annotations

import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Self
from urllib.parse import urlsplit

from polarface.viewer.data import ViewerData

STATIC = Path(str(resources.files("polarface.viewer") / "static"))
TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".json": "application/json",
         ".bin": "application/octet-stream", ".css": "text/css; charset=utf-8", ".txt": "text/plain; charset=utf-8"}


def _static_file(path: str) -> Path | None:
    """The shipped file for a URL path, or None (never anything outside the static folder)."""
    rel = "index.html" if path in ("", "/") else path.lstrip("/")
    target = (STATIC / rel).resolve()
    if STATIC.resolve() not in target.parents or not target.is_file():
        return None
    return target


LOCAL_NAMES = ("localhost", "127.0.0.1", "[::1]")


def host_allowed(host: str | None, port: int) -> bool:
    """Whether a request's Host header names this machine and the server's port (DNS rebinding)."""
    if not host:
        return False
    h = host.strip().lower()
    name, _, p = (h, "", "80") if h.endswith("]") or ":" not in h else h.rpartition(":")  # no port: the default
    return name in LOCAL_NAMES and p == str(port)


def make_handler(data: ViewerData):
    class Handler(BaseHTTPRequestHandler):
        server_version = "polarface-viewer"

        def log_message(self, fmt, *args):  # quiet: the command prints the URL, not every request
            pass

        def _send(self, body: bytes, ctype: str) -> None:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):
            if not host_allowed(self.headers.get("Host"), self.server.server_address[1]):
                self.send_error(HTTPStatus.FORBIDDEN, "this server answers only to localhost / 127.0.0.1")
                return
            if "\0" in self.path:
                self.send_error(HTTPStatus.BAD_REQUEST, "NUL byte in the path")
                return
            path = urlsplit(self.path).path
            key = path.removeprefix("/data/")
            if path.startswith("/data/") and key in data.files:
                return self._send(data.files[key], TYPES.get(Path(key).suffix, "application/octet-stream"))
            f = _static_file(path)
            if f is None:
                self.send_error(HTTPStatus.NOT_FOUND)
                return
            self._send(f.read_bytes(), TYPES.get(f.suffix, "application/octet-stream"))

    return Handler


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def handle_error(self, request, client_address) -> None:
        """A client that went away: nothing; anything else: one line (socketserver prints a traceback)."""
        exc = sys.exc_info()[1]
        if isinstance(exc, ConnectionError | TimeoutError):
            return
        print(f"polarface viewer: request from {client_address[0]} failed: {type(exc).__name__}: {exc}",
              file=sys.stderr)


class ViewerServer:
    """The server on 127.0.0.1:port (0: any free port) in a background thread; `url` once started."""

    def __init__(self, data: ViewerData, port: int = 0) -> None:
        self.httpd = _Server(("127.0.0.1", port), make_handler(data))
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def __enter__(self) -> Self:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
