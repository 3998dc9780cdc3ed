"""The no-special-hardware inputs on a file the project makes itself: a sim take exported as
an MP4 with its sound. `avrig animate` finds the face and hears the sound in it, and the
live path fed by the webcam backend reading that file (a webcam stand-in) drives the preview
page, which headless Chromium sees change."""

from __future__ import annotations

import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.sim
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
SIM_TOML = """pacing = "virtual"
duration_s = 3.0
seed = 5
[camera]
width = 320
height = 200
rgb_fps = 30.0
depth_fps = 15.0
"""


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from avrig.cli import main

    d = tmp_path_factory.mktemp("webcam_sim")
    (d / "sim.toml").write_text(SIM_TOML)
    assert main(["record", "--backend", "sim", "--sim-config", str(d / "sim.toml"), "--cache",
                 str(d / "cache"), "--subject", "s", "--take", "t", "--seconds", "3",
                 "--out", str(d)]) == 0  # fmt: skip
    mp4 = d / "t.mp4"
    assert main(["export", str(d / "s" / "t.mcap"), "--mp4", str(mp4)]) == 0
    return mp4


def test_animate_finds_the_face_and_hears_the_sound_of_an_exported_take(
    exported: Path, model: Path
) -> None:
    from inference.media import AnimateConfig, animate

    frames: list = []

    class Keep:
        def send(self, f: object) -> None:
            frames.append(f)

    r = animate(AnimateConfig(exported, model), [Keep()])
    assert r.info.kind == "video" and r.n_frames == len(frames) >= 85
    assert r.n_video_missing <= 0.1 * r.n_frames, "the sim's face is tracked"
    assert r.n_audio_missing <= 0.1 * r.n_frames, "and its sound is under each frame"
    assert sum(f.modalities == "both" for f in frames) >= 0.8 * r.n_frames
    assert r.cpu_s > 0 and r.media_s == pytest.approx(3.0, abs=0.1)


def dump_dom(url: str, tmp: Path) -> str:
    assert CHROMIUM is not None
    args = [
        CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
        "--no-first-run", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", f"--user-data-dir={tmp}", "--virtual-time-budget=2000", "--dump-dom", url,
    ]  # fmt: skip
    return subprocess.run(args, capture_output=True, text=True, timeout=90, check=True).stdout


@pytest.mark.skipif(CHROMIUM is None, reason="needs a headless Chromium (Debian's chromium)")
def test_live_from_a_webcam_stand_in_drives_the_preview(
    exported: Path, model: Path, tmp_path: Path
) -> None:
    from avrig.commands.live import preview_mesh
    from capture.webcam import WebcamCamera, WebcamConfig
    from inference.live import LiveConfig, run_live
    from inference.preview import PreviewServer

    shapes: dict[int, np.ndarray] = {}
    stats: list = []
    stop = threading.Event()
    camera = WebcamCamera(WebcamConfig(source=str(exported), loop=True))
    cfg = LiveConfig(model_path=model, read_timeout_s=5.0)
    with PreviewServer(port=0, mesh=preview_mesh()) as srv:
        th = threading.Thread(
            target=lambda: stats.append(
                run_live(cfg, camera, None, preview=srv, stop=stop,
                         on_frame=lambda f: shapes.__setitem__(f.seq, f.blendshapes.copy()))
            )
        )  # fmt: skip
        th.start()
        try:
            deadline = time.monotonic() + 60
            while len(shapes) < 10 and time.monotonic() < deadline and th.is_alive():
                time.sleep(0.1)
            doms = []
            for i in range(2):
                doms.append(dump_dom(srv.url + "?burst=4", tmp_path / f"profile{i}"))
                time.sleep(1.0)
        finally:
            stop.set()
            th.join(60)
    assert stats, "the live run ended cleanly"
    s = stats[0]
    assert s.n_outputs > 10 and s.n_outputs + sum(s.shed.values()) == s.n_bundles
    from fitting.arkit import BLENDSHAPE_NAMES

    seen = []
    for dom in doms:
        seq = int(re.search(r'id="seq">(\d+)<', dom).group(1))
        bars = np.array([
            float(re.search(rf'id="bs-{n}"[^>]*data-value="([^"]+)"', dom).group(1))
            for n in BLENDSHAPE_NAMES
        ])  # fmt: skip
        np.testing.assert_allclose(bars, shapes[seq], atol=1e-3, err_msg="that frame's bars")
        assert re.search(r'id="modalities">video<', dom), "a webcam without a mic: video only"
        seen.append((seq, bars))
    assert seen[1][0] > seen[0][0], "a later snapshot shows a later frame"
    # an untrained network moves little with the picture: the page's 4 decimals still differ
    assert np.abs(seen[1][1] - seen[0][1]).max() > 0, "and the values moved with it"
