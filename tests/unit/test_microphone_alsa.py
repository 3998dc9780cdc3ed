"""The microphone driver through real PortAudio and ALSA, on a FIFO-fed ALSA ``file`` device.

Each capture runs in a fresh interpreter (``tests/alsa_fifo.py``), since PortAudio reads the
ALSA configuration once per process. Where a situation cannot be made without hardware (a
busy device, no permission, a device refusing 16 kHz), a fake ``sounddevice`` module stands
in for the library and the driver's own logic is what is tested.
"""

from __future__ import annotations

import importlib.abc
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.signal import resample_poly

from capture.errors import (
    ConfigError,
    DeviceBusy,
    DeviceDisconnected,
    DeviceNotFound,
    DevicePermissionDenied,
    DeviceTimeout,
    MissingBackend,
    ModeMismatch,
)
from capture.microphone import (
    MicrophoneConfig,
    SoundDeviceMicrophone,
    StreamingResampler,
    import_sounddevice,
)
from capture.protocols import Microphone
from tests.alsa_fifo import FifoAlsaDevice, run_capture

RATE_HZ = 16_000
BLOCK = 160
# Columns of the child's "blocks" array.
FIRST, N, T_DEV, T_HOST, T_ARR, T_READ, OVF = range(7)


def find_offset(sent: np.ndarray, got: np.ndarray, probe: int = 64) -> int:
    """Where ``got`` starts inside ``sent`` (seeded noise: a 64-sample probe is unique)."""
    windows = np.lib.stride_tricks.sliding_window_view(sent, probe)
    hits = np.nonzero((windows == got[:probe]).all(axis=1))[0]
    assert len(hits) == 1, f"captured audio found {len(hits)} times in what was sent"
    return int(hits[0])


# --------------------------------------------------------------------------- 16 kHz, real


@pytest.fixture(scope="module")
def noise_capture(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    sent = np.random.default_rng(7).integers(-32768, 32768, size=4 * RATE_HZ).astype(np.int16)
    d = tmp_path_factory.mktemp("alsa16")
    with FifoAlsaDevice(d, sent, rate_hz=RATE_HZ, period_frames=BLOCK, name="avrignoise") as dev:
        summary = run_capture(dev, seconds=2.5, out=d / "cap.npz", config={"device": "avrignoise"})
    assert "error" not in summary, summary
    z = np.load(d / "cap.npz")
    return {"sent": sent, "summary": summary, "blocks": z["blocks"], "samples": z["samples"]}


def test_samples_come_back_bit_exact(noise_capture: dict[str, Any]) -> None:
    sent, got = noise_capture["sent"], noise_capture["samples"]
    assert len(got) > 2 * RATE_HZ, "expected over two seconds of audio"
    off = find_offset(sent, got)
    np.testing.assert_array_equal(got, sent[off : off + len(got)])


def test_first_sample_advances_without_gaps(noise_capture: dict[str, Any]) -> None:
    b = noise_capture["blocks"]
    assert b[0, FIRST] == 0
    np.testing.assert_array_equal(b[1:, FIRST], b[:-1, FIRST] + b[:-1, N])
    assert (b[:, N] == BLOCK).all()
    assert not b[:, OVF].any()
    s = noise_capture["summary"]
    assert (s["overflows"], s["dropped_blocks"], s["dropped_samples"]) == (0, 0, 0)


def test_rate_over_host_time_is_16k_within_1_percent(noise_capture: dict[str, Any]) -> None:
    b = noise_capture["blocks"]
    # Samples received against the host time they arrived at (least squares, robust to the
    # period jitter of single arrivals). The writer paces at 16000/s on the host clock.
    t_s = (b[:, T_ARR] - b[0, T_ARR]) / 1e9
    rate = np.polyfit(t_s, b[:, FIRST], 1)[0]
    assert rate == pytest.approx(RATE_HZ, rel=0.01)


def test_stamps_are_on_the_host_monotonic_clock(noise_capture: dict[str, Any]) -> None:
    b = noise_capture["blocks"]
    # On ALSA, PortAudio's ADC time is CLOCK_MONOTONIC: the driver reports it as host time.
    np.testing.assert_array_equal(b[:, T_HOST], b[:, T_DEV])
    lag_ns = b[:, T_ARR] - b[:, T_HOST]
    assert np.abs(lag_ns).max() < 50_000_000, "ADC time more than 50 ms from arrival"
    assert (np.diff(b[:, T_HOST]) > 0).all(), "ADC times must increase"
    assert (b[:, T_READ] >= b[:, T_ARR]).all()
    # The clock model in sync/ maps sample count to time; the stamps must support it:
    # over the whole take they advance at 16 kHz within 1%.
    slope_ns = np.polyfit(b[:, FIRST], b[:, T_HOST], 1)[0]
    assert slope_ns == pytest.approx(1e9 / RATE_HZ, rel=0.01)


def test_granted_mode_and_clock_are_reported(noise_capture: dict[str, Any]) -> None:
    s = noise_capture["summary"]
    assert "avrignoise" in s["listed"]
    assert s["clock_id"] == "alsa:avrignoise:adc"
    assert s["capture_rate_hz"] == RATE_HZ
    assert s["info"]["details"]["resampled"] == "no"
    assert s["info"]["details"]["hostapi"] == "ALSA"


# --------------------------------------------------------------------------- 48 kHz device


def test_48k_device_is_resampled_to_16k(tmp_path: Path) -> None:
    """A device opened at 48 kHz: the blocks are 16 kHz, the tone keeps its pitch, and the
    stream equals scipy's resample_poly of what was sent (no clicks at block edges)."""
    rate_in, tone_hz = 48_000, 1_000.0
    n = 4 * rate_in
    t = np.arange(n) / rate_in
    rng = np.random.default_rng(3)
    sent = (8000 * np.sin(2 * np.pi * tone_hz * t) + rng.normal(0, 1500, n)).astype(np.int16)
    with FifoAlsaDevice(tmp_path, sent, rate_hz=rate_in, period_frames=480, name="avrig48") as dev:
        s = run_capture(
            dev,
            seconds=2.5,
            out=tmp_path / "cap.npz",
            config={"device": "avrig48", "capture_rate_hz": rate_in},
        )
    assert "error" not in s, s
    assert s["capture_rate_hz"] == rate_in and s["info"]["details"]["resampled"] == "yes"
    assert (s["overflows"], s["dropped_blocks"]) == (0, 0)
    z = np.load(tmp_path / "cap.npz")
    b, got = z["blocks"], z["samples"]
    np.testing.assert_array_equal(b[1:, FIRST], b[:-1, FIRST] + b[:-1, N])
    assert (b[1:, N] == BLOCK).all(), "after the filter's look-ahead every block is 10 ms"

    # Pitch: the strongest frequency of the 16 kHz stream is the tone's (a stream left at
    # 48 kHz but labelled 16 kHz would show 333 Hz).
    seg = got[RATE_HZ // 4 :].astype(np.float64)
    spec = np.abs(np.fft.rfft(seg * np.hanning(len(seg))))
    peak_hz = np.argmax(spec) * RATE_HZ / len(seg)
    assert peak_hz == pytest.approx(tone_hz, abs=RATE_HZ / len(seg))

    # Exact resampling: align on the noise, then compare with resample_poly of the whole
    # sent signal (the stream starts at an input offset that is a multiple of 480).
    ref = resample_poly(sent.astype(np.float64), 1, 3)
    skip = 64  # the first outputs saw zeros before the stream began, not the sent past
    probe = got[skip : skip + 2000].astype(np.float64)
    starts = np.arange(0, len(ref) - len(got))
    err = [np.abs(ref[k + skip : k + skip + 2000] - probe).max() for k in starts[::160]]
    k0 = int(starts[::160][int(np.argmin(err))])
    diff = np.abs(ref[k0 : k0 + len(got)] - got)[skip:]
    assert diff.max() <= 1.0, "resampled stream deviates from resample_poly by over 1 LSB"


# --------------------------------------------------------------------------- bad input, real


def test_no_device_at_all_is_device_not_found(tmp_path: Path) -> None:
    # The system's ALSA configuration; a machine with a sound card has a default input.
    s = run_capture(None, seconds=0.1, out=tmp_path / "x.npz", config={})
    if "error" not in s:
        pytest.skip(f"this machine has an audio input ({s['info']['name']})")
    assert s["error"] == "DeviceNotFound"
    assert "avrig devices" in s["hint"]


def test_unknown_device_name_is_device_not_found(tmp_path: Path) -> None:
    cfg = {"device": "avrig no such input"}
    s = run_capture(None, seconds=0.1, out=tmp_path / "x.npz", config=cfg)
    assert s["error"] == "DeviceNotFound"
    assert "'avrig no such input'" in s["message"] and "avrig devices" in s["hint"]


def test_rate_the_device_refuses_is_mode_mismatch(tmp_path: Path) -> None:
    sent = np.zeros(RATE_HZ, np.int16)
    with FifoAlsaDevice(tmp_path, sent, rate_hz=RATE_HZ, period_frames=BLOCK, name="avrigr") as d:
        s = run_capture(
            d,
            seconds=0.1,
            out=tmp_path / "x.npz",
            config={"device": "avrigr", "capture_rate_hz": 768_000},
        )
    assert s["error"] == "ModeMismatch"
    assert "768000" in s["message"] and "capture_rate_hz" in s["hint"]


# --------------------------------------------------------------------------- fakes of sounddevice


class PortAudioError(Exception):
    """Shaped like sounddevice's: (message, PaErrorCode[, (hostapi, host errno, text)])."""


class FakeStream:
    def __init__(self, sd: FakeSoundDevice, **kw: Any) -> None:
        self.sd, self.kw = sd, kw
        self.samplerate = float(sd.granted_rate or kw["samplerate"])
        self.latency = 0.01
        self.active = False
        self.closed = False
        self.callback = kw["callback"]
        sd.streams.append(self)

    def start(self) -> None:
        if self.sd.start_error:
            raise self.sd.start_error
        self.active = True

    def abort(self) -> None:
        self.active = False

    def close(self) -> None:
        self.closed = True


class FakeSoundDevice(types.ModuleType):
    """Enough of ``sounddevice`` for the driver: one ALSA input with a default rate."""

    PortAudioError = PortAudioError

    def __init__(self, *, refuse: tuple[int, ...] = (), default_rate: int = 48_000) -> None:
        super().__init__("sounddevice")
        self.refuse = refuse
        self.default_rate = default_rate
        self.open_error: Exception | None = None
        self.start_error: Exception | None = None
        self.granted_rate: int | None = None
        self.streams: list[FakeStream] = []
        self.device = {
            "name": "USB PnP Sound Device: Audio (hw:1,0)",
            "index": 3,
            "hostapi": 0,
            "max_input_channels": 1,
            "default_samplerate": float(default_rate),
        }

    def query_devices(self, device: Any = None, kind: str | None = None) -> Any:
        if device is None and kind is None:
            return [self.device]
        if device not in (None, 3) and device not in self.device["name"]:
            raise ValueError(f"No input device matching {device!r}")
        return self.device

    def query_hostapis(self, index: int) -> dict[str, Any]:
        return {"name": "ALSA"}

    def check_input_settings(self, *, samplerate: int, **kw: Any) -> None:
        if self.open_error:
            raise self.open_error
        if samplerate in self.refuse:
            raise PortAudioError("Invalid sample rate", -9997)

    def InputStream(self, **kw: Any) -> FakeStream:
        if self.open_error:
            raise self.open_error
        return FakeStream(self, **kw)


class TimeInfo:
    def __init__(self, adc: float, current: float) -> None:
        self.inputBufferAdcTime = adc
        self.currentTime = current


class Status:
    def __init__(self, overflow: bool = False) -> None:
        self.input_overflow = overflow


def fake_mic(sd: FakeSoundDevice, **cfg: Any) -> SoundDeviceMicrophone:
    return SoundDeviceMicrophone(MicrophoneConfig(**cfg), _import=lambda: sd)


def test_driver_satisfies_the_microphone_protocol() -> None:
    assert isinstance(fake_mic(FakeSoundDevice()), Microphone)


def test_busy_device_says_close_the_other_program() -> None:
    sd = FakeSoundDevice()
    sd.open_error = PortAudioError("Device unavailable", -9985)
    with pytest.raises(DeviceBusy, match="busy") as e:
        fake_mic(sd).open()
    assert "fuser" in (e.value.hint or "")


def test_permission_denied_points_at_the_audio_group() -> None:
    sd = FakeSoundDevice()
    sd.open_error = PortAudioError(
        "Unanticipated host error", -9999, (0, -13, "snd_pcm_open: Permission denied")
    )
    with pytest.raises(DevicePermissionDenied) as e:
        fake_mic(sd).open()
    assert "audio" in (e.value.hint or "") and "usermod" in (e.value.hint or "")


def test_device_refusing_16k_is_opened_at_its_default_rate_and_resampled() -> None:
    sd = FakeSoundDevice(refuse=(16_000,), default_rate=44_100)
    mic = fake_mic(sd)
    with mic:
        (stream,) = sd.streams
        assert stream.kw["samplerate"] == 44_100
        assert stream.kw["blocksize"] == 441  # still 10 ms
        assert mic.capture_rate_hz == 44_100
        assert mic.info.details["resampled"] == "yes"
    assert stream.closed


def test_device_refusing_both_rates_is_mode_mismatch() -> None:
    sd = FakeSoundDevice(refuse=(16_000, 48_000), default_rate=48_000)
    with pytest.raises(ModeMismatch, match="16000 nor 48000"):
        fake_mic(sd).open()
    assert sd.streams == []


def test_granted_rate_other_than_asked_is_mode_mismatch_and_releases_the_stream() -> None:
    sd = FakeSoundDevice()
    sd.granted_rate = 44_100
    with pytest.raises(ModeMismatch, match="granted 44100 Hz"):
        fake_mic(sd).open()
    assert sd.streams[0].closed


def test_failed_start_releases_the_stream() -> None:
    sd = FakeSoundDevice()
    sd.start_error = PortAudioError("Device unavailable", -9985)
    with pytest.raises(DeviceBusy):
        fake_mic(sd).open()
    assert sd.streams[0].closed


def test_missing_portaudio_names_the_install_command(monkeypatch: pytest.MonkeyPatch) -> None:
    class NoPortAudio(importlib.abc.MetaPathFinder):
        def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
            if name == "sounddevice":
                raise OSError("PortAudio library not found")

    monkeypatch.delitem(sys.modules, "sounddevice", raising=False)
    monkeypatch.setattr(sys, "meta_path", [NoPortAudio(), *sys.meta_path])
    with pytest.raises(MissingBackend) as e:
        import_sounddevice()
    assert "libportaudio2" in (e.value.hint or "")


def test_drops_skip_the_timeline_and_overflows_are_flagged() -> None:
    sd = FakeSoundDevice()
    mic = fake_mic(sd, queue_blocks=2)
    with mic:
        cb = sd.streams[0].callback
        block = np.arange(BLOCK, dtype=np.int16).reshape(-1, 1)
        for k in range(4):  # the queue holds 2: blocks 2 and 3 are dropped
            cb(block, BLOCK, TimeInfo(100.0 + k * 0.01, 100.02 + k * 0.01), Status())
        a, b = mic.read(0.1), mic.read(0.1)
        cb(block, BLOCK, TimeInfo(100.04, 100.06), Status(overflow=True))
        c = mic.read(0.1)
        with pytest.raises(DeviceTimeout):
            mic.read(0.01)
    assert (a.first_sample, b.first_sample, c.first_sample) == (0, 160, 640)
    assert (a.overflow, b.overflow, c.overflow) == (False, False, True)
    assert (mic.dropped_blocks, mic.dropped_samples, mic.overflows) == (2, 320, 1)
    assert c.stamp.t_device_ns == 100_040_000_000 and c.stamp.t_host_ns == c.stamp.t_device_ns
    np.testing.assert_array_equal(a.samples, block[:, 0])


def test_zero_adc_time_falls_back_to_current_time_minus_the_block() -> None:
    sd = FakeSoundDevice()
    with fake_mic(sd) as mic:
        block = np.zeros((BLOCK, 1), np.int16)
        sd.streams[0].callback(block, BLOCK, TimeInfo(0.0, 50.0), Status())
        b = mic.read(0.1)
        assert b.stamp.t_device_ns == 50_000_000_000 - 10_000_000
        assert mic.info.details["timestamps"] == "currentTime - block duration"


def test_config_rejects_nonsense() -> None:
    with pytest.raises(ConfigError):
        MicrophoneConfig(rate_hz=0)
    with pytest.raises(ConfigError):
        MicrophoneConfig(latency_s="medium")
    with pytest.raises(ConfigError):
        MicrophoneConfig(latency_s=5.0)


# --------------------------------------------------------------------------- the resampler


@pytest.mark.parametrize("rate_in", [48_000, 44_100, 22_050, 8_000])
def test_streaming_resampler_equals_resample_poly(rate_in: int) -> None:
    """Fed in random-sized blocks, the stream equals resample_poly over the whole signal:
    state carries across block edges and output m sits at input position m * down / up."""
    rng = np.random.default_rng(rate_in)
    x = rng.normal(0, 3000, 3 * rate_in)
    rs = StreamingResampler(rate_in, RATE_HZ)
    outs, expected_first, i = [], 0, 0
    while i < len(x):
        k = int(rng.integers(1, 1000))
        first, y = rs.push(x[i : i + k])
        i += k
        assert first == expected_first
        expected_first += len(y)
        outs.append(y)
    y = np.concatenate(outs)
    ref = resample_poly(x, RATE_HZ, rate_in)
    assert 0 <= len(ref) - len(y) <= rs.lookahead_outputs, "only the look-ahead may be missing"
    np.testing.assert_allclose(y, ref[: len(y)], atol=1e-6)


def test_streaming_resampler_restarts_after_a_gap() -> None:
    rs = StreamingResampler(48_000, RATE_HZ)
    rs.push(np.ones(4800))
    rs.reset(9600)  # 4800 input samples lost
    first, _ = rs.push(np.ones(4800))
    assert first == 3200  # output index of input sample 9600
    assert rs.output_position(first) == 9600


class PluggableSoundDevice(FakeSoundDevice):
    """The fake with a device list PortAudio re-reads on ``_initialize`` (as sounddevice's
    private ``_terminate``/``_initialize`` make it do): unplug it and it is not listed."""

    def __init__(self) -> None:
        super().__init__(default_rate=16_000)
        self.plugged = True
        self.inits = 0

    def _terminate(self) -> None: ...

    def _initialize(self) -> None:
        self.inits += 1

    def query_devices(self, device: Any = None, kind: str | None = None) -> Any:
        if device is None and kind is None:
            return [self.device] if self.plugged else []
        return super().query_devices(device, kind)


def test_an_unplugged_microphone_stalls_then_is_reopened_by_name_at_its_new_index() -> None:
    sd = PluggableSoundDevice()
    mic = fake_mic(sd, stall_timeout_s=0.05)
    block = np.arange(BLOCK, dtype=np.int16).reshape(-1, 1)
    with mic:
        cb = sd.streams[0].callback
        for k in range(3):
            cb(block, BLOCK, TimeInfo(100.0 + k * 0.01, 100.02 + k * 0.01), Status())
        got = [mic.read(0.1).first_sample for _ in range(3)]
        # unplugged: the callback stops, the stream still says it is active
        sd.plugged = False
        with pytest.raises(DeviceTimeout):
            mic.read(0.01)  # a short silence is only a timeout
        with pytest.raises(DeviceDisconnected, match="stalled"):
            mic.read(0.1)
        with pytest.raises(DeviceNotFound, match="not connected"):
            mic.reconnect(0.05)
        assert sd.streams[0].closed
        sd.plugged = True
        sd.device = dict(sd.device, index=4)  # back, numbered differently
        assert mic.reconnect(0.5) == "unplugged"
        assert sd.streams[-1].kw["device"] == 4 and sd.inits >= 2
        cb = sd.streams[-1].callback
        cb(block, BLOCK, TimeInfo(105.0, 105.02), Status())
        again = mic.read(0.1)
        # a stream error with the device still there is "reopened"
        assert mic.reconnect(0.5) == "reopened"
    assert got == [0, 160, 320]
    assert again.first_sample == 0 and not again.overflow  # a new timeline from sample 0
    assert again.stamp.t_device_ns == 105_000_000_000


def test_a_real_alsa_input_that_stalls_is_reopened_by_name_and_starts_from_zero(
    tmp_path: Path,
) -> None:
    """The real PortAudio path: the FIFO's writer stops for 2 s (the device went silent, as
    a USB microphone pulled out can leave its stream), the driver calls it a stall, and
    ``reconnect`` re-lists PortAudio's devices, finds it by name and reads it again."""
    sent = np.random.default_rng(8).integers(-32768, 32768, size=6 * RATE_HZ).astype(np.int16)
    with FifoAlsaDevice(
        tmp_path, sent, rate_hz=RATE_HZ, period_frames=BLOCK, name="avrigstall"
    ) as dev:
        dev.pause_at_frame, dev.pause_s = RATE_HZ, 2.0
        summary = run_capture(dev, seconds=5.0, out=tmp_path / "cap.npz", reconnect=True,
                              config={"device": "avrigstall", "stall_timeout_s": 0.5})  # fmt: skip
    assert "error" not in summary, summary
    (event,) = summary["events"]
    assert "stalled" in event["error"] and event["reason"] == "reopened"
    blocks = np.load(tmp_path / "cap.npz")["blocks"]
    first = blocks[:, 0]
    restart = int(np.flatnonzero(np.diff(first) < 0)[0]) + 1
    assert first[restart] == 0 and restart > 50  # a second of audio, then from 0 again
    assert len(first) - restart > 150  # the stream runs on after the reopen
    assert np.all(np.diff(first[restart:]) == BLOCK)
