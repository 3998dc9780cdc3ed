"""The microphone driver on a real input device (opt-in: ``pytest -m hardware``).

Skipped, with the reason, where PortAudio is missing or lists no input. Set
``AVRIG_TEST_MIC`` to a device name substring or index to pick one; the default input
otherwise.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from capture.errors import MissingBackend
from capture.microphone import MicrophoneConfig, SoundDeviceMicrophone, list_input_devices

pytestmark = pytest.mark.hardware


def _device() -> int | str | None:
    try:
        inputs = list_input_devices()
    except MissingBackend as e:
        pytest.skip(f"PortAudio is not available: {e}")
    if not inputs:
        pytest.skip("no audio input device on this machine (PortAudio lists none)")
    chosen = os.environ.get("AVRIG_TEST_MIC")
    if chosen is None:
        return None
    return int(chosen) if chosen.isdigit() else chosen


def test_real_input_delivers_16k_blocks_on_the_host_clock() -> None:
    rows = []
    with SoundDeviceMicrophone(MicrophoneConfig(device=_device())) as mic:
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            b = mic.read(timeout_s=1.0)
            rows.append((b.first_sample, b.n_samples, b.stamp.t_device_ns, b.stamp.t_arrival_ns))
        overflows = mic.overflows
        on_alsa = mic.info.details.get("hostapi") == "ALSA"
    first, n, t_dev, t_arr = np.array(rows, dtype=np.int64).T
    np.testing.assert_array_equal(first[1:], first[:-1] + n[:-1])  # no gaps, no drops
    assert overflows == 0
    rate = np.polyfit((t_arr - t_arr[0]) / 1e9, first, 1)[0]
    assert rate == pytest.approx(16_000, rel=0.01)
    if on_alsa:  # PortAudio's ALSA clock is CLOCK_MONOTONIC, the host clock
        assert np.abs(t_arr - t_dev).max() < 100_000_000
        assert (np.diff(t_dev) > 0).all()
