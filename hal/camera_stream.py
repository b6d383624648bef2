"""Serving a camera over HTTP as MJPEG, the stream IP cameras give and `cv2.VideoCapture(URL)` opens.

`MjpegServer(render)` renders a frame with `render()` (H x W x 3 uint8 RGB) at `fps`, JPEG-encodes it
(cv2.imencode) and serves it with the stdlib http.server in a thread:

- `GET /stream.mjpg`: multipart/x-mixed-replace, one JPEG part per new frame (`hal.camera.OpenCVCamera`
  opens it by URL);
- `GET /frame.jpg`: the newest frame as one JPEG;
- `GET <path>` for each of `json_routes`: the JSON of what its callable returns.

`render` is only ever called from the server's one render thread, so a simulated scene behind it is never
posed from two threads at once.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Mapping
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import numpy as np

from hal.errors import CameraError

log = logging.getLogger(__name__)

STREAM_PATH = "/stream.mjpg"
FRAME_PATH = "/frame.jpg"
_BOUNDARY = "reachstackframe"


class MjpegServer:
    """An MJPEG-over-HTTP server of the frames `render()` returns (module docstring).

    host / port: where it listens (port 0: a free one; `port` says which after `start()`). fps: frames
    rendered per second. jpeg_quality: 0..100. json_routes: {path: callable returning a JSON-able dict}.
    Raises CameraError for bad settings and when the port cannot be bound.
    """

    def __init__(self, render: Callable[[], np.ndarray], host: str = "127.0.0.1", port: int = 0, fps: float = 30.0,
                 jpeg_quality: int = 95, json_routes: Mapping[str, Callable[[], dict[str, Any]]] | None = None) -> None:
        if not (np.isfinite(fps) and 0 < fps <= 240):
            raise CameraError(f"stream fps must be in (0, 240], got {fps}")
        if not 0 <= jpeg_quality <= 100:
            raise CameraError(f"JPEG quality must be 0..100, got {jpeg_quality}")
        if not 0 <= port <= 65535:
            raise CameraError(f"stream port must be 0..65535 (0: a free one), got {port}")
        self._render = render
        self.host, self.fps, self.jpeg_quality = host, fps, jpeg_quality
        self._requested_port = port
        self.json_routes = dict(json_routes or {})
        self.frames_rendered = 0
        self.render_errors = 0
        self._cond = threading.Condition()
        self._jpeg: bytes | None = None
        self._frame_id = 0
        self._stop = threading.Event()
        self._server: ThreadingHTTPServer | None = None
        self._threads: list[threading.Thread] = []

    @property
    def port(self) -> int:
        """The port it listens on (the requested one until `start()`)."""
        return self._server.server_address[1] if self._server is not None else self._requested_port

    @property
    def closed(self) -> bool:
        """True once `close()` was called."""
        return self._stop.is_set()

    @property
    def url(self) -> str:
        """The stream's URL, for `OpenCVCamera(url)` or `deploy --camera`."""
        return f"http://{self.host}:{self.port}{STREAM_PATH}"

    def start(self) -> MjpegServer:
        """Bind the port, start rendering and serving (idempotent). Raises CameraError when it cannot bind."""
        if self._server is not None:
            return self
        try:
            server = ThreadingHTTPServer((self.host, self._requested_port), _handler_for(self))
        except OSError as exc:
            raise CameraError(f"cannot serve the camera stream on {self.host}:{self._requested_port}: {exc}; "
                              "choose another port (0: a free one)") from None
        server.daemon_threads = True
        self._server = server
        self._stop.clear()
        self._threads = [threading.Thread(target=self._render_loop, name="mjpeg-render", daemon=True),
                         threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1},
                                          name="mjpeg-http", daemon=True)]
        for thread in self._threads:
            thread.start()
        return self

    def close(self) -> None:
        """Stop rendering and serving, release the port (idempotent)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads = []

    def __enter__(self) -> MjpegServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def next_jpeg(self, after_id: int, timeout_s: float) -> tuple[int, bytes] | None:
        """The first frame newer than `after_id` as (id, JPEG bytes), waiting up to `timeout_s` [s]; None on
        timeout or when closed."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._frame_id <= after_id or self._jpeg is None:
                remaining = deadline - time.monotonic()
                if self._stop.is_set() or remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._frame_id, self._jpeg

    def _render_loop(self) -> None:
        import cv2

        period = 1.0 / self.fps
        due = time.monotonic()
        while not self._stop.is_set():
            try:
                rgb = self._render()
                ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                           [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
                if not ok:
                    raise CameraError("cv2.imencode could not encode the frame as JPEG")
            except Exception:  # a render that fails once must not end the stream; it is logged and counted
                self.render_errors += 1
                log.exception("camera stream: rendering a frame failed")
            else:
                with self._cond:
                    self._jpeg = encoded.tobytes()
                    self._frame_id += 1
                    self.frames_rendered += 1
                    self._cond.notify_all()
            due = max(due + period, time.monotonic())
            self._stop.wait(due - time.monotonic())


def _handler_for(server: MjpegServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            path = self.path.split("?", 1)[0]
            if path == STREAM_PATH:
                self._stream()
            elif path == FRAME_PATH:
                frame = server.next_jpeg(-1, timeout_s=2.0)
                if frame is None:
                    self.send_error(503, "no frame rendered yet")
                else:
                    self._send(200, "image/jpeg", frame[1])
            elif path in server.json_routes:
                self._send(200, "application/json", json.dumps(server.json_routes[path]()).encode())
            else:
                routes = ", ".join([STREAM_PATH, FRAME_PATH, *server.json_routes])
                self.send_error(404, f"no such path; this server has {routes}")

        def _send(self, code: int, content_type: str, body: bytes) -> None:
            self.send_response(code)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _stream(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={_BOUNDARY}")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            last = 0
            try:
                while True:
                    frame = server.next_jpeg(last, timeout_s=1.0)
                    if frame is None:
                        if server.closed:
                            return
                        continue
                    last, jpeg = frame
                    self.wfile.write(f"--{_BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}"
                                     "\r\n\r\n".encode() + jpeg + b"\r\n")
                    self.wfile.flush()
            except (BrokenPipeError, ConnectionResetError):
                return  # the client went away

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (http.server's signature)
            log.debug("camera stream %s: " + format, self.address_string(), *args)

    return Handler
