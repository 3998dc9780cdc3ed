"""The operator's preview page: a small local web server showing what the live pipeline sees and
predicts.

One page (``preview_page.html``, beside this module) shows the colour frame with the crop box,
52 bars with the blendshape names and values, an avatar (the rig's mesh driven by the
predictions, drawn in the browser), an audio level meter, latency (p50/p99 of the latency
avrig adds and of end-to-end) and sync health (bundle completeness, drops, whatever the
pipeline passes in ``stats``).

Transport: Server-Sent Events over the standard library's ``ThreadingHTTPServer``: no
dependency, one long-lived GET per browser tab, and the browser reconnects by itself. SSE
is one-way (server to page), which is all a preview needs; a WebSocket library would add a
dependency for a back channel nobody uses.

Never blocks the caller: :meth:`PreviewServer.publish` copies the frame into a one-slot
mailbox and returns (microseconds). JPEG encoding runs on the server's own thread at
``jpeg_fps`` at most; each client thread sends the newest state at ``state_fps`` at most,
and states a slow client never saw are counted as dropped (``stats.dropped``), not queued.

Routes: ``/`` the page, ``/events`` the SSE stream, ``/mesh.json`` + ``/mesh.bin`` the
avatar's mesh (sent once; see :func:`pack_mesh`), ``/state.json`` the newest state once
(for scripts and tests). ``/?burst=N`` makes the page take N messages and then stop
listening: a headless browser's virtual clock (``--virtual-time-budget``) waits for open
requests, so screenshots and tests need streams that finish.
"""

from __future__ import annotations

import base64
import errno
import json
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import numpy as np
import numpy.typing as npt

from fitting.arkit import BLENDSHAPE_NAMES
from inference.outputs import LiveFrame, OutputError
from inference.runtime import lower_thread_priority

PAGE = Path(__file__).with_name("preview_page.html")
LATENCY_WINDOW_FRAMES = 300


@dataclass(frozen=True)
class PreviewMesh:
    """A mesh the page can animate: any triangle mesh with linear blendshapes.

    ``neutral_mm`` (V, 3) and ``deltas_mm`` (52, V, 3) in the head frame (x right, y down,
    z away from the camera, the face toward -z), ``faces`` (F, 3) vertex indices.
    """

    neutral_mm: npt.NDArray[np.float32]
    faces: npt.NDArray[np.uint32]
    deltas_mm: npt.NDArray[np.float32]

    @staticmethod
    def from_rig(rig: Any) -> PreviewMesh:
        """From a ``fitting.rig.FaceRig`` (or anything with the same three arrays)."""
        return PreviewMesh(
            np.asarray(rig.neutral_mm, np.float32),
            np.asarray(rig.faces, np.uint32),
            np.asarray(rig.deltas_mm, np.float32),
        )


def pack_mesh(mesh: PreviewMesh, min_delta_mm: float = 1e-3) -> tuple[dict[str, Any], bytes]:
    """The mesh as a JSON header and one little-endian binary blob.

    Blob: neutral float32 (V*3), faces uint32 (F*3), then per blendshape the vertices it
    moves (sparse: a shape moves a few hundred of the ~10k vertices): indices uint32 (n_i)
    and their deltas float32 (n_i*3). The header has V, F and the n_i in ARKit order.
    """
    v = np.ascontiguousarray(mesh.neutral_mm, dtype="<f4")
    f = np.ascontiguousarray(mesh.faces, dtype="<u4")
    d = np.asarray(mesh.deltas_mm, dtype=np.float32)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError("the mesh needs neutral (V, 3) and faces (F, 3)")
    if d.shape != (len(BLENDSHAPE_NAMES), *v.shape):
        raise ValueError(f"deltas must be (52, {v.shape[0]}, 3), got {d.shape}")
    parts = [v.tobytes(), f.tobytes()]
    counts = []
    for delta in d:
        idx = np.flatnonzero(np.abs(delta).max(axis=1) > min_delta_mm).astype("<u4")
        counts.append(int(idx.size))
        parts += [idx.tobytes(), np.ascontiguousarray(delta[idx], dtype="<f4").tobytes()]
    header = {"vertices": int(v.shape[0]), "faces": int(f.shape[0]), "shape_counts": counts,
              "names": list(BLENDSHAPE_NAMES)}  # fmt: skip
    return header, b"".join(parts)


@dataclass
class PreviewStats:
    """Counts of the preview server: states published, JPEGs made, states clients missed."""

    published: int = 0
    jpegs: int = 0
    dropped: int = 0
    clients: int = 0


def _percentiles_ms(values: deque[int]) -> dict[str, float] | None:
    if not values:
        return None
    a = np.fromiter(values, dtype=np.float64) / 1e6
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


class PreviewServer:
    """Serves the preview page on ``http://host:port/`` (loopback by default).

    Args:
        host: interface to bind; 127.0.0.1 keeps the page on this machine.
        port: TCP port; 0 picks a free one (see ``url``).
        mesh: the avatar's mesh; None shows no avatar.
        jpeg_fps: most JPEG frames per second pushed to the page.
        state_fps: most state updates per second pushed to each page.
        jpeg_quality: 0-100.

    Raises:
        OutputError: the port is in use or cannot be bound.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        mesh: PreviewMesh | None = None,
        jpeg_fps: float = 15.0,
        state_fps: float = 30.0,
        jpeg_quality: int = 75,
    ) -> None:
        if not (0 < jpeg_fps <= 60 and 0 < state_fps <= 120 and 1 <= jpeg_quality <= 100):
            raise OutputError(
                f"preview rates {jpeg_fps}/{state_fps} fps or quality {jpeg_quality} out of range",
                hint="Use jpeg_fps in (0, 60], state_fps in (0, 120], quality 1-100.",
            )
        self.stats = PreviewStats()
        self._jpeg_period_s = 1.0 / jpeg_fps
        self._state_period_s = 1.0 / state_fps
        self._jpeg_quality = int(jpeg_quality)
        self._cond = threading.Condition()
        self._state: dict[str, Any] | None = None
        self._version = 0
        self._bgr: npt.NDArray[np.uint8] | None = None
        self._bgr_box: tuple[float, ...] | None = None
        self._bgr_version = 0
        self._jpeg: str | None = None  # base64
        self._jpeg_version = 0
        self._added = deque[int](maxlen=LATENCY_WINDOW_FRAMES)
        self._e2e = deque[int](maxlen=LATENCY_WINDOW_FRAMES)
        self._closed = False
        self._mesh_header, self._mesh_blob = (None, b"") if mesh is None else pack_mesh(mesh)
        # The page gets the 52 names baked in, so its bars exist before any state arrives.
        self._page = PAGE.read_bytes().replace(
            b"/*AVRIG_NAMES*/null", json.dumps(list(BLENDSHAPE_NAMES)).encode()
        )

        handler = _make_handler(self)
        try:
            self._httpd = ThreadingHTTPServer((host, port), handler)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise OutputError(
                    f"The preview port {port} on {host} is in use.",
                    hint="Use --preview PORT with another port (or stop what holds it).",
                ) from None
            raise OutputError(
                f"Cannot serve the preview on {host}:{port} ({exc.strerror or exc}).",
                hint="Use --preview PORT with another port, or bind 127.0.0.1.",
            ) from None
        self._httpd.daemon_threads = True
        self._serve = threading.Thread(
            target=self._httpd.serve_forever, name="preview-http", daemon=True
        )
        self._encoder = threading.Thread(target=self._encode_loop, name="preview-jpeg", daemon=True)
        self._serve.start()
        self._encoder.start()

    @property
    def url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}/"

    # -- the caller's side (never blocks) --------------------------------------------------

    def publish(
        self,
        live_frame: LiveFrame,
        bgr: npt.NDArray[np.uint8] | None = None,
        audio_level_db: float | None = None,
        stats: Mapping[str, Any] | None = None,
    ) -> None:
        """Offer one frame's results to the page (returns at once; older states that no
        page has fetched yet are replaced, and counted as dropped per client).

        ``bgr`` is the colour frame (copied); ``audio_level_db`` the audio block's level in
        dBFS; ``stats`` any JSON-able sync-health figures (bundle completeness, drops...).
        """
        if live_frame.added_latency_ns is not None:
            self._added.append(live_frame.added_latency_ns)
        if live_frame.end_to_end_latency_ns is not None:
            self._e2e.append(live_frame.end_to_end_latency_ns)
        state = {
            "seq": live_frame.seq,
            "t_host_ns": live_frame.t_host_ns,
            "blendshapes": [round(v, 4) for v in live_frame.blendshapes.tolist()],
            "head_pose": live_frame.head_pose.tolist(),
            "video_ok": live_frame.video_ok,
            "audio_ok": live_frame.audio_ok,
            "modalities": live_frame.modalities,
            "confidence": round(live_frame.confidence, 4),
            "face_box": live_frame.face_box,
            "audio_level_db": None if audio_level_db is None else float(audio_level_db),
            "stats": dict(stats) if stats is not None else {},
        }
        frame_copy = None if bgr is None else np.array(bgr, dtype=np.uint8, copy=True)
        with self._cond:
            self._state = state
            self._version += 1
            self.stats.published += 1
            if frame_copy is not None:
                self._bgr = frame_copy
                self._bgr_box = live_frame.face_box
                self._bgr_version += 1
            self._cond.notify_all()

    def close(self) -> None:
        """Stop serving (open pages lose their stream and retry on their own)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._encoder.join(timeout=2.0)

    def __enter__(self) -> PreviewServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- server threads --------------------------------------------------------------------

    def publish_jpeg(self, jpeg: bytes, size: tuple[int, int]) -> None:
        """Offer the colour frame as the camera's own JPEG (``size``: its width and height):
        the page shows it as it is, so the publisher need not decode it nor the encoder
        thread encode it again (returns at once)."""
        text = base64.b64encode(jpeg).decode("ascii")
        with self._cond:
            self._jpeg = text
            self._jpeg_size = (int(size[0]), int(size[1]))
            self._jpeg_version += 1
            self.stats.jpegs += 1
            self._cond.notify_all()

    @property
    def image_period_s(self) -> float:
        """The page's image is encoded at most this often: a publisher need not hand over
        frames more often."""
        return self._jpeg_period_s

    def _encode_loop(self) -> None:
        import cv2

        lower_thread_priority()  # the live worker's frames come before the page's image
        done = 0
        while True:
            with self._cond:
                self._cond.wait_for(lambda d=done: self._closed or self._bgr_version > d)
                if self._closed:
                    return
                bgr, done = self._bgr, self._bgr_version
            assert bgr is not None
            t0 = time.monotonic()
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self._jpeg_quality])
            if ok:
                text = base64.b64encode(buf.tobytes()).decode("ascii")
                with self._cond:
                    self._jpeg = text
                    self._jpeg_size = (int(bgr.shape[1]), int(bgr.shape[0]))
                    self._jpeg_version += 1
                    self.stats.jpegs += 1
                    self._cond.notify_all()
            time.sleep(max(0.0, self._jpeg_period_s - (time.monotonic() - t0)))

    def snapshot(self) -> dict[str, Any] | None:
        """The newest state with the latency figures and the server's counts."""
        with self._cond:
            if self._state is None:
                return None
            state = dict(self._state)
        state["latency_ms"] = {
            "added": _percentiles_ms(self._added),
            "end_to_end": _percentiles_ms(self._e2e),
        }
        state["preview"] = {"published": self.stats.published, "dropped": self.stats.dropped,
                            "clients": self.stats.clients, "jpegs": self.stats.jpegs}  # fmt: skip
        return state

    def _stream(self, write: Any, max_messages: int | None = None) -> None:
        """One client's SSE loop: newest state at most ``state_fps``, JPEG when new; ends
        after ``max_messages`` when given (the page then reconnects)."""
        sent_version, sent_jpeg, n_sent = 0, 0, 0
        write(b"retry: 200\n\n")
        with self._cond:
            self.stats.clients += 1
        try:
            while True:
                t0 = time.monotonic()
                with self._cond:
                    fresh = self._cond.wait_for(
                        lambda v=sent_version: self._closed or self._version > v, timeout=1.0
                    )
                    if self._closed:
                        return
                    version = self._version
                    jpeg = self._jpeg if self._jpeg_version > sent_jpeg else None
                    jpeg_version = self._jpeg_version
                    jpeg_size = getattr(self, "_jpeg_size", None)
                if not fresh:
                    write(b": keep-alive\n\n")
                    continue
                if sent_version and version - sent_version > 1:
                    with self._cond:
                        self.stats.dropped += version - sent_version - 1
                state = self.snapshot()
                message = {"state": state}
                if jpeg is not None:
                    message["jpeg"] = jpeg
                    message["jpeg_size"] = jpeg_size
                    sent_jpeg = jpeg_version
                write(b"data: " + json.dumps(message).encode() + b"\n\n")
                sent_version = version
                n_sent += 1
                if max_messages is not None and n_sent >= max_messages:
                    return
                time.sleep(max(0.0, self._state_period_s - (time.monotonic() - t0)))
        finally:
            with self._cond:
                self.stats.clients -= 1


def _make_handler(server: PreviewServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: Any) -> None:
            pass  # a preview must not spam the operator's terminal

        def _send(self, body: bytes, content_type: str) -> None:
            self.send_response(200)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            path, _, query = self.path.partition("?")
            if path in ("/", "/index.html"):
                self._send(server._page, "text/html; charset=utf-8")
            elif path == "/mesh.json":
                self._send(json.dumps(server._mesh_header).encode(), "application/json")
            elif path == "/mesh.bin":
                self._send(server._mesh_blob, "application/octet-stream")
            elif path == "/state.json":
                self._send(json.dumps(server.snapshot()).encode(), "application/json")
            elif path == "/events":
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-store")
                self.send_header("Connection", "close")
                self.end_headers()
                self.close_connection = True

                def write(data: bytes) -> None:
                    self.wfile.write(data)
                    self.wfile.flush()

                burst = parse_qs(query).get("burst", [""])[0]
                try:
                    server._stream(write, int(burst) if burst.isdigit() else None)
                except (TimeoutError, BrokenPipeError, ConnectionResetError):
                    pass  # the page went away
            else:
                self.send_error(404)

    return Handler
