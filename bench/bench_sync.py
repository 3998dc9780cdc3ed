"""Synchroniser throughput and CPU share at real-time rates; prints figures, asserts nothing.

A synthetic take (stamps only, tiny payloads; the timing model of tests/unit/
test_synchroniser.py: drifts of +280/-300 ppm, 2 ms jitter, 5-30 ms latency, 0.5 % loss) of
60 fps RGB + 30 fps depth + 16 kHz audio is pushed through the Synchroniser as fast as it
goes, "now" being the latest arrival stamp, with pop_ready after every message (the router's
worst case). Figures:

* messages/s and the real-time factor (take seconds per CPU second);
* CPU share at real-time rates: CPU seconds spent per second of take, in percent of one core;
* the same through the Router's threads (virtual time, back-pressure, a null sink);
* the mapping error against the truth (p50/p99) and the drift error, as a sanity check.

Usage: python bench/bench_sync.py [--duration-s 120] [--block 160]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from capture.messages import AudioBlock, DepthFrame, VideoFrame
from sync.router import Router, RouterConfig
from sync.synchroniser import Synchroniser
from tests.unit.test_router import ListCamera, ListMicrophone
from tests.unit.test_synchroniser import make_take


class NullSink:
    def __init__(self) -> None:
        self.n = 0

    def write_rgb(self, frame: VideoFrame, t_host_ns: int) -> None:
        self.n += 1

    def write_depth(self, frame: DepthFrame, t_host_ns: int) -> None:
        self.n += 1

    def write_audio(self, block: AudioBlock, t_host_ns: int) -> None:
        self.n += 1

    def set_clocks(self, clocks: Any) -> None: ...

    def set_loss(self, loss: Any) -> None: ...


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=120.0)
    ap.add_argument("--block", type=int, default=160, help="audio samples per block")
    args = ap.parse_args()

    t = time.perf_counter()
    take = make_take(args.duration_s, seed=1, block=args.block)
    n = len(take.messages)
    print(
        f"take: {args.duration_s:.0f} s, {n} messages "
        f"({n / args.duration_s:.0f}/s real time; built in {time.perf_counter() - t:.1f} s)"
    )

    sync = Synchroniser()
    bundles = []
    fwd = []
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for m in take.messages:
        sync.push(m)
        bundles += sync.pop_ready(sync.latest_arrival_ns)
        fwd += sync.pop_forwarded()
    bundles += sync.flush()
    fwd += sync.pop_forwarded()
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    print(
        f"synchroniser: {n / wall:,.0f} messages/s, {args.duration_s / wall:.0f}x real time; "
        f"CPU share at real-time rates {100 * cpu / args.duration_s:.2f} % of one core "
        f"({1e6 * cpu / n:.1f} us CPU per message)"
    )

    rgb_err = np.array([b.t_host_ns - take.rgb_true[b.rgb.stamp.seq] for b in bundles]) / 1e3
    dep_err = (
        np.array(
            [f.t_host_ns - take.depth_true[f.msg.stamp.seq] for f in fwd if f.stream == "depth"]
        )
        / 1e3
    )
    aud = [f for f in fwd if f.stream == "audio"]
    aud_err = (
        np.array([f.t_host_ns for f in aud])
        - take.audio_true(np.array([f.msg.first_sample for f in aud]))
    ) / 1e3
    for name, e in (("rgb", rgb_err), ("depth", dep_err), ("audio", aud_err)):
        p50, p99 = np.percentile(np.abs(e), [50, 99])
        print(f"  {name:5s} mapping error |t - truth|: p50 {p50:6.1f} us, p99 {p99:6.1f} us")
    models = sync.models()
    print(
        f"  drift error: camera {models['rgb'].drift_ppm - take.cam_drift_ppm:+.2f} ppm, "
        f"microphone {models['audio'].drift_ppm - take.mic_drift_ppm:+.2f} ppm"
    )
    n_complete = sum(b.complete for b in bundles)
    print(f"  bundles: {len(bundles)}, complete {100 * n_complete / len(bundles):.1f} %")

    cam = [m for m in take.messages if isinstance(m, VideoFrame | DepthFrame)]
    mic = [m for m in take.messages if isinstance(m, AudioBlock)]
    sink = NullSink()
    got: list[object] = []
    router = Router(
        RouterConfig(metadata_interval_ns=0),
        camera=ListCamera(cam),
        microphone=ListMicrophone(mic),
        sink=sink,
        on_bundle=got.append,
    )
    cpu0, wall0 = time.process_time(), time.perf_counter()
    router.start()
    result = router.wait()
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    print(
        f"router (3 threads, virtual time): {n / wall:,.0f} messages/s, "
        f"{args.duration_s / wall:.0f}x real time; CPU share {100 * cpu / args.duration_s:.2f} % "
        f"of one core; {sink.n} written, {len(got)} bundles, balanced={result.loss.balanced}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
