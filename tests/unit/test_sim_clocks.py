"""The simulated devices' clocks: drift, offsets, jitter and losses as configured."""

from __future__ import annotations

import numpy as np

from sim.clocks import CameraClock, MicClock
from sim.config import CameraSection, MicSection

T0 = 5_000_000_000_000


def test_camera_period_in_host_time_follows_the_drift() -> None:
    clk = CameraClock(CameraSection(drift_ppm=300.0, jitter_ms=0.0), T0, seed=1)
    k = np.arange(36_000)  # ten minutes at 60 fps
    t = clk.true_time(k)
    period_ns = np.polyfit(k, t - T0, 1)[0]
    assert abs(period_ns - 1e9 / 60 / (1 + 300e-6)) < 1e-3
    dev = clk.device_time(k)
    # device clock: exactly 1/60 s per frame, far from the host clock (offset_s)
    assert np.all(np.diff(dev) >= 16_666_666) and np.all(np.diff(dev) <= 16_666_667)
    assert abs((dev[0] - t[0]) / 1e9 - CameraSection().offset_s) < 1e-6


def test_camera_stamps_jitter_and_arrivals_are_late() -> None:
    cfg = CameraSection(jitter_ms=2.0, latency_ms=5.0)
    clk = CameraClock(cfg, T0, seed=2)
    k = np.arange(20_000)
    err = clk.host_stamp(k, 0) - clk.true_time(k)
    assert abs(err.mean()) < 0.1e6 and abs(err.std() - 2e6) < 0.1e6
    lat = clk.arrival(k, 0) - clk.true_time(k)
    assert lat.min() >= cfg.latency_ms * 1e6 + cfg.exposure_us * 500
    # the same index gives the same stamp however the stream is read
    assert np.array_equal(clk.arrival(k[100:200], 0), clk.arrival(k, 0)[100:200])


def test_camera_drop_rate() -> None:
    clk = CameraClock(CameraSection(drop_rate=0.005), T0, seed=3)
    rate = clk.dropped(np.arange(200_000), 0).mean()
    assert 0.004 < rate < 0.006


def test_mic_rate_in_host_time_and_latency() -> None:
    cfg = MicSection(drift_ppm=-250.0, latency_ms=40.0)
    clk = MicClock(cfg, T0, seed=4)
    assert abs(clk.rate_true_hz - 16_000 * (1 - 250e-6)) < 1e-9
    n = np.arange(0, 16_000 * 600, 16_000)
    assert np.allclose(clk.true_time(n) - clk.sound_time(n), 40e6)
    assert np.array_equal(clk.device_time(np.array([16_000])), np.array([1_000_000_000]))
    b = np.arange(10_000)
    assert np.all(clk.arrival(b) > clk.true_time((b + 1) * cfg.block_frames))
