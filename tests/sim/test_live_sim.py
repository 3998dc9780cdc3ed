"""The live path on the simulator, real-time pacing: every frame gets an output, the latency
fields are there and sane, VMC reaches a python-osc server with all 52 names and an Apply per
frame, the CSV gets a row per frame, and a run without a microphone is video only."""

from __future__ import annotations

import csv
import threading
from pathlib import Path

import numpy as np
import pytest

from fitting.arkit import BLENDSHAPE_NAMES

pytestmark = pytest.mark.sim

SIM_TOML = """pacing = "realtime"
duration_s = {seconds}
[camera]
width = 320
height = 200
"""


def _world(tmp_path: Path, seconds: float):
    from avrig.pipelines import open_backend

    conf = tmp_path / "sim.toml"
    conf.write_text(SIM_TOML.format(seconds=seconds))
    backend = open_backend("sim", conf, seconds=seconds)
    backend.world.prepare()
    return backend


class OscReceiver:
    """A python-osc UDP server on loopback counting blendshape names and Applies."""

    def __init__(self) -> None:
        from pythonosc.dispatcher import Dispatcher
        from pythonosc.osc_server import ThreadingOSCUDPServer

        self.frames: list[set[str]] = []
        self.current: set[str] = set()
        self.applies = 0
        self.lock = threading.Lock()
        d = Dispatcher()
        d.map("/VMC/Ext/Blend/Val", self._val)
        d.map("/VMC/Ext/Blend/Apply", self._apply)
        self.server = ThreadingOSCUDPServer(("127.0.0.1", 0), d)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def _val(self, _addr: str, name: str, value: float) -> None:
        with self.lock:
            assert 0.0 <= value <= 1.0
            self.current.add(name)

    def _apply(self, _addr: str, *args: object) -> None:
        with self.lock:
            self.frames.append(self.current)
            self.current = set()
            self.applies += 1

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def test_every_frame_goes_out_with_latencies_vmc_and_csv(model: Path, tmp_path: Path) -> None:
    from inference.live import LiveConfig, run_live
    from inference.outputs import CsvConfig, CsvWriter, VmcConfig, VmcSender

    backend = _world(tmp_path, 2.0)
    rx = OscReceiver()
    try:
        # every frame, so the per-frame figures below hold on a busy machine too (shedding,
        # the default, is tested by the video-only run below and in tests/unit/test_live.py)
        cfg = LiveConfig(
            model_path=model, read_timeout_s=backend.read_timeout_s, shed_stale_frames=False
        )
        csv_path = tmp_path / "live.csv"
        with VmcSender(VmcConfig(port=rx.port)) as vmc, CsvWriter(CsvConfig(csv_path)) as w:
            stats = run_live(cfg, backend.camera, backend.microphone, [vmc, w])
        # UDP on loopback: give the server a moment for the last datagrams.
        for _ in range(100):
            if rx.applies >= stats.n_outputs:
                break
            threading.Event().wait(0.02)
    finally:
        rx.close()
    delivered = backend.counts()["rgb"].delivered
    assert stats.n_bundles == delivered > 80  # 2 s at 60 fps, minus the start
    assert stats.n_outputs == stats.n_bundles and stats.dropped_frames == 0
    assert stats.shed == {"stale": 0, "late": 0, "overtaken": 0}
    assert np.all(np.diff(stats.seq) > 0)
    # Latency fields: one per frame, positive, ordered as their definitions say.
    for arr in (stats.added_ns, stats.end_to_end_ns, stats.camera_ns):
        assert arr.shape == (stats.n_outputs,)
    assert np.all(stats.added_ns > 0) and np.all(stats.camera_ns > 0)
    # end to end = camera + (audio after the frame, if later) + avrig's share
    audio_after = stats.end_to_end_ns - stats.camera_ns - stats.added_ns
    assert np.all(audio_after >= -1) and np.all(audio_after < 500_000_000)
    # The sim's camera latency is 8 ms + half the exposure + jitter (sim config defaults),
    # more when its renderer falls behind on a busy machine.
    assert np.median(stats.camera_ns) > 8e6
    assert len(stats.microphone_ns) > 0.8 * stats.n_outputs
    # The audio is there for nearly every frame (the first ~130 ms have no full window).
    assert stats.n_audio_missing < 0.15 * stats.n_outputs
    assert stats.n_video_missing < 0.1 * stats.n_outputs
    # VMC: all 52 names and an Apply for every frame.
    assert rx.applies == stats.n_outputs
    assert all(f == set(BLENDSHAPE_NAMES) for f in rx.frames)
    with csv_path.open() as f:
        rows = list(csv.reader(f))
    assert len(rows) == 1 + stats.n_outputs


def test_without_a_microphone_the_run_is_video_only(model: Path, tmp_path: Path) -> None:
    from inference.live import LiveConfig, run_live

    backend = _world(tmp_path, 1.0)
    cfg = LiveConfig(model_path=model, read_timeout_s=backend.read_timeout_s)
    frames = []
    stats = run_live(cfg, backend.camera, None, on_frame=frames.append)
    # Under a real clock a frame the worker had no time for is shed, never queued: every
    # bundle is sent or counted as shed (on a quiet machine none is).
    shed = sum(stats.shed.values())
    assert stats.n_outputs + shed == stats.n_bundles > 30 and stats.dropped_frames == shed
    assert stats.n_outputs > 0
    assert stats.n_audio_missing == stats.n_outputs
    assert all(not f.audio_ok for f in frames)
    assert sum(f.video_ok for f in frames) > 0.9 * len(frames)
    assert len(stats.microphone_ns) == 0 and len(stats.added_ns) == stats.n_outputs
