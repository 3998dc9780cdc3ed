"""`avrig live` through a camera reset and a microphone unplug (issue #17), on the simulator
in real time: the run goes on without a restart, the outputs degrade to the modality that is
left (audio only while the camera is away, video only while the microphone is), the preview's
health table and the status line say what happened, and both recover."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.sim

SIM_TOML = """pacing = "realtime"
duration_s = 7.0
[camera]
width = 320
height = 200
reset_at_s = 2.0
reset_outage_s = 1.0
[mic]
unplug_at_s = 4.5
unplug_s = 0.8
"""


class Preview:
    def __init__(self) -> None:
        self.stats: list[dict[str, Any]] = []
        self.no_image = 0

    def publish(self, live_frame, bgr=None, audio_level_db=None, stats=None) -> None:  # type: ignore[no-untyped-def]
        self.stats.append(dict(stats or {}))
        self.no_image += bgr is None


def test_live_goes_on_through_a_camera_reset_and_a_mic_unplug(model: Path, tmp_path: Path) -> None:
    from avrig.pipelines import open_backend
    from inference.live import LiveConfig, run_live

    conf = tmp_path / "sim.toml"
    conf.write_text(SIM_TOML)
    backend = open_backend("sim", conf, seconds=7.0)
    backend.world.prepare()
    world = backend.world
    cfg = LiveConfig(model_path=model, read_timeout_s=backend.read_timeout_s)
    frames: list[Any] = []
    lines: list[str] = []
    preview = Preview()
    stats = run_live(cfg, backend.camera, backend.microphone, preview=preview,
                     on_frame=frames.append, status=lines.append)  # fmt: skip
    events = {str(e["kind"]): e for e in world.truth()["events"]}
    reset, unplug = events["camera reset"], events["mic unplugged"]
    # while the camera was away: outputs from the audio alone (no image), at about its rate
    away = [
        f for f in frames if reset["t_from_true_ns"] + 1e8 < f.t_host_ns < reset["t_to_true_ns"]
    ]
    assert len(away) > 0.5 * 60 * 0.9 and all(not f.video_ok and f.audio_ok for f in away)
    assert preview.no_image == len(away) or preview.no_image >= len(away)
    # while the microphone was away: video only; both back afterwards
    deaf = [
        f for f in frames if unplug["t_from_true_ns"] + 3e8 < f.t_host_ns < unplug["t_to_true_ns"]
    ]
    assert deaf and sum(not f.audio_ok for f in deaf) > 0.8 * len(deaf)
    after = [f for f in frames if f.t_host_ns > unplug["t_to_true_ns"] + 1e9]
    assert after and sum(f.audio_ok for f in after) > 0.8 * len(after)
    assert sum(f.video_ok for f in after) > 0.8 * len(after)
    between = [
        f for f in frames if reset["t_to_true_ns"] + 1e9 < f.t_host_ns < unplug["t_from_true_ns"]
    ]
    assert between and sum(f.video_ok for f in between) > 0.8 * len(between)
    # the operator was told, on the preview and the status line
    devices = {s.get("devices", "") for s in preview.stats}
    assert any("camera (RGB + depth) back" in d and "device reset" in d for d in devices)
    assert any("microphone (audio) back" in d and "unplugged" in d for d in devices)
    assert any("| camera (RGB + depth)" in x for x in lines)
    assert stats.n_outputs + preview.stats[-1]["audio_only_frames"] == len(frames)
