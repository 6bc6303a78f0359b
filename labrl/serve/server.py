"""The ``labrl serve`` web server: the page's static files and its JSON endpoints.

Python's ``http.server`` (a thread per request), read-only, GET and HEAD only::

    /                         the page (static/index.html; the page routes by #hash)
    /static/<file>            app.js, app.css, vendor/ (uPlot), nothing else
    /api/index                every run and sweep under DIR, newest first
    /api/run?id=ID&since=N    a run; episodes from row N on (all, with recipe and meta, at 0)
    /api/trace?id=ID[&step=S] a run's newest (or step S's) captured awg-osc trace
    /api/sweep?id=ID          a sweep: trial counts and states, its figure's data, its trials

IDs are folder paths relative to DIR; nothing outside DIR is served. Bound to
loopback, the server answers only requests whose Host header names loopback
(a web page elsewhere cannot read the runs through DNS rebinding).
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import mimetypes
import socket
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from labrl.errors import InputError
from labrl.serve.scan import NotFound, Scanner

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css", ".txt": "text/plain"}
_LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1", "[::1]"}
_SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Content-Security-Policy": (
        "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
        "img-src 'self' data:; connect-src 'self'; frame-ancestors 'none'"
    ),
}


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host.strip("[]").lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def parse_port(text: str) -> int:
    """``--port`` as an integer 0-65535 (0: any free port); InputError otherwise."""
    try:
        port = int(str(text).strip())
    except ValueError:
        raise InputError(f"--port {text!r}: not a port number (0 to 65535)") from None
    if not 0 <= port <= 65535:
        raise InputError(f"--port {port}: out of range (0 to 65535)")
    return port


def static_files() -> dict[str, Path]:
    """URL path -> file for every file under static/ (the only files the server sends)."""
    files = {"/": STATIC_DIR / "index.html"}
    for p in STATIC_DIR.rglob("*"):
        if p.is_file() and not p.name.startswith("."):
            files["/static/" + p.relative_to(STATIC_DIR).as_posix()] = p
    return files


class LabrlServer(ThreadingHTTPServer):
    """A ThreadingHTTPServer with the scanner, the static files and the Host rule."""

    daemon_threads = True
    # SO_REUSEADDR lets a restart bind at once (no wait for TIME_WAIT); a port that another
    # socket listens on still fails with "Address already in use".
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], scanner: Scanner, loopback_only: bool):
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        self.scanner = scanner
        self.loopback_only = loopback_only
        self.files = static_files()
        super().__init__(address, Handler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        shown = f"[{host}]" if ":" in str(host) else host
        return f"http://{shown}:{port}/"


class Handler(BaseHTTPRequestHandler):
    server: LabrlServer
    server_version = "labrl-serve"
    sys_version = ""

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base's name
        log.debug("%s %s", self.address_string(), format % args)

    def do_HEAD(self) -> None:  # noqa: N802 - http.server's naming
        self._answer(head=True)

    def do_GET(self) -> None:  # noqa: N802
        self._answer(head=False)

    # -- dispatch -------------------------------------------------------------------------------
    def _answer(self, head: bool) -> None:
        if self.server.loopback_only and not self._host_is_loopback():
            return self._json({"error": "this server answers loopback names only"}, 403, head)
        url = urlsplit(self.path)
        query = {k: v[-1] for k, v in parse_qs(url.query).items()}
        scanner = self.server.scanner
        try:
            if url.path in self.server.files:
                return self._file(self.server.files[url.path], head)
            if url.path == "/api/index":
                body: Any = {"root": str(scanner.root), "entries": scanner.index()}
            elif url.path == "/api/run":
                body = scanner.run_detail(query.get("id", ""), _int(query.get("since"), 0))
            elif url.path == "/api/trace":
                step = query.get("step")
                body = scanner.trace(query.get("id", ""), None if step is None else _int(step, 0))
            elif url.path == "/api/sweep":
                body = scanner.sweep_detail(query.get("id", ""))
            else:
                return self._json({"error": f"no such page: {url.path}"}, 404, head)
        except NotFound as exc:
            return self._json({"error": str(exc)}, 404, head)
        except ValueError as exc:
            return self._json({"error": str(exc)}, 400, head)
        except Exception as exc:  # one bad folder must not stop the server
            log.exception("labrl serve: %s failed", self.path)
            return self._json({"error": f"{type(exc).__name__}: {exc}"}, 500, head)
        self._json(body, 200, head)

    def _host_is_loopback(self) -> bool:
        host = self.headers.get("Host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        return name.lower() in _LOOPBACK_NAMES or is_loopback(name)

    # -- responses --------------------------------------------------------------------------------
    def _send(self, status: int, ctype: str, data: bytes, head: bool, cache: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", cache)
        for k, v in _SECURITY_HEADERS.items():
            self.send_header(k, v)
        self.end_headers()
        if not head:
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):  # page closed
                self.wfile.write(data)

    def _json(self, body: Any, status: int, head: bool) -> None:
        data = json.dumps(body, allow_nan=False, separators=(",", ":")).encode()
        self._send(status, "application/json", data, head, "no-store")

    def _file(self, path: Path, head: bool) -> None:
        ctype = _TYPES.get(path.suffix) or mimetypes.guess_type(path.name)[0] or "text/plain"
        if ctype.startswith("text/"):
            ctype += "; charset=utf-8"
        self._send(HTTPStatus.OK, ctype, path.read_bytes(), head, "no-cache")


def _int(text: str | None, default: int) -> int:
    if text is None or text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"not an integer: {text!r}") from None


def make_server(root: Path, host: str = "127.0.0.1", port: int = 8765) -> LabrlServer:
    """A bound (not yet serving) server over the runs and sweeps under ``root``.

    Raises:
        InputError: ``root`` is not a folder, or the address cannot be bound.
    """
    root = Path(root)
    if not root.is_dir():
        what = "does not exist" if not root.exists() else "is not a folder"
        raise InputError(f"{root}: {what}; give the folder of the runs (default: runs)")
    try:
        return LabrlServer((host, port), Scanner(root), loopback_only=is_loopback(host))
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise InputError(f"--host {host} --port {port}: cannot listen there: {reason}") from None
