"""Sync accuracy across a device outage (issue #17): the 60 s sim take of
``tests/sim/test_reconnect_sim.py`` (camera reset at 20 s for 1.5 s, microphone unplugged at
40 s for 1 s; +-300 ppm, 1 ms jitter, 1 % losses), recorded through the router and the
session writer, read back, and each message's host time compared with the truth: through its
clock segment's final model and as logged online. Prints p50 / p99 (ms) per stream and side.

    PYTHONPATH=$PWD python bench/bench_reconnect.py [--seed 11]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from sim.devices import RenderedFrame, SimWorld
from sync.clock import segment_at
from sync.recorder import RecordConfig, Recorder
from sync.session_reader import SessionReader
from tests.sim.test_reconnect_sim import CFG


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=CFG.seed)
    args = ap.parse_args()
    cfg = dataclasses.replace(CFG, seed=args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        world = SimWorld(cfg, cache_dir=Path(tempfile.gettempdir()) / "avrig-bench-speech")
        world._frame_maker = object()  # type: ignore[assignment]  # images are not needed
        still = RenderedFrame(b"\xff\xd8\xff\xd9", np.full((120, 160), 900, np.uint16))
        world.camera._render = lambda k: still  # type: ignore[method-assign]
        rc = RecordConfig(Path(tmp), "S01", "t1", backend="sim", virtual_time=True)
        result = Recorder(world.camera, world.microphone, rc).run()
        with SessionReader(result.path) as r:
            info = r.info
            msgs = {
                s: [(rec.t_host_ns, rec.message) for rec in r.messages([f"/{s}"])]
                for s in ("rgb", "depth", "audio")
            }
    truth = world.truth()
    print(f"seed {args.seed}; gaps:")
    for g in info.gaps:
        print(f"  {g['stream']:<6}{g['reason']:<14}{g['duration_ns'] / 1e9:.3f} s")
    print(
        f"{'stream':<7}{'side':<6}{'n':>6}{'segment p50':>13}{'p99':>8}{'online p50':>12}{'p99':>8}  ms"
    )
    for stream in ("rgb", "depth", "audio"):
        segs = info.clock_segments(stream)
        seg_err: dict[int, list[float]] = {}
        log_err: dict[int, list[float]] = {}
        if stream == "audio":
            t0s, rate = truth["audio_session_t0_true_ns"], float(truth["audio_rate_true_hz"])
        else:
            key = {
                (int(s), int(q)): i
                for i, (s, q) in enumerate(
                    zip(truth[f"{stream}_session"], truth[f"{stream}_device_seq"], strict=True)
                )
            }
        for t_log, m in msgs[stream]:
            seg = segment_at(segs, t_log)
            if stream == "audio":
                tick, true = m.first_sample, t0s[seg.index] + m.first_sample * 1e9 / rate
            else:
                tick = m.stamp.t_device_ns
                true = truth[f"{stream}_t_true_ns"][key[(seg.index, m.stamp.seq)]]
            seg_err.setdefault(seg.index, []).append(abs(seg.model.to_host(tick) - true) / 1e6)
            log_err.setdefault(seg.index, []).append(abs(t_log - true) / 1e6)
        for side in sorted(seg_err):
            a, b = np.percentile(seg_err[side], [50, 99]), np.percentile(log_err[side], [50, 99])
            print(f"{stream:<7}{side:<6}{len(seg_err[side]):>6}{a[0]:>13.3f}{a[1]:>8.3f}"
                  f"{b[0]:>12.3f}{b[1]:>8.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
