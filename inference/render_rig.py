"""``avrig animate --render``: the rig driven by the predictions, beside the input video, with
the sound, as an MP4 a person can watch instead of reading numbers.

:class:`RigRenderer` draws a blendshape rig (``fitting.rig``: neutral + 52 deltas, head
frame in mm, the face toward -z) posed by a frame's head rotation: orthographic, vertices
facing away culled, the rest splatted far to near (near ones win), shaded by the cosine of
their normal to the viewing direction. It is a picture for checking, not a renderer. :class:`RenderSink` composes each frame
(input picture left, rig right; the rig alone for a sound) and encodes H.264 + AAC with
PyAV; frame times are the media times, so picture and sound stay where the file had them.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from inference.media import AUDIO_RATE_HZ, MediaError, MediaInfo, Sound, require_av
from inference.outputs import LiveFrame


class RigRenderer:
    """Draws ``rig`` (``neutral_mm``, ``faces``, ``deltas_mm``) into a ``size_px`` square."""

    def __init__(self, rig: Any, size_px: int = 360) -> None:
        self.neutral = np.asarray(rig.neutral_mm, np.float64)
        self.faces = np.asarray(rig.faces, np.int64)
        self.deltas = np.asarray(rig.deltas_mm, np.float64).reshape(len(rig.deltas_mm), -1)
        self.size = int(size_px)
        lo, hi = self.neutral.min(axis=0), self.neutral.max(axis=0)
        self.centre = (lo + hi) / 2.0
        self.scale = 0.8 * self.size / float(max(hi[0] - lo[0], hi[1] - lo[1]))

    def draw(self, weights: npt.ArrayLike, head_pose: npt.ArrayLike) -> npt.NDArray[np.uint8]:
        """The posed rig as a BGR picture: each vertex facing the camera splatted as a small
        square, far to near (near ones win), shaded by its normal's cosine to the view;
        vectorised, a few ms for the generic rig's 11.6k vertices."""
        import cv2

        from fitting.geometry import axis_angle_to_matrix

        w = np.asarray(weights, np.float64).reshape(-1)
        v = self.neutral + (w @ self.deltas).reshape(self.neutral.shape)
        r = axis_angle_to_matrix(np.asarray(head_pose, np.float64).reshape(-1)[:3])
        v = (v - self.centre) @ r.T
        tri = v[self.faces]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        vn = np.zeros_like(v)
        for k in range(3):  # bincount: the sum of each vertex's face normals, fast
            for c in range(3):
                vn[:, c] += np.bincount(self.faces[:, k], weights=fn[:, c], minlength=len(v))
        vn /= np.linalg.norm(vn, axis=1, keepdims=True) + 1e-12
        facing = vn[:, 2] < 0  # toward the camera, which looks along +z
        order = np.argsort(-v[facing, 2])  # far (large z) first, near last
        xy = (v[facing][order, :2] * self.scale + self.size / 2.0).round().astype(np.int64)
        shade = (50 + 200 * -vn[facing][order, 2]).clip(0, 255).astype(np.uint8)
        img = np.full((self.size, self.size, 3), 24, np.uint8)
        colour = np.stack([shade, shade, (shade * 0.9).astype(np.uint8)], axis=1)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                x, y = xy[:, 0] + dx, xy[:, 1] + dy
                ok = (x >= 0) & (x < self.size) & (y >= 0) & (y < self.size)
                img[y[ok], x[ok]] = colour[ok]
        return cv2.medianBlur(img, 3)


def _even(x: int) -> int:
    return x + (x % 2)


class RenderSink:
    """Writes the side-by-side MP4 (``send_media`` per frame; the sound on ``close``).

    Raises:
        MediaError: the file cannot be written.
    """

    def __init__(
        self, path: Path, info: MediaInfo, sound: Sound | None, rig: Any, height_px: int = 360
    ) -> None:
        av = require_av()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.info = info
        self.sound = sound
        self.h = _even(height_px)
        self.video_w = (
            _even(round(info.width * self.h / info.height)) if info.kind == "video" else 0
        )
        self.renderer = RigRenderer(rig, self.h)
        fps = info.fps if info.kind == "video" and info.fps > 0 else 30.0
        self.rate = Fraction(fps).limit_denominator(1001)
        try:
            self._out = av.open(str(self.path), "w")
        except (av.error.FFmpegError, OSError) as e:  # type: ignore[attr-defined]
            raise MediaError(
                f"cannot write {self.path} ({e}).", hint="Choose a writable .mp4 path."
            ) from None
        codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
        self._v = self._out.add_stream(codec, rate=self.rate)
        self._v.width, self._v.height = self.video_w + self.h, self.h
        self._v.pix_fmt = "yuv420p"
        self._zero_ns: int | None = None
        self._a: Any = None
        self._audio_done = 0  # samples written
        if sound is not None and sound.samples.size:
            self._zero_ns = sound.t0_ns
            self._a = self._out.add_stream("aac", rate=AUDIO_RATE_HZ)
            self._a.layout = "mono"
        self._last_pts = -1
        self.frames = 0
        self._closed = False

    def send_media(
        self, frame: LiveFrame, bgr: npt.NDArray[np.uint8] | None, landmarks: Any
    ) -> None:
        import cv2

        av = require_av()
        if self._zero_ns is None:
            self._zero_ns = frame.t_host_ns
        rig = self.renderer.draw(frame.blendshapes, frame.head_pose)
        if bgr is not None and self.video_w:
            left = cv2.resize(bgr, (self.video_w, self.h), interpolation=cv2.INTER_AREA)
            if frame.face_box is not None:
                s = self.h / bgr.shape[0]
                x0, y0, x1, y1 = (round(c * s) for c in frame.face_box)
                cv2.rectangle(left, (x0, y0), (x1, y1), (80, 220, 80), 1)
            picture = np.concatenate([left, rig], axis=1)
        else:
            picture = rig
        cv2.putText(picture, f"{frame.modalities}  {frame.confidence:.2f}", (8, self.h - 10),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (220, 220, 220), 1, cv2.LINE_AA)  # fmt: skip
        pts = round((frame.t_host_ns - self._zero_ns) * self.rate / 1_000_000_000)
        pts = max(pts, self._last_pts + 1)
        self._last_pts = pts
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(picture), format="bgr24")
        vf.pts = pts
        vf.time_base = Fraction(1) / self.rate
        for packet in self._v.encode(vf):
            self._out.mux(packet)
        self.frames += 1
        # the sound up to a little past this frame, so the file stays interleaved
        self._write_sound(until=(frame.t_host_ns - self._zero_ns) * AUDIO_RATE_HZ // 10**9 + 4096)

    def _write_sound(self, until: int | None = None) -> None:
        av = require_av()
        if self._a is None or self.sound is None:
            return
        samples = self.sound.samples
        stop = samples.size if until is None else min(samples.size, max(0, until))
        block = 1024
        while self._audio_done < stop:
            start = self._audio_done
            chunk = samples[start : min(start + block, stop if until is None else samples.size)]
            if until is not None and chunk.size < block and start + chunk.size < samples.size:
                break  # whole blocks until the end
            af = av.AudioFrame.from_ndarray(
                chunk.reshape(1, -1).copy(), format="s16", layout="mono"
            )
            af.sample_rate = AUDIO_RATE_HZ
            af.pts = start
            af.time_base = Fraction(1, AUDIO_RATE_HZ)
            for packet in self._a.encode(af):
                self._out.mux(packet)
            self._audio_done = start + chunk.size
        if until is None:
            for packet in self._a.encode(None):
                self._out.mux(packet)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for packet in self._v.encode(None):
            self._out.mux(packet)
        self._write_sound()
        self._out.close()

    def __enter__(self) -> RenderSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
