"""Clock models and the online fit: exact arithmetic, drift and offset recovery, resets, gaps."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from capture.errors import ConfigError
from sync.clock import (
    ClockFitConfig,
    ClockModel,
    OnlineClockFit,
    audio_sample_index,
    audio_sample_time,
)

MS = 1_000_000


def test_to_host_is_exact_near_1e18() -> None:
    ref_tick, ref_host = 1_700_000_000_123_456_789, 999_999_999_987_654_321
    m = ClockModel("c", "ns", ref_tick, ref_host, ns_per_tick=1.0 + 250e-6)
    # 10 s after the reference: 10 s * (1 + 250 ppm) = 10.0025 s exactly.
    assert m.to_host(ref_tick + 10_000_000_000) == ref_host + 10_002_500_000
    assert m.to_host(ref_tick) == ref_host
    assert m.to_host(ref_tick - 1_000_000) == ref_host - 1_000_250
    # Vectorised, int64 in and out, and identical to the scalar path.
    ticks = ref_tick + np.array([0, 1, 10_000_000_000, -1_000_000], np.int64)
    out = m.to_host(ticks)
    assert out.dtype == np.int64
    assert list(out) == [m.to_host(int(t)) for t in ticks]
    # float64 alone could not even represent the reference exactly.
    assert float(ref_host) != ref_host
    assert abs(m.drift_ppm - 250.0) < 1e-9


def test_model_round_trips_through_json() -> None:
    m = ClockModel(
        "oak:X:device",
        "ns",
        123_456_789_012_345_678,
        987_654_321_098_765_432,
        ns_per_tick=1.000123,
        n_points=17,
        source="host_stamps",
        epoch=2,
    )
    d = json.loads(json.dumps(m.as_dict()))
    assert d["drift_ppm"] == pytest.approx(123.0)
    back = ClockModel.from_dict(d)
    assert back == m
    with pytest.raises(ValueError):
        ClockModel.from_dict({"clock_id": "x"})


def test_audio_sample_time_maps_the_sample_count() -> None:
    rate_true = 16_000 * (1 - 300e-6)
    m = ClockModel(
        "mic",
        "sample",
        0,
        5 * 10**12,
        ns_per_tick=1e9 / rate_true,
        nominal_ns_per_tick=1e9 / 16_000,
    )
    assert audio_sample_time(m, 16_000 * 600) == 5 * 10**12 + round(600e9 / (1 - 300e-6))
    assert m.rate_hz == pytest.approx(rate_true)
    assert m.drift_ppm == pytest.approx(1e6 / (1 - 300e-6) - 1e6)
    idx = audio_sample_index(m, audio_sample_time(m, 123_456))
    assert abs(idx - 123_456) < 0.01
    cam = ClockModel("cam", "ns", 0, 0, ns_per_tick=1.0)
    with pytest.raises(ValueError):
        audio_sample_time(cam, 10)


def _camera(
    seed: int, n: int, drift_ppm: float, *, host: bool, latency: tuple[int, int] = (5 * MS, 30 * MS)
) -> tuple[Any, Any, Any, Any]:
    rng = np.random.default_rng(seed)
    dev = 40_000_000_000 + np.rint(np.arange(n) * 1e9 / 60).astype(np.int64)
    true = 9_000_000_000_000 + np.rint((dev - dev[0]) * (1 + drift_ppm * 1e-6)).astype(np.int64)
    arr = np.maximum.accumulate(
        true
        + rng.uniform(*latency, n).astype(np.int64)
        + np.abs(rng.normal(0, 2 * MS, n)).astype(np.int64)
    )
    hst = true + rng.normal(0, 2 * MS, n).astype(np.int64) if host else None
    return dev, true, arr, hst


@pytest.mark.parametrize("drift_ppm", [-300.0, 0.0, 300.0])
def test_fit_with_host_stamps_recovers_drift_and_offset(drift_ppm: float) -> None:
    dev, true, arr, hst = _camera(1, 60 * 120, drift_ppm, host=True)
    fit = OnlineClockFit("cam")
    for d, a, h in zip(dev, arr, hst, strict=True):
        assert fit.add(int(d), int(a), int(h)) == "ok"
    m = fit.model
    assert m is not None and m.source == "host_stamps"
    assert abs(m.drift_ppm - drift_ppm) < 5.0
    last = slice(-60 * 60, None)  # the last minute, inside the fit's window
    err = m.to_host(dev[last]) - true[last]
    assert np.percentile(np.abs(err), 99) < 0.5 * MS
    assert 1.5 * MS < m.host_jitter_ns < 2.5 * MS  # it measured the 2 ms it was given
    assert m.latency_p50_ns > 5 * MS  # arrivals lie above the model by the latency


def test_fit_from_arrivals_alone_pins_the_drift_and_bounds_the_offset() -> None:
    dev, true, arr, _ = _camera(2, 60 * 120, 200.0, host=False)
    fit = OnlineClockFit("cam", ClockFitConfig(latency_floor_ns=5 * MS))
    for d, a in zip(dev, arr, strict=True):
        fit.add(int(d), int(a))
    m = fit.model
    assert m is not None and m.source == "arrival_envelope"
    assert abs(m.drift_ppm - 200.0) < 2.0
    # Arrivals are causal: the envelope minus the floor is at or a little after the truth.
    err = m.to_host(dev[-3600:]) - true[-3600:]
    assert -0.2 * MS < np.median(err) < 1.0 * MS


def test_memory_is_bounded_by_the_window() -> None:
    cfg = ClockFitConfig(bucket_ns=250 * MS, window_ns=30_000 * MS)
    dev, _true, arr, hst = _camera(3, 60 * 100, 50.0, host=True)
    fit = OnlineClockFit("cam", cfg)
    for d, a, h in zip(dev, arr, hst, strict=True):
        fit.add(int(d), int(a), int(h))
    m = fit.model
    assert m is not None
    assert len(fit._buckets) <= cfg.max_buckets == 120
    assert m.span_ns <= cfg.window_ns
    assert m.n_points <= 60 * 30 + 60
    assert len(fit._buckets.index) == 2 * cfg.max_buckets + 2  # never reallocated


def test_reset_backwards_and_jump_ahead_start_new_epochs() -> None:
    dev, _true, arr, hst = _camera(4, 600, 0.0, host=True)
    fit = OnlineClockFit("cam")
    for i in range(300):
        fit.add(int(dev[i]), int(arr[i]), int(hst[i]))
    # The device restarts: its clock is back near zero.
    assert fit.add(1_000_000, int(arr[300]), int(hst[300])) == "reset"
    assert fit.epoch == 1 and fit.n_resets == 1 and fit.events[-1].kind == "reset"
    for i in range(301, 400):
        assert fit.add(1_000_000 + int(dev[i] - dev[300]), int(arr[i]), int(hst[i])) == "ok"
    m = fit.model
    assert m is not None and m.epoch == 1
    assert abs(m.to_host(1_000_000 + int(dev[399] - dev[300])) - hst[399]) < 10 * MS
    # Device time jumping 5 s ahead of what the host has seen is a jump, i.e. a reset.
    t = 1_000_000 + int(dev[399] - dev[300]) + 5_000_000_000
    assert fit.add(t, int(arr[400]), None) == "reset"
    assert fit.n_resets == 2


def test_small_step_back_is_a_bad_timestamp_not_a_reset() -> None:
    dev, _true, arr, _ = _camera(5, 100, 0.0, host=False)
    fit = OnlineClockFit("cam")
    for i in range(50):
        fit.add(int(dev[i]), int(arr[i]))
    assert fit.classify(int(dev[49]) - 20 * MS, int(arr[50])) == "bad_timestamp"
    assert fit.add(int(dev[49]) - 20 * MS, int(arr[50])) == "bad_timestamp"
    assert fit.n_points == 50 and fit.n_resets == 0


def test_gaps_are_reported() -> None:
    dev, _true, arr, _ = _camera(6, 300, 0.0, host=False)
    fit = OnlineClockFit("cam")
    for i in list(range(100)) + list(range(160, 300)):  # one second missing
        fit.add(int(dev[i]), int(arr[i]))
    assert fit.n_gaps == 1
    ev = fit.events[-1]
    assert ev.kind == "gap" and 0.9e9 < ev.size_ns < 1.2e9


def test_audio_fit_estimates_the_true_rate() -> None:
    rng = np.random.default_rng(7)
    rate_true = 16_000 * (1 + 150e-6)
    n_blocks, block = 100 * 120, 160
    first = np.arange(n_blocks, dtype=np.int64) * block
    t0 = 3_000_000_000_000
    true_first = t0 + first * 1e9 / rate_true
    arr = t0 + (first + block) * 1e9 / rate_true + rng.uniform(5 * MS, 30 * MS, n_blocks)
    adc = true_first + rng.normal(0, 2 * MS, n_blocks)
    fit = OnlineClockFit("mic", unit="sample", nominal_ns_per_tick=1e9 / 16_000)
    for f, a, h in zip(first, arr, adc, strict=True):
        fit.add(int(f), int(a), int(h), span_ticks=block)
    m = fit.model
    assert m is not None and m.unit == "sample"
    assert abs(m.rate_hz - rate_true) < 16_000 * 5e-6
    idx = first[-3000:]
    err = audio_sample_time(m, idx) - (t0 + idx * 1e9 / rate_true)
    assert np.percentile(np.abs(err), 99) < 0.5 * MS


def test_config_is_checked() -> None:
    with pytest.raises(ConfigError):
        ClockFitConfig(bucket_ns=1_000 * MS, window_ns=2_000 * MS)
    with pytest.raises(ConfigError):
        ClockFitConfig(envelope_keep=0.0)
    with pytest.raises(ConfigError):
        OnlineClockFit("x", nominal_ns_per_tick=0.0)
