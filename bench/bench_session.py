"""Session file throughput: write (device JPEGs, and sim images the writer encodes), read,
summary and recovery, in MB/s. Prints figures; never part of the test pass/fail.

    python bench/bench_session.py [--seconds 10] [--out DIR]

Content: RGB 1280x720 at 60 fps, depth 640x400 at 30 fps (a smooth head-like surface with
noise and holes, as the OAK gives), 16 kHz audio in 10 ms blocks, all with synthetic host
times (the writer runs as fast as it can, not in real time). "Input" is the payload handed
to the writer (JPEG + raw depth + samples); "file" is what lands on disk after zstd.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from capture.messages import NS_PER_S, AudioBlock, CameraCalibration, DepthFrame, Stamp, VideoFrame
from sync.session import SessionReader, SessionWriter, WriterConfig, recover


def _content(rng: np.random.Generator) -> tuple[list[np.ndarray], list[bytes], list[np.ndarray]]:
    """One second of distinct frames (60 RGB, 30 depth), so zstd finds no repeats in a chunk."""
    y, x = np.mgrid[0:720, 0:1280].astype(np.float32)
    base = np.stack(
        [128 + 60 * np.sin(x / 40), 128 + 60 * np.cos(y / 30), 128 + 40 * np.sin((x + y) / 70)], -1
    )
    imgs, jpegs = [], []
    for _ in range(60):
        img = np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)
        ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        imgs.append(img)
        jpegs.append(jpeg.tobytes())
    dy, dx = np.mgrid[0:400, 0:640].astype(np.float32)
    r2 = ((dx - 320) / 150) ** 2 + ((dy - 200) / 190) ** 2
    surface = np.where(r2 < 1, 600 - 80 * np.sqrt(np.clip(1 - r2, 0, 1)), 1500)
    depths = []
    for _ in range(30):
        d = surface + rng.normal(0, 2, surface.shape)
        d[rng.random(d.shape) < 0.03] = 0
        depths.append(d.astype(np.uint16))
    return imgs, jpegs, depths


def write(
    path: Path, seconds: float, encode_in_writer: bool, fsync: str
) -> tuple[float, float, int]:
    """(seconds inside write_* calls, seconds until the file is closed, payload bytes)."""
    rng = np.random.default_rng(0)
    imgs, jpegs, depths = _content(rng)
    audio = rng.integers(-3000, 3000, 160, dtype=np.int16)
    t0 = 1000 * NS_PER_S
    events = [(t0 + i * NS_PER_S // 60, "rgb", i) for i in range(int(seconds * 60))]
    events += [(t0 + i * NS_PER_S // 30, "depth", i) for i in range(int(seconds * 30))]
    events += [(t0 + i * NS_PER_S // 100, "audio", i) for i in range(int(seconds * 100))]
    events.sort()
    cfg = WriterConfig(fsync=fsync)  # type: ignore[arg-type]
    start = time.perf_counter()
    with SessionWriter(path, {"subject": "b", "take": "b", "backend": "bench"}, cfg) as w:
        w.write_calibration(CameraCalibration(1280, 720, 900, 900, 640, 360), t0)
        for t, kind, i in events:
            s = Stamp(t - t0, i, f"bench:{kind}", t)
            if kind == "rgb":
                frame = (
                    VideoFrame(s, 1280, 720, image=imgs[i % 60])
                    if encode_in_writer
                    else VideoFrame(s, 1280, 720, jpeg=jpegs[i % 60])
                )
                w.write_rgb(frame, t)
            elif kind == "depth":
                w.write_depth(DepthFrame(s, depths[i % 30]), t)
            else:
                w.write_audio(AudioBlock(s, audio, 16_000, 160 * i), t)
        calls_s = time.perf_counter() - start
    return calls_s, time.perf_counter() - start, w.bytes_in


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="take length (log time)")
    ap.add_argument("--out", type=Path, default=None, help="directory (default: a temp dir)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="avrig-bench-"))
    out.mkdir(parents=True, exist_ok=True)
    mb = 1e6
    print(f"take: {args.seconds:.0f} s of 720p60 JPEG + 400p30 depth + 16 kHz audio, in {out}")
    for label, encode, fsync in (
        ("device JPEG, fsync per chunk", False, "chunk"),
        ("device JPEG, fsync at close ", False, "close"),
        ("sim images, writer encodes  ", True, "chunk"),
    ):
        path = out / f"{label.split(',')[0].replace(' ', '_')}_{fsync}.mcap"
        path.unlink(missing_ok=True)
        calls_s, secs, bytes_in = write(path, args.seconds, encode, fsync)
        size = path.stat().st_size
        print(
            f"write {label}: {secs:6.2f} s  {bytes_in / mb / secs:7.1f} MB/s in, "
            f"{size / mb / secs:7.1f} MB/s to disk  ({args.seconds / secs:5.1f}x real time; "
            f"file {size / mb:.1f} MB, zstd ratio {bytes_in / size:.2f}); callers spent "
            f"{calls_s:.2f} s in write_*"
        )
    path = out / "device_JPEG_chunk.mcap"
    size = path.stat().st_size
    t = time.perf_counter()
    with SessionReader(path) as r:
        n = sum(1 for _ in r.messages())
    secs = time.perf_counter() - t
    print(f"read + decode {n} messages: {secs:6.2f} s  {size / mb / secs:7.1f} MB/s of file")
    t = time.perf_counter()
    with SessionReader(path) as r:
        s = r.summary()
    print(f"summary: {time.perf_counter() - t:6.2f} s  ({s.chunks} chunks)")
    cut = out / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(size * 0.8)])
    t = time.perf_counter()
    rep = recover(cut, out / "recovered.mcap")
    secs = time.perf_counter() - t
    print(
        f"recover 80% of the file: {secs:6.2f} s  {size * 0.8 / mb / secs:7.1f} MB/s; kept "
        f"{rep.messages} messages, {rep.chunks_read} chunks, dropped {rep.bytes_dropped} bytes"
    )


if __name__ == "__main__":
    main()
