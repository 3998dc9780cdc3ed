"""Recording at real-time pacing: does a long take keep up with no drop, and what does it cost?

    python bench/bench_record.py [--seconds 600] [--clip TAKE.mcap] [--out DIR]

An OAK hands over frames already encoded (on-device MJPEG), so the recording path never
encodes video. This benchmark does the same with a bench-only device pair that loops a short
pre-encoded clip in real time, with realistic stamps: a camera clock with an offset and a
+40 ppm drift, SDK host stamps with 0.5 ms jitter, 8 ms transport latency (plus an
exponential tail), RGB 60 fps and depth 30 fps; a microphone at 16 kHz in 10 ms blocks on a
-25 ppm sample clock, ADC stamps with 1 ms jitter, 10 ms transport. The clip is 1 s of the
simulator's rendering (RGB upscaled to the OAK's 1280x720 and JPEG-encoded at quality 92,
depth 640x400 as rendered, speech audio), or the first second of a recorded take (``--clip``).

The take goes through the real :class:`~sync.recorder.Recorder` (router, synchroniser,
SessionWriter with fsync per chunk). Printed: drops per stream, the CPU share (of one core)
of the synchroniser (the pump thread minus its time inside the writer's methods), of the
writer (its time in the pump thread plus its own thread), of the device threads, and of the
whole process; the writer's input and file rates in MB/s. Per-thread CPU comes from
``/proc/self/task/<tid>/stat`` (Linux), sampled at every status interval.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from capture.errors import DeviceTimeout
from capture.messages import (
    NS_PER_S,
    AudioBlock,
    AudioMode,
    CameraCalibration,
    CameraMessage,
    CameraMode,
    DepthFrame,
    DeviceInfo,
    Stamp,
    VideoFrame,
)
from capture.protocols import OpenCloseContext
from sync.recorder import RecordConfig, Recorder, RecordStatus

CLK_TCK = os.sysconf("SC_CLK_TCK")


# -- the clip ----------------------------------------------------------------------------------


def clip_from_sim(cache: Path | None) -> tuple[list[bytes], list[np.ndarray], np.ndarray, Any]:
    """One second of the simulator: 60 RGB JPEGs (1280x720), 30 depth frames, the audio."""
    from sim.config import SimConfig
    from sim.devices import SimWorld

    world = SimWorld(SimConfig(duration_s=1.2), cache_dir=cache, progress=print)
    jpegs: list[bytes] = []
    depths: list[np.ndarray] = []
    with world.camera as cam:
        while len(jpegs) < 60 or len(depths) < 30:
            msg = cam.read(timeout_s=30.0)
            if isinstance(msg, VideoFrame) and len(jpegs) < 60:
                big = cv2.resize(msg.bgr(), (1280, 720), interpolation=cv2.INTER_LINEAR)
                jpegs.append(cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes())
            elif isinstance(msg, DepthFrame) and len(depths) < 30:
                depths.append(np.array(msg.depth_mm))
    audio = np.asarray(world.performance.mic_audio, np.int16)
    cal = world.calibration.scaled(1280, 720)
    return jpegs, depths, audio, cal


def clip_from_take(path: Path) -> tuple[list[bytes], list[np.ndarray], np.ndarray, Any]:
    """The first second (60 RGB, 30 depth) and the first 5 s of audio of a recorded take."""
    from sync.session_reader import SessionReader

    jpegs: list[bytes] = []
    depths: list[np.ndarray] = []
    audio: list[np.ndarray] = []
    with SessionReader(path) as r:
        cal = r.info.calibration
        for rec in r.messages():
            m = rec.message
            if isinstance(m, VideoFrame) and len(jpegs) < 60 and m.jpeg is not None:
                jpegs.append(m.jpeg)
            elif isinstance(m, DepthFrame) and len(depths) < 30:
                depths.append(np.array(m.depth_mm))
            elif isinstance(m, AudioBlock) and len(audio) < 500:
                audio.append(np.array(m.samples))
            if len(jpegs) >= 60 and len(depths) >= 30 and len(audio) >= 500:
                break
    if not jpegs or not depths or not audio or cal is None:
        raise SystemExit(f"{path} lacks RGB JPEGs, depth, audio or calibration to loop")
    return jpegs, depths, np.concatenate(audio), cal


# -- the bench-only device pair ------------------------------------------------------------------


class _Paced(OpenCloseContext):
    def __init__(self, t0_ns: int, seed: int) -> None:
        self.t0_ns = t0_ns
        self.rng = np.random.default_rng(seed)

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    @staticmethod
    def wait_until(t_ns: int, timeout_s: float) -> int:
        wait = t_ns - time.monotonic_ns()
        if wait > timeout_s * NS_PER_S:
            time.sleep(timeout_s)
            raise DeviceTimeout("loop device: nothing due", hint="read again")
        if wait > 0:
            time.sleep(wait / NS_PER_S)
        return max(t_ns, time.monotonic_ns())


class LoopCamera(_Paced):
    """Loops the clip's JPEGs (60 fps) and depth frames (30 fps) in real time."""

    def __init__(self, clip: tuple[list[bytes], list[np.ndarray], Any], t0_ns: int) -> None:
        super().__init__(t0_ns, seed=11)
        self.jpegs, self.depths, self.cal = clip
        h, w = cv2.imdecode(np.frombuffer(self.jpegs[0], np.uint8), cv2.IMREAD_COLOR).shape[:2]
        self.w, self.h = w, h
        self.period_ns = NS_PER_S / 60
        self.k = 0
        self.pending: list[tuple[int, int, int]] = []

    @property
    def mode(self) -> CameraMode:
        d = self.depths[0]
        return CameraMode(self.w, self.h, 60.0, d.shape[1], d.shape[0], 30.0)

    @property
    def calibration(self) -> CameraCalibration:
        cal: CameraCalibration = self.cal
        return cal

    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo(backend="bench-loop", name="looped clip camera", serial="loop-cam")

    def read(self, timeout_s: float) -> CameraMessage:
        if not self.pending:
            k = self.k
            self.k += 1
            t = self.t0_ns + round(k * self.period_ns)
            arrival = t + 8_000_000 + int(self.rng.exponential(1_000_000))
            self.pending.append((arrival, 0, k))
            if k % 2 == 0:
                self.pending.append((arrival + 4_000_000, 1, k))
        arrival, kind, k = self.pending[0]
        arrival = self.wait_until(arrival, timeout_s)
        self.pending.pop(0)
        t = self.t0_ns + round(k * self.period_ns)
        dev = 1234 * NS_PER_S + round((t - self.t0_ns) * (1 + 40e-6))
        host = t + int(self.rng.normal(0, 500_000))
        if kind == 0:
            stamp = Stamp(dev, k, "loop:camera", arrival, host)
            return VideoFrame(stamp, self.w, self.h, jpeg=self.jpegs[k % len(self.jpegs)])
        stamp = Stamp(dev, k // 2, "loop:camera", arrival, host)
        return DepthFrame(stamp, self.depths[(k // 2) % len(self.depths)])


class LoopMicrophone(_Paced):
    """Loops the clip's audio at 16 kHz in 10 ms blocks on a -25 ppm sample clock."""

    def __init__(self, audio: np.ndarray, t0_ns: int) -> None:
        super().__init__(t0_ns + 3_100_000, seed=12)
        self.audio = audio
        self.rate_true_hz = 16_000 * (1 - 25e-6)
        self.b = 0

    @property
    def mode(self) -> AudioMode:
        return AudioMode(16_000, 160)

    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo(backend="bench-loop", name="looped clip microphone", serial="loop-mic")

    @property
    def overflows(self) -> int:
        return 0

    def read(self, timeout_s: float) -> AudioBlock:
        first = self.b * 160
        t_first = self.t0_ns + round(first * NS_PER_S / self.rate_true_hz)
        t_last = self.t0_ns + round((first + 159) * NS_PER_S / self.rate_true_hz)
        arrival = self.wait_until(t_last + 10_000_000, timeout_s)
        idx = np.arange(first, first + 160) % len(self.audio)
        stamp = Stamp(
            77 * NS_PER_S + (t_first - self.t0_ns),
            self.b,
            "loop:mic",
            arrival,
            t_first + int(self.rng.normal(0, 1_000_000)),
        )
        self.b += 1
        return AudioBlock(stamp, self.audio[idx], 16_000, first)


# -- measuring -----------------------------------------------------------------------------------


def thread_cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) of each live Python thread, by name, from /proc."""
    out: dict[str, float] = {}
    for t in threading.enumerate():
        tid = t.native_id
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[t.name] = (int(fields[11]) + int(fields[12])) / CLK_TCK
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=600.0, help="length of the take")
    ap.add_argument("--clip", type=Path, default=None, help="loop this take instead of the sim")
    ap.add_argument(
        "--out", type=Path, default=None, help="where the take goes (default: a tmp dir)"
    )
    ap.add_argument("--cache", type=Path, default=None, help="sim speech cache")
    ap.add_argument("--keep", action="store_true", help="keep the take")
    args = ap.parse_args()

    t = time.monotonic()
    jpegs, depths, audio, cal = (
        clip_from_take(args.clip) if args.clip else clip_from_sim(args.cache)
    )
    print(
        f"clip: {len(jpegs)} JPEGs {np.mean([len(j) for j in jpegs]) / 1e3:.0f} kB each, "
        f"{len(depths)} depth {depths[0].shape[1]}x{depths[0].shape[0]}, "
        f"{len(audio) / 16_000:.1f} s audio (prepared in {time.monotonic() - t:.1f} s)"
    )
    tmp = tempfile.TemporaryDirectory(prefix="avrig-bench-record-")
    out = args.out or Path(tmp.name)
    t0 = time.monotonic_ns() + 300_000_000
    cam = LoopCamera((jpegs, depths, cal), t0)
    mic = LoopMicrophone(audio, t0)
    cfg = RecordConfig(
        out_dir=out,
        subject="bench",
        take=f"rt{int(time.time())}",
        seconds=args.seconds,
        backend="bench-loop",
        status_interval_s=1.0,
    )
    samples: list[tuple[float, dict[str, float], float, float]] = []
    rec = Recorder(cam, mic, cfg)

    def on_status(st: RecordStatus) -> None:
        sink = rec.sink
        samples.append(
            (time.monotonic(), thread_cpu_s(), 0.0 if sink is None else sink.sink_cpu_s,
             time.process_time())
        )  # fmt: skip
        if int(st.elapsed_s) % 30 == 0:
            print(st.line(), flush=True)

    rec.status = on_status
    wall0 = time.monotonic()
    result = rec.run()
    wall = time.monotonic() - wall0
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(f"\nstopped: {result.stopped}  error: {result.error}  take {result.duration_s:.1f} s "
          f"in {wall:.1f} s wall; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")  # fmt: skip
    total_drop = 0
    for name, c in result.counts.items():
        dropped = sum(c.get("dropped", {}).values())
        total_drop += dropped
        print(f"  {name:<6} received {c['received']:>7}  written {c['written']:>7}  dropped "
              f"{dropped} {c.get('dropped') or ''}  seq gaps {c.get('seq_gaps', 0)}")  # fmt: skip
    (ta, cpu_a, sink_a, proc_a), (tb, cpu_b, sink_b, proc_b) = samples[1], samples[-1]
    span = tb - ta

    def share(names: list[str]) -> float:
        return sum(cpu_b.get(n, 0.0) - cpu_a.get(n, 0.0) for n in names) / span

    pump = share(["avrig-pump"])
    sink = (sink_b - sink_a) / span
    writer_thread = share([n for n in cpu_b if n.startswith("SessionWriter")])
    devices = share(["avrig-camera", "avrig-microphone"])
    size = result.path.stat().st_size
    payload = sum(len(j) for j in jpegs) / len(jpegs) * 60 + depths[0].nbytes * 30 + 32_000
    print(f"CPU share of one core over {span:.0f} s (threads sampled from /proc):")
    print(f"  synchroniser (pump minus writer calls) {100 * (pump - sink):6.2f} %")
    print(f"  writer (calls on the pump + its thread) {100 * (sink + writer_thread):6.2f} %"
          f"  (calls {100 * sink:.2f} %, thread {100 * writer_thread:.2f} %)")  # fmt: skip
    print(f"  loop devices' reader threads          {100 * devices:6.2f} %")
    print(f"  whole process                          {100 * (proc_b - proc_a) / span:6.2f} %"
          f"  (max RSS {ru.ru_maxrss / 1024:.0f} MiB)")  # fmt: skip
    print(f"writer: input {payload / 1e6:.1f} MB/s, file {size / result.duration_s / 1e6:.2f} MB/s "
          f"({size / 2**20:.0f} MiB for {result.duration_s:.0f} s)")  # fmt: skip
    print(f"drops: {total_drop}")
    if not args.keep and args.out is None:
        tmp.cleanup()
    elif args.keep or args.out:
        print(f"take: {result.path}")


if __name__ == "__main__":
    main()
