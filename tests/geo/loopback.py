"""A loopback HTTP file server and the real-data paths shared by the geo download tests.

Every URL it serves is on 127.0.0.1; no test that uses it touches the internet.
"""

from __future__ import annotations

import io
import re
import socket
import threading
import zipfile
from collections.abc import Callable, Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import TracebackType
from typing import Self, TypeVar

import pytest

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
EMS_DIR = SHARED / "emsr517_aoi15_grading_v1"
HGT = SHARED / "srtm3" / "N50E007.hgt"
PRODUCT = "EMSR517_AOI15_GRA_PRODUCT_r1_RTP01_v1"
OBSERVED_EVENT = "EMSR517_AOI15_GRA_PRODUCT_observedEventA_r1_v1.json"
OBSERVED_EVENT_SHA = "075015107cc469578ee0c91a70703d3656d304b768e459ccb68dbfd79b858f1f"
NO_SHARED = f"real data not found at {SHARED} (../shared/data beside the repository)"

needs_shared = pytest.mark.skipif(not (EMS_DIR.is_dir() and HGT.is_file()), reason=NO_SHARED)


def official_zip_bytes() -> bytes:
    """The GeoJSON layers of the real product, zipped like the official vector package.

    Skips the calling test where ../shared/data is absent.
    """
    if not (EMS_DIR.is_dir() and HGT.is_file()):
        pytest.skip(NO_SHARED)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for layer in sorted(EMS_DIR.glob("*.json")):
            archive.write(layer, arcname=layer.name)
    return buffer.getvalue()


def shared_bytes(path: Path) -> bytes:
    """The bytes of a file under ../shared/data; skips the calling test where it is absent."""
    if not path.is_file():
        pytest.skip(NO_SHARED)
    return path.read_bytes()


def free_port() -> int:
    """A loopback TCP port nobody listens on (bound, then released)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
    return port


def reply(handler: BaseHTTPRequestHandler, status: int, body: bytes, content_type: str) -> None:
    """Send a whole response with a Content-Length."""
    handler.send_response(status)
    handler.send_header("Content-Type", content_type)
    handler.send_header("Content-Length", str(len(body)))
    handler.end_headers()
    handler.wfile.write(body)


class Server:
    """A threaded loopback file server with Range/206/416 support and injectable failures.

    GET serves ``files`` (404 otherwise); a subclass adds routes by overriding :meth:`answer`.
    Use it as a context manager: it serves between ``__enter__`` and ``__exit__``.

    Attributes:
        files: URL path → body.
        fail_503: URL path → how many of the next requests answer 503.
        drop_after: URL path → bytes sent before the connection is dropped (next request only).
        requests: (method, path) of every request, in arrival order.
        headers: The request headers of each entry of ``requests``.
        bodies: The request body of each entry of ``requests`` (empty for GET).
    """

    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        self.fail_503: dict[str, int] = {}
        self.drop_after: dict[str, int] = {}
        self.requests: list[tuple[str, str]] = []
        self.headers: list[dict[str, str]] = []
        self.bodies: list[bytes] = []
        self.lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, format: str, *args: object) -> None:  # noqa: A002
                pass

            def do_GET(self) -> None:  # noqa: N802
                server._serve(self, "GET")

            def do_POST(self) -> None:  # noqa: N802
                server._serve(self, "POST")

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,),
                                       daemon=True)

    def __enter__(self) -> Self:
        self.thread.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def url(self, path: str) -> str:
        return self.base + path

    def gets(self, path: str) -> list[dict[str, str]]:
        """The headers of every GET of ``path``, in arrival order."""
        with self.lock:
            seen = list(zip(self.requests, self.headers, strict=True))
        return [headers for (method, p), headers in seen if method == "GET" and p == path]

    def answer(self, handler: BaseHTTPRequestHandler, method: str, path: str,
               body: bytes) -> bool:
        """Hook for extra routes, called after the 503 check: True once it has replied."""
        return False

    def _serve(self, handler: BaseHTTPRequestHandler, method: str) -> None:
        path = handler.path.split("?")[0]
        body = b""
        if method == "POST":
            body = handler.rfile.read(int(handler.headers.get("Content-Length", "0")))
        with self.lock:
            self.requests.append((method, path))
            self.headers.append(dict(handler.headers.items()))
            self.bodies.append(body)
            fail = self.fail_503.get(path, 0)
            if fail:
                self.fail_503[path] = fail - 1
            drop = self.drop_after.pop(path, None)
        if fail:
            handler.send_error(503, "Service Unavailable")
            return
        if self.answer(handler, method, path, body):
            return
        data = self.files.get(path) if method == "GET" else None
        if data is None:
            handler.send_error(404, "Not Found")
            return
        self._send_file(handler, data, drop)

    @staticmethod
    def _send_file(handler: BaseHTTPRequestHandler, data: bytes, drop: int | None) -> None:
        start, status = 0, 200
        match = re.fullmatch(r"bytes=(\d+)-", handler.headers.get("Range", ""))
        if match:
            start = int(match.group(1))
            if start >= len(data):
                handler.send_response(416)
                handler.send_header("Content-Range", f"bytes */{len(data)}")
                handler.send_header("Content-Length", "0")
                handler.end_headers()
                return
            status = 206
        chunk = data[start:]
        handler.send_response(status)
        handler.send_header("Content-Type", "application/octet-stream")
        handler.send_header("Content-Length", str(len(chunk)))
        handler.send_header("Accept-Ranges", "bytes")
        if status == 206:
            handler.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        handler.end_headers()
        if drop is not None:
            # Promise the whole body, send part of it, then hang up.
            handler.wfile.write(chunk[:drop])
            handler.wfile.flush()
            handler.close_connection = True
            handler.connection.shutdown(socket.SHUT_RDWR)
            return
        handler.wfile.write(chunk)


S = TypeVar("S", bound=Server)


def server_fixture(cls: type[S]) -> Callable[[], Iterator[S]]:
    """A function-scoped pytest fixture: a fresh ``cls()`` serving for the length of one test.

    Assign it in a test module as ``server = server_fixture(Server)``.
    """

    @pytest.fixture
    def server() -> Iterator[S]:
        with cls() as srv:
            yield srv

    return server
