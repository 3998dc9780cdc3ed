"""Sync accuracy across a device outage (issue #17): the 60 s sim take of
``tests/sim/test_reconnect_sim.py`` (camera reset at 20 s for 1.5 s, microphone unplugged at
40 s for 1 s; +-300 ppm, 1 ms jitter, 1 % losses), recorded through the router and the
session writer, read back, and each message's host time compared with the truth, p50 / p99
in ms per stream and side of its break:

* ``consumers``: the times the labeller, the dataset build and the MP4 export use:
  ``SessionReader.take_frames`` for RGB and depth (each frame through its segment's final
  model), ``SessionReader.take_audio`` for audio (every microphone session on one sample
  timeline and one model, as the dataset's windows and the A/V check read it);
* ``segment``: audio through its own session's model (the export's audio);
* ``online``: the MCAP log time the recorder wrote (the online fit, warming up in a new
  session's first seconds).

A row ``rgb->audio`` is where each RGB frame lands on the audio timeline (the dataset's window
placement: ``audio_sample_index(take_audio.model, frame time)``) against the truth of its
exposure, in ms; the side is the camera session's.

    PYTHONPATH=$PWD python bench/bench_reconnect.py [--seed 11]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from sim.devices import RenderedFrame, SimWorld
from sync.clock import audio_sample_index, segment_at
from sync.recorder import RecordConfig, Recorder
from sync.session_reader import SessionReader
from tests.sim.test_reconnect_sim import CFG


def _record(seed: int, tmp: str) -> tuple[dict[str, Any], dict[str, Any]]:
    cfg = dataclasses.replace(CFG, seed=seed)
    world = SimWorld(cfg, cache_dir=Path(tempfile.gettempdir()) / "avrig-bench-speech")
    world._frame_maker = object()  # type: ignore[assignment]  # images are not needed
    still = RenderedFrame(b"\xff\xd8\xff\xd9", np.full((120, 160), 900, np.uint16))
    world.camera._render = lambda k: still  # type: ignore[method-assign]
    rc = RecordConfig(Path(tmp), "S01", "t1", backend="sim", virtual_time=True)
    result = Recorder(world.camera, world.microphone, rc).run()
    with SessionReader(result.path) as r:
        got = {
            "info": r.info,
            "frames": {s: r.take_frames(s) for s in ("rgb", "depth")},
            "audio": r.take_audio(),
            "blocks": [(rec.t_host_ns, rec.message) for rec in r.messages(["/audio"])],
        }
    return got, world.truth()


def _true_time_of_sample(got: dict[str, Any], truth: dict[str, Any], s: float) -> float | None:
    """When the take's audio sample ``s`` (fractional, on ``take_audio``'s timeline) was
    really digitised; None where the timeline has a hole."""
    offsets = got["audio"].offsets
    n = truth["audio_session_blocks"] * int(truth["audio_block_frames"])
    rate = float(truth["audio_rate_true_hz"])
    for k, off in enumerate(offsets):
        if off <= s < off + n[k]:
            return float(truth["audio_session_t0_true_ns"][k]) + (s - off) * 1e9 / rate
    return None


def _errors(got: dict[str, Any], truth: dict[str, Any]) -> dict[tuple[str, int], dict[str, Any]]:
    """|error| in ms per (stream, side) and per time source."""
    out: dict[tuple[str, int], dict[str, list[float]]] = {}

    def add(stream: str, side: int, **errs: float) -> None:
        row = out.setdefault((stream, side), {})
        for k, v in errs.items():
            row.setdefault(k, []).append(v)

    for stream in ("rgb", "depth"):
        f = got["frames"][stream]
        key = {(int(s), int(q)): i for i, (s, q) in enumerate(
            zip(truth[f"{stream}_session"], truth[f"{stream}_device_seq"], strict=True))}  # fmt: skip
        true = truth[f"{stream}_t_true_ns"][
            [key[(int(s), int(q))] for s, q in zip(f.segment, f.seq, strict=True)]
        ]
        for side, t_c, t_o, t in zip(f.segment, f.t_host_ns, f.log_ns, true, strict=True):
            add(stream, int(side), consumers=abs(t_c - t) / 1e6, online=abs(t_o - t) / 1e6)
        if stream == "rgb":
            for side, t_c, t in zip(f.segment, f.t_host_ns, true, strict=True):
                t_heard = _true_time_of_sample(
                    got, truth, audio_sample_index(got["audio"].model, int(t_c))
                )
                if t_heard is not None:  # (a frame during the unplug has no sound)
                    add("rgb->audio", int(side), consumers=abs(t_heard - t) / 1e6)
    segs = got["info"].clock_segments("audio")
    t0s, rate = truth["audio_session_t0_true_ns"], float(truth["audio_rate_true_hz"])
    for (t_log, m), (_, moved) in zip(got["blocks"], got["audio"].blocks, strict=True):
        seg = segment_at(segs, t_log)
        t = t0s[seg.index] + m.first_sample * 1e9 / rate
        add("audio", seg.index,
            consumers=abs(got["audio"].model.to_host(moved.first_sample) - t) / 1e6,
            segment=abs(seg.model.to_host(m.first_sample) - t) / 1e6,
            online=abs(t_log - t) / 1e6)  # fmt: skip
    return {k: {s: np.percentile(v, [50, 99]) for s, v in row.items()} for k, row in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=CFG.seed)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        got, truth = _record(args.seed, tmp)
    print(f"seed {args.seed}; gaps:")
    for g in got["info"].gaps:
        print(f"  {g['stream']:<6}{g['reason']:<14}{g['duration_ns'] / 1e9:.3f} s")
    cols = ("consumers", "segment", "online")
    print(f"{'stream':<12}{'side':<6}" + "".join(f"{c + ' p50':>15}{'p99':>7}" for c in cols)
          + "  ms")  # fmt: skip
    for (stream, side), row in sorted(_errors(got, truth).items()):
        cells = "".join(
            f"{row[c][0]:>15.3f}{row[c][1]:>7.3f}" if c in row else f"{'-':>15}{'-':>7}"
            for c in cols
        )
        print(f"{stream:<12}{side:<6}{cells}")


if __name__ == "__main__":
    main()
