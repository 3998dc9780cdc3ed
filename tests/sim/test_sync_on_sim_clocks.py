"""The synchroniser against the simulator's own device clocks over a 10-minute take.

The stamps are the ones ``SimCamera`` and ``SimMicrophone`` hand over (``sim.clocks``: the
camera's exact device stamps, the SDK's jittery host stamps, arrivals late by a transport
latency; the microphone's sample count and jittery ADC stamps), without rendering the
images, so ten minutes run in seconds. The truth is the simulator's."""

from __future__ import annotations

import heapq

import numpy as np
import pytest

from capture.messages import AudioBlock, DepthFrame, Stamp, VideoFrame
from sim.clocks import CameraClock, MicClock
from sim.config import CameraSection, MicSection
from sync.synchroniser import Synchroniser

pytestmark = pytest.mark.sim

T0 = 3_000_000_000_000
MINUTES = 10
_JPEG = b"\xff\xd8\xff\xd9"
_DEPTH = np.zeros((1, 1), np.uint16)
_AUDIO = np.zeros(160, np.int16)


def _messages(cam: CameraClock, mic: MicClock, seconds: float):
    """All delivered messages of a take, in arrival order."""
    n_rgb = int(seconds * cam.cfg.rgb_fps)
    k = np.arange(n_rgb)
    j = np.arange(0, n_rgb, 2) // 2
    b = np.arange(int(seconds * mic.cfg.rate_hz) // mic.cfg.block_frames)
    streams = []
    for name, idx, ks, stream in (("rgb", k, k, 0), ("depth", j, j * 2, 1)):
        keep = ~cam.dropped(idx, stream)
        streams.append((name, idx[keep], cam.device_time(ks[keep]), cam.host_stamp(ks[keep], stream),
                        cam.arrival(ks[keep], stream)))  # fmt: skip
    keep = ~mic.overflowed(b)
    first = b[keep] * mic.cfg.block_frames
    streams.append(
        ("audio", b[keep], mic.device_time(first), mic.adc_stamp(b[keep]), mic.arrival(b[keep]))
    )

    def rows(name, seq, dev, host, arr):
        return zip(
            arr.tolist(), [name] * len(seq), seq.tolist(), dev.tolist(), host.tolist(), strict=True
        )

    for arr, name, seq, dev, host in heapq.merge(*(rows(*st) for st in streams)):
        st = Stamp(
            t_device_ns=dev, seq=seq, clock_id=f"sim:{name}", t_arrival_ns=arr, t_host_ns=host
        )
        if name == "rgb":
            yield VideoFrame(st, 640, 400, jpeg=_JPEG)
        elif name == "depth":
            yield DepthFrame(st, _DEPTH)
        else:
            yield AudioBlock(st, _AUDIO, 16_000, first_sample=seq * mic.cfg.block_frames)


@pytest.mark.parametrize("latency_ms", [5.0, 30.0])
def test_ten_minutes_of_sim_stamps_map_within_half_a_millisecond(latency_ms: float) -> None:
    cam = CameraClock(
        CameraSection(drift_ppm=300.0, jitter_ms=2.0, latency_ms=latency_ms, drop_rate=0.005),
        T0,
        seed=1,
    )
    mic = MicClock(
        MicSection(drift_ppm=-300.0, jitter_ms=2.0, transport_ms=latency_ms), T0 + 3_100_000, seed=2
    )
    sync = Synchroniser()
    received = {"rgb": 0, "depth": 0, "audio": 0}
    errors = {"rgb": [], "depth": [], "audio": []}

    def drain() -> None:
        for f in sync.pop_forwarded():
            seq = f.msg.stamp.seq
            if f.stream == "rgb":
                truth = cam.true_time(seq)
            elif f.stream == "depth":
                truth = cam.true_time(seq * 2)
            else:
                truth = mic.true_time(f.msg.first_sample)
            errors[f.stream].append(abs(int(f.t_host_ns) - int(truth)))

    n = 0
    for msg in _messages(cam, mic, MINUTES * 60):
        name = (
            "rgb"
            if isinstance(msg, VideoFrame)
            else "depth"
            if isinstance(msg, DepthFrame)
            else "audio"
        )
        received[name] += 1
        sync.push(msg)
        n += 1
        if n % 64 == 0:
            sync.pop_ready(msg.stamp.t_arrival_ns)
            drain()
    sync.flush()
    drain()
    for name in ("rgb", "depth", "audio"):
        err_ms = np.array(errors[name]) / 1e6
        # the first seconds are the fit's warm-up; the bound holds over the whole take
        p99 = float(np.percentile(err_ms, 99))
        print(
            f"{name}: p50 {np.median(err_ms):.3f} ms, p99 {p99:.3f} ms over {len(err_ms)} messages"
        )
        assert p99 < 0.5, name
    models = sync.models()
    cam_drift_true = (1 / (1 + 300e-6) - 1) * 1e6
    mic_drift_true = (1 / (1 - 300e-6) - 1) * 1e6
    assert abs(models["rgb"].drift_ppm - cam_drift_true) < 5
    assert abs(models["audio"].drift_ppm - mic_drift_true) < 5
    loss = sync.accounting()
    for name in ("rgb", "depth", "audio"):
        entry = loss.as_dict()[name]
        assert (
            entry["received"]
            == received[name]
            == len(errors[name]) + sum(entry["dropped"].values())
        )
