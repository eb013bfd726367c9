"""The view's web server: the page, Plotly's JavaScript from the installed ``plotly`` package
(no CDN: the page works offline), the current state as JSON and as a Server-Sent Events
stream, and playback controls.

Standard library only (``http.server``), so it serves within a fraction of a second of the
command's start, before the scenario, the grid and the bus are loaded. ``Hub`` is where the
source (the bus or a recording) puts each new document and where every open page's stream
waits for the next one; the page draws with Plotly and reconnects on its own (EventSource).

Routes: ``GET /`` the page, ``GET /plotly.min.js``, ``GET /state`` the current document,
``GET /events`` the stream (one ``data:`` line of JSON per new document), ``POST /control``
(playback only) ``{"action": "play" | "pause" | "seek" | "rate", "value": ...}``.
"""

from __future__ import annotations

import importlib.util
import json
import threading
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Any

KEEPALIVE_S = 10.0
"""A stream with nothing new sends a comment this often (a closed page is then noticed)."""


def plotly_js() -> Path:
    """plotly.min.js of the installed ``plotly`` package (found without importing it)."""
    spec = importlib.util.find_spec("plotly")
    if spec is None or spec.origin is None:
        raise ValueError(
            "lcdm view needs the plotly package: pip install -c constraints.txt '.[view]'"
        )
    path = Path(spec.origin).parent / "package_data" / "plotly.min.js"
    if not path.is_file():
        raise ValueError(f"{path}: the plotly package has no plotly.min.js")
    return path


class Hub:
    """The latest document (JSON bytes) and its version; streams wait here for the next one."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._version = 0
        self._doc = b"{}"
        self._closed = False
        self.control: Callable[[dict[str, Any]], None] | None = None

    def publish(self, doc: bytes) -> None:
        with self._cv:
            self._doc = doc
            self._version += 1
            self._cv.notify_all()

    def latest(self) -> tuple[int, bytes]:
        with self._cv:
            return self._version, self._doc

    def wait(self, after: int, timeout_s: float) -> tuple[int, bytes] | None:
        """The document after version ``after`` (None: nothing new in ``timeout_s``, or
        closed)."""
        with self._cv:
            self._cv.wait_for(lambda: self._version > after or self._closed, timeout_s)
            if self._closed or self._version <= after:
                return None
            return self._version, self._doc

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    @property
    def closed(self) -> bool:
        with self._cv:
            return self._closed


def _handler(hub: Hub, page: bytes, js: Path) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base's name
            pass  # requests are not worth a line each

        def _send(self, status: HTTPStatus, body: bytes, ctype: str, cache: bool = False) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "max-age=86400" if cache else "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            path = self.path.split("?", 1)[0]
            if path == "/":
                self._send(HTTPStatus.OK, page, "text/html; charset=utf-8")
            elif path == "/plotly.min.js":
                self._send(HTTPStatus.OK, js.read_bytes(), "text/javascript", cache=True)
            elif path == "/state":
                self._send(HTTPStatus.OK, hub.latest()[1], "application/json")
            elif path == "/events":
                self._stream()
            else:
                self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")

        def _stream(self) -> None:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            self.close_connection = True
            version, doc = hub.latest()
            try:
                self.wfile.write(b"data: " + doc + b"\n\n")
                while not hub.closed:
                    got = hub.wait(version, KEEPALIVE_S)
                    if got is None:
                        self.wfile.write(b": keepalive\n\n")
                    else:
                        version, doc = got
                        self.wfile.write(b"data: " + doc + b"\n\n")
                    self.wfile.flush()
            except (BrokenPipeError, ConnectionResetError):
                return  # the page was closed

        def do_POST(self) -> None:  # noqa: N802 - http.server's name
            if self.path != "/control" or hub.control is None:
                self._send(HTTPStatus.NOT_FOUND, b"no controls: not a recording\n", "text/plain")
                return
            try:
                n = int(self.headers.get("Content-Length", "0"))
                body = json.loads(self.rfile.read(n) or b"{}")
                hub.control(body)
            except (ValueError, TypeError, KeyError) as err:
                self._send(HTTPStatus.BAD_REQUEST, f"{err}\n".encode(), "text/plain")
                return
            self._send(HTTPStatus.OK, hub.latest()[1], "application/json")

    return Handler


def serve(hub: Hub, host: str, port: int) -> ThreadingHTTPServer:
    """Bind ``host:port`` (0: any free port) and serve in a daemon thread; returns the server
    (``server.server_address`` has the port; ``shutdown()`` stops it)."""
    page = resources.files("deploy.view").joinpath("page.html").read_bytes()
    server = ThreadingHTTPServer((host, port), _handler(hub, page, plotly_js()))
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True, name="view-http").start()
    return server
