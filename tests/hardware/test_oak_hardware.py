"""A real OAK-D for two seconds: rates, mid-exposure stamps, depth range, calibration.

Skipped unless an OAK (USB vendor 0x03e7) is on USB. The check uses libusb's device list
(pyusb), which sends nothing on the network; only when a device is there does the test let
depthai search for it. Point the camera at a person or a desk about 0.4-3 m away.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace

import numpy as np
import pytest

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

from capture.messages import DepthFrame, VideoFrame

pytestmark = pytest.mark.hardware

SECONDS = 2.0
NS = 1_000_000_000


def _oak_on_usb() -> str | None:
    """Why there is no OAK to test, or None when one is attached."""
    try:
        import usb.core
    except ImportError:
        return "pyusb is not installed"
    try:
        found = usb.core.find(idVendor=0x03E7)
    except usb.core.NoBackendError:
        return "libusb is not available (sudo apt-get install libusb-1.0-0)"
    return None if found is not None else "no OAK (USB vendor 03e7) on USB"


@pytest.fixture(scope="module")
def capture_2s():
    why = _oak_on_usb()
    if why:
        pytest.skip(why)
    pytest.importorskip("depthai")
    from capture.oak import OakCamera, OakConfig

    frames: list[VideoFrame | DepthFrame] = []
    last_image = None  # index of the one frame that keeps its BGR image (2.7 MB each)
    with OakCamera(OakConfig(live_frames=True)) as cam:
        t_end = time.monotonic() + SECONDS
        while time.monotonic() < t_end:
            m = cam.read(1.0)
            if isinstance(m, VideoFrame) and m.image is not None and m.jpeg is not None:
                if last_image is not None:
                    frames[last_image] = replace(frames[last_image], image=None)
                last_image = len(frames)
            frames.append(m)
        yield cam, frames, {k: v.missing for k, v in cam.counters.items()}


def _rate_hz(stamps: list) -> float:
    """Frames per second of host time, over sequence numbers (gaps do not lower it)."""
    first, last = stamps[0], stamps[-1]
    return (last.seq - first.seq) * NS / (last.t_host_ns - first.t_host_ns)


def test_granted_mode_is_the_asked_one(capture_2s) -> None:
    cam, _, _ = capture_2s
    m = cam.mode
    assert (m.rgb_width, m.rgb_height, m.rgb_fps) == (1280, 720, pytest.approx(60, rel=0.02))
    assert (m.depth_width, m.depth_height, m.depth_fps) == (640, 400, pytest.approx(30, rel=0.02))
    assert cam.info.details["usb_speed"] in ("SUPER", "SUPER_PLUS")


def test_frame_rates_in_host_time(capture_2s) -> None:
    _, frames, missing = capture_2s
    rgb = [f.stamp for f in frames if isinstance(f, VideoFrame)]
    depth = [f.stamp for f in frames if isinstance(f, DepthFrame)]
    assert _rate_hz(rgb) == pytest.approx(60.0, rel=0.02)
    assert _rate_hz(depth) == pytest.approx(30.0, rel=0.02)
    # Nearly all frames arrived (a dropped one shows as a sequence gap).
    assert len(rgb) >= 0.9 * 60 * SECONDS and len(depth) >= 0.9 * 30 * SECONDS
    assert sum(missing.values()) <= 0.05 * (len(rgb) + len(depth))


def test_stamps_are_mid_exposure_and_ordered(capture_2s) -> None:
    _, frames, _ = capture_2s
    for kind in (VideoFrame, DepthFrame):
        stream = [f for f in frames if isinstance(f, kind)]
        host = np.array([f.stamp.t_host_ns for f in stream])
        device = np.array([f.stamp.t_device_ns for f in stream])
        assert np.all(np.diff(host) > 0) and np.all(np.diff(device) > 0)
        for f in stream:
            assert f.stamp.clock_id.startswith("oak:") and f.stamp.clock_id.endswith(":device")
            assert 0 < f.exposure_us < 40_000
            # Mid-exposure is at least half an exposure before the frame can have left the
            # sensor, and the frame reached us within a few frame periods after that.
            latency_ns = f.stamp.t_arrival_ns - f.stamp.t_host_ns
            assert f.exposure_us * 500 <= latency_ns < 200_000_000
        # Host and device stamps advance together: within 0.1% over two seconds (real drift
        # is tens of ppm; the rest is depthai's host-sync jitter), so no unit or clock mix-up.
        rate = (host[-1] - host[0]) / (device[-1] - device[0])
        assert abs(rate - 1) < 1e-3


def test_depth_is_millimetres_in_range(capture_2s) -> None:
    _, frames, _ = capture_2s
    depth = [f for f in frames if isinstance(f, DepthFrame)]
    d = depth[-1].depth_mm
    valid = d[d > 0]
    assert d.shape == (400, 640) and depth[-1].registered
    assert valid.size > 0.2 * d.size, "less than 20% of the depth frame is measured"
    assert 200 < np.median(valid) < 10_000  # a scene at desk distance, in mm


def test_rgb_frames_carry_image_and_jpeg(capture_2s) -> None:
    cam, frames, _ = capture_2s
    rgb = [f for f in frames if isinstance(f, VideoFrame)]
    assert sum(f.jpeg is not None for f in rgb) >= 0.9 * len(rgb)
    (f,) = [f for f in rgb if f.image is not None and f.jpeg is not None]  # the last pair
    assert f.image.shape == (720, 1280, 3) and f.jpeg[:2] == b"\xff\xd8"
    import cv2

    decoded = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
    # The JPEG is the same picture as the unencoded frame (NV12 -> BGR vs MJPEG).
    assert np.abs(decoded.astype(int) - f.image.astype(int)).mean() < 8
    cal = cam.calibration
    assert (cal.width, cal.height) == (1280, 720)
    assert 500 < cal.fx < 2000 and abs(cal.cx - 640) < 100 and abs(cal.cy - 360) < 100
