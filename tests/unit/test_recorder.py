"""Stand-in devices for recorder tests: a camera and a microphone on their own clocks.

They are real :class:`~capture.protocols.RGBDCamera` / :class:`~capture.protocols.Microphone`
backends paced in real time (a message is handed over when its arrival time comes on the
host's monotonic clock), with what the drivers deliver: device clocks with an offset and a
drift, SDK host stamps with jitter, transport latency, sequence numbers. What they
rendered is known exactly, so a test can check where each sample ended up:

* the camera shows a dark frame, and a white one whose mid-exposure is nearest
  ``event_host_ns``;
* the microphone hears low noise, and a click (a 5 ms burst) starting at the sample whose
  true host time is ``event_host_ns``.

Failures on demand: ``disconnect_after`` messages raise DeviceDisconnected (an unplugged
cable), and the end of the script raises EndOfStream.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from capture.errors import DeviceDisconnected, DeviceTimeout, EndOfStream
from capture.messages import (
    NS_PER_S,
    AudioBlock,
    AudioMode,
    CameraCalibration,
    CameraMessage,
    CameraMode,
    DepthFrame,
    DeviceInfo,
    Stamp,
    VideoFrame,
)
from capture.protocols import OpenCloseContext
from tests.fakes import FullDisk

W, H = 96, 64
CLICK_NS = 5_000_000


@dataclass(frozen=True)
class Script:
    """One take's truth: when things start and happen, on the host clock."""

    t0_ns: int
    seconds: float
    event_host_ns: int | None = None
    cam_offset_ns: int = 7_000 * NS_PER_S
    cam_drift_ppm: float = 120.0
    cam_latency_ns: int = 9_000_000
    cam_jitter_ns: int = 300_000
    mic_offset_ns: int = 55 * NS_PER_S
    mic_drift_ppm: float = -250.0
    mic_latency_ns: int = 14_000_000  # arrival after the block's last sample
    mic_jitter_ns: int = 1_000_000
    mic_start_ns: int = 37_000_000  # first audio sample, after t0
    fps: float = 60.0
    depth_every: int = 2
    rate_hz: int = 16_000
    block_frames: int = 160
    drop_rgb: frozenset[int] = frozenset()


def _sleep_until(t_ns: int, timeout_s: float, what: str) -> int:
    wait = t_ns - time.monotonic_ns()
    if wait > timeout_s * NS_PER_S:
        time.sleep(timeout_s)
        raise DeviceTimeout(f"{what}: nothing within {timeout_s} s", hint="read again")
    if wait > 0:
        time.sleep(wait / NS_PER_S)
    return max(t_ns, time.monotonic_ns())


class _Lifetime(OpenCloseContext):
    def __init__(self) -> None:
        self.opened = False
        self.closed = False

    def open(self) -> None:
        self.opened = True

    def close(self) -> None:
        self.closed = True


class StandInCamera(_Lifetime):
    """60 fps RGB as JPEG (as an OAK's encoder hands it over) and 30 fps depth."""

    def __init__(self, script: Script, disconnect_after: int | None = None) -> None:
        super().__init__()
        self.s = script
        self.disconnect_after = disconnect_after
        self.period_ns = NS_PER_S / script.fps
        self.n_frames = int(script.seconds * script.fps)
        self.flash_k = (
            None
            if script.event_host_ns is None
            else round((script.event_host_ns - script.t0_ns) / self.period_ns)
        )
        dark = np.full((H, W, 3), 30, np.uint8)
        white = np.full((H, W, 3), 255, np.uint8)
        self.jpeg_dark = cv2.imencode(".jpg", dark)[1].tobytes()
        self.jpeg_white = cv2.imencode(".jpg", white)[1].tobytes()
        self.depth = np.full((H, W), 600, np.uint16)
        self._queue: list[tuple[int, int, int]] = []  # (arrival, kind, k)
        self._k = 0
        self.delivered = {"rgb": 0, "depth": 0}
        self._rng = np.random.default_rng(3)

    @property
    def mode(self) -> CameraMode:
        return CameraMode(W, H, self.s.fps, W, H, self.s.fps / self.s.depth_every)

    @property
    def calibration(self) -> CameraCalibration:
        return CameraCalibration(W, H, 80.0, 80.0, W / 2 - 0.5, H / 2 - 0.5)

    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo(backend="standin", name="stand-in camera", serial="cam-1")

    def true_ns(self, k: int) -> int:
        return self.s.t0_ns + round(k * self.period_ns)

    def device_ns(self, t_true_ns: int) -> int:
        d = t_true_ns - self.s.t0_ns
        return self.s.cam_offset_ns + round(d * (1 + self.s.cam_drift_ppm * 1e-6))

    def _fill(self) -> None:
        while len(self._queue) < 4 and self._k < self.n_frames:
            k = self._k
            self._k += 1
            t = self.true_ns(k)
            lat = self.s.cam_latency_ns + int(self._rng.exponential(1_000_000))
            if k not in self.s.drop_rgb:
                self._queue.append((t + lat, 0, k))
            if k % self.s.depth_every == 0:
                self._queue.append((t + lat + 3_000_000, 1, k))
            self._queue.sort()

    def read(self, timeout_s: float) -> CameraMessage:
        self._fill()
        if not self._queue:
            raise EndOfStream("stand-in camera: end of script", hint="")
        n = self.delivered["rgb"] + self.delivered["depth"]
        if self.disconnect_after is not None and n >= self.disconnect_after:
            raise DeviceDisconnected("stand-in camera was unplugged", hint="Plug it back in.")
        arrival, kind, k = self._queue[0]
        arrival = _sleep_until(arrival, timeout_s, "stand-in camera")
        self._queue.pop(0)
        t = self.true_ns(k)
        host = t + int(self._rng.normal(0, self.s.cam_jitter_ns))
        if kind == 0:
            stamp = Stamp(self.device_ns(t), k, "standin:cam", arrival, host)
            self.delivered["rgb"] += 1
            jpeg = self.jpeg_white if k == self.flash_k else self.jpeg_dark
            return VideoFrame(stamp, W, H, jpeg=jpeg, exposure_us=4000)
        j = k // self.s.depth_every
        stamp = Stamp(self.device_ns(t), j, "standin:cam", arrival, host)
        self.delivered["depth"] += 1
        return DepthFrame(stamp, self.depth)


class StandInMicrophone(_Lifetime):
    """16 kHz mono in 10 ms blocks on a sample clock that drifts against the host."""

    def __init__(self, script: Script, disconnect_after: int | None = None) -> None:
        super().__init__()
        self.s = script
        self.disconnect_after = disconnect_after
        self.rate_true_hz = script.rate_hz * (1 + script.mic_drift_ppm * 1e-6)
        self.t_start_ns = script.t0_ns + script.mic_start_ns
        self.n_blocks = int((script.seconds * NS_PER_S - script.mic_start_ns) / NS_PER_S
                            * script.rate_hz) // script.block_frames  # fmt: skip
        self.block = 0
        self.delivered = 0
        self._rng = np.random.default_rng(5)
        self.click_sample = (
            None
            if script.event_host_ns is None
            else round((script.event_host_ns - self.t_start_ns) * self.rate_true_hz / NS_PER_S)
        )

    @property
    def mode(self) -> AudioMode:
        return AudioMode(self.s.rate_hz, self.s.block_frames)

    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo(backend="standin", name="stand-in microphone", serial="mic-1")

    @property
    def overflows(self) -> int:
        return 0

    def sample_true_ns(self, i: int) -> int:
        return self.t_start_ns + round(i * NS_PER_S / self.rate_true_hz)

    def samples(self, first: int, n: int) -> np.ndarray:
        x = self._rng.normal(0, 30, n)
        if self.click_sample is not None:
            idx = np.arange(first, first + n)
            burst = (idx >= self.click_sample) & (
                idx < self.click_sample + CLICK_NS * self.s.rate_hz // NS_PER_S
            )
            x[burst] = 20_000 * np.where((idx[burst] - self.click_sample) % 8 < 4, 1, -1)
        return np.clip(x, -32768, 32767).astype(np.int16)

    def read(self, timeout_s: float) -> AudioBlock:
        b = self.block
        if b >= self.n_blocks:
            raise EndOfStream("stand-in microphone: end of script", hint="")
        if self.disconnect_after is not None and b >= self.disconnect_after:
            raise DeviceDisconnected("stand-in microphone was unplugged", hint="Plug it back in.")
        n = self.s.block_frames
        first = b * n
        t_first = self.sample_true_ns(first)
        t_last = self.sample_true_ns(first + n - 1)
        arrival = _sleep_until(
            t_last + self.s.mic_latency_ns + int(self._rng.exponential(500_000)),
            timeout_s,
            "stand-in microphone",
        )
        dev = self.s.mic_offset_ns + round((t_first - self.t_start_ns) * (1 + 1e-4))
        stamp = Stamp(
            dev, b, "standin:mic", arrival, t_first + int(self._rng.normal(0, self.s.mic_jitter_ns))
        )
        self.block += 1
        self.delivered += 1
        return AudioBlock(stamp, self.samples(first, n), self.s.rate_hz, first)


# -- the tests ---------------------------------------------------------------------------------

import _thread  # noqa: E402
import errno  # noqa: E402
import io  # noqa: E402
import threading  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from sync.recorder import RecordConfig, Recorder, RecordResult, RecordStatus  # noqa: E402
from sync.session_reader import SessionReader, SessionTruncatedWarning, recover  # noqa: E402
from sync.session_schema import SessionWriteError  # noqa: E402
from sync.session_writer import SessionWriter  # noqa: E402


def script(seconds: float, **kw: object) -> Script:
    return Script(t0_ns=time.monotonic_ns() + 150_000_000, seconds=seconds, **kw)  # type: ignore[arg-type]


def record(
    tmp_path: Path,
    s: Script,
    *,
    cam: StandInCamera | None = None,
    mic: StandInMicrophone | None = None,
    statuses: list[RecordStatus] | None = None,
    stop: threading.Event | None = None,
    **cfg: object,
) -> tuple[RecordResult, StandInCamera, StandInMicrophone]:
    cam = cam or StandInCamera(s)
    mic = mic or StandInMicrophone(s)
    rc = RecordConfig(
        out_dir=tmp_path, subject="S01", take="t1", backend="standin", status_interval_s=0.25,
        **cfg,  # type: ignore[arg-type]
    )  # fmt: skip
    sink = statuses.append if statuses is not None else None
    return Recorder(cam, mic, rc, status=sink, stop=stop).run(), cam, mic


def read_back(path: Path) -> dict[str, list]:
    out: dict[str, list] = {"/rgb": [], "/depth": [], "/audio": [], "/calibration": []}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SessionTruncatedWarning)
        with SessionReader(path) as r:
            for rec in r.messages():
                out[rec.topic].append(rec)
    return out


def assert_balanced(result: RecordResult) -> None:
    """received == written + dropped (with a reason) for every stream, nothing pending."""
    for name, c in result.counts.items():
        dropped = sum(c["dropped"].values())
        assert c["received"] == c["written"] + dropped, (name, c)
        assert c["pending"] == 0, (name, c)


def test_a_take_accounts_for_every_message_and_stores_clocks_and_loss(tmp_path: Path) -> None:
    drops = frozenset({20, 21, 55})
    statuses: list[RecordStatus] = []
    result, cam, mic = record(tmp_path, script(2.5, drop_rgb=drops), statuses=statuses)
    assert result.ok and result.stopped == "end"
    assert result.path == tmp_path / "S01" / "t1.mcap"
    assert_balanced(result)
    # what the devices handed over is what the file holds, message for message
    assert result.counts["rgb"]["received"] == cam.delivered["rgb"]
    assert result.counts["depth"]["received"] == cam.delivered["depth"]
    assert result.counts["audio"]["received"] == mic.delivered
    got = read_back(result.path)
    assert len(got["/rgb"]) == cam.delivered["rgb"] == cam.n_frames - len(drops)
    assert len(got["/audio"]) == mic.delivered
    assert len(got["/calibration"]) == 1
    assert [r.message.stamp.seq for r in got["/rgb"]] == [
        k for k in range(cam.n_frames) if k not in drops
    ]
    # sequence gaps are counted (20-21 is one gap of two frames, 55 another)
    assert result.counts["rgb"]["seq_gaps"] == 2 and result.counts["rgb"]["seq_missing"] == 3
    with SessionReader(result.path) as r:
        info = r.info
        assert r.complete
    assert info.loss["rgb"]["written"] == cam.delivered["rgb"]
    assert info.loss["rgb"]["received"] == result.counts["rgb"]["received"]
    assert info.clocks["audio"]["unit"] == "sample" and info.clocks["rgb"]["unit"] == "ns"
    assert info.clocks == result.clocks
    assert info.session["backend"] == "standin" and "stand-in camera" in info.session["devices"]
    # frames are at their true host times (the fitted camera clock), well within a ms
    err = [abs(r.t_host_ns - cam.true_ns(r.message.stamp.seq)) for r in got["/rgb"]]
    assert np.percentile(err, 99) < 1_000_000
    # the status line saw every stream at about its rate and nothing dropped
    assert statuses, "no status during a 2.5 s take"
    mid = statuses[len(statuses) // 2]
    assert 45 < mid.rate_hz["rgb"] < 75 and 70 < mid.rate_hz["audio"] < 130
    assert sum(mid.dropped.values()) == 0 and mid.file_bytes > 0
    assert "drift ppm cam" in mid.line() and "dBFS" in mid.line()


def test_seconds_stops_after_that_much_recorded_host_time(tmp_path: Path) -> None:
    result, _, _ = record(tmp_path, script(6.0), seconds=1.5)
    assert result.ok and result.stopped == "seconds"
    assert 1.5 <= result.duration_s < 1.5 + 1.2
    assert_balanced(result)
    with SessionReader(result.path) as r:
        assert r.complete and r.info.clocks and r.info.loss


def test_the_click_is_loudest_in_the_status_and_silence_is_quiet(tmp_path: Path) -> None:
    s = script(2.0)
    s = Script(**{**s.__dict__, "event_host_ns": s.t0_ns + 1_000_000_000})
    statuses: list[RecordStatus] = []
    record(tmp_path, s, statuses=statuses)
    levels = [st.audio_peak_dbfs for st in statuses]
    assert max(levels) > -6.0  # the click is a 20000-amplitude burst: -4.3 dBFS
    assert min(levels) < -40.0  # the noise floor: std 30, about -60 dBFS


def test_a_stop_event_ends_the_take_cleanly(tmp_path: Path) -> None:
    stop = threading.Event()
    threading.Timer(1.0, stop.set).start()
    result, _, _ = record(tmp_path, script(10.0), stop=stop)
    assert result.ok and result.stopped == "stopped"
    assert 0.5 < result.duration_s < 2.5
    assert_balanced(result)
    with SessionReader(result.path) as r:
        assert r.complete and r.info.loss["audio"]["written"] == result.counts["audio"]["written"]


@contextlib.contextmanager
def ctrl_c_after(delay_s: float) -> Iterator[None]:
    """Press Ctrl-C in the main thread after ``delay_s``, unless the block is over first (a
    stray interrupt would end the whole test session). Python's own SIGINT handler is put
    back for the block: an interrupt is only a KeyboardInterrupt under it, and a library an
    earlier test loaded may have replaced it (these two tests failed in the full suite only)."""
    import signal

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    timer = threading.Timer(delay_s, _thread.interrupt_main)
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
        timer.join()
        signal.signal(signal.SIGINT, previous)


def test_ctrl_c_ends_the_take_cleanly_with_the_metadata(tmp_path: Path) -> None:
    with ctrl_c_after(1.0):
        result, _, _ = record(tmp_path, script(10.0))
    assert result.ok and result.stopped == "interrupted"
    assert_balanced(result)
    with SessionReader(result.path) as r:
        assert r.complete
        assert r.info.clocks["rgb"]["n_points"] > 0 and r.info.loss["rgb"]["written"] > 30


def test_an_unplugged_camera_ends_the_take_and_keeps_what_was_written(tmp_path: Path) -> None:
    s = script(10.0)
    result, cam, mic = record(tmp_path, s, cam=StandInCamera(s, disconnect_after=90))
    assert result.stopped == "failed"
    assert type(result.error).__name__ == "DeviceDisconnected"
    assert "unplugged" in str(result.error)
    assert cam.delivered["rgb"] + cam.delivered["depth"] == 90
    assert_balanced(result)
    got = read_back(result.path)
    assert len(got["/rgb"]) == cam.delivered["rgb"] and len(got["/audio"]) == mic.delivered
    with SessionReader(result.path) as r:
        assert r.complete and r.info.loss["rgb"]["written"] == cam.delivered["rgb"]


def test_a_full_disk_ends_the_take_and_the_file_stays_readable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    budget = 60_000
    monkeypatch.setattr(
        SessionWriter, "_open_file", lambda self, p: io.BufferedWriter(FullDisk(p, budget))
    )
    t = time.monotonic()
    result, _, _ = record(tmp_path, script(20.0))
    assert time.monotonic() - t < 15, "the take did not end when the disk filled"
    assert isinstance(result.error, SessionWriteError) and result.stopped == "failed"
    assert result.error.errno == errno.ENOSPC and "recover" in (result.error.hint or "")
    assert 0 < result.path.stat().st_size <= budget
    with pytest.warns(SessionTruncatedWarning), SessionReader(result.path) as r:
        kept = list(r.messages(["/rgb"]))
        assert not r.complete
    assert len(kept) > 10
    report = recover(result.path, tmp_path / "fixed.mcap")
    assert report.messages >= len(kept) and report.chunks_damaged == 0


def test_config_refuses_bad_names_and_durations(tmp_path: Path) -> None:
    from capture.errors import ConfigError

    with pytest.raises(ConfigError, match="take name"):
        RecordConfig(out_dir=tmp_path, subject="S01", take="../x")
    with pytest.raises(ConfigError, match="seconds"):
        RecordConfig(out_dir=tmp_path, subject="S01", take="t", seconds=0)


def test_an_existing_take_is_never_overwritten(tmp_path: Path) -> None:
    (tmp_path / "S01").mkdir()
    (tmp_path / "S01" / "t1.mcap").write_bytes(b"keep me")
    s = script(1.0)
    cam, mic = StandInCamera(s), StandInMicrophone(s)
    with pytest.raises(SessionWriteError, match="already exists"):
        record(tmp_path, s, cam=cam, mic=mic)
    assert (tmp_path / "S01" / "t1.mcap").read_bytes() == b"keep me"
    assert cam.closed and mic.closed  # the devices were released


# -- the command, in-process, with the stand-ins as its backend --------------------------------


@pytest.fixture()
def standin_backend(monkeypatch: pytest.MonkeyPatch) -> dict[str, object]:
    """``avrig record --backend oak`` wired to the stand-ins (``opts`` tunes them)."""
    import avrig.pipelines

    opts: dict[str, object] = {"seconds": 1.5, "disconnect_after": None}

    def fake_open(name: str, sim_config_path: object = None, **kw: object) -> object:
        s = script(float(opts["seconds"]))  # type: ignore[arg-type]
        return avrig.pipelines.Backend(
            name=name,
            camera=StandInCamera(s, disconnect_after=opts["disconnect_after"]),  # type: ignore[arg-type]
            microphone=StandInMicrophone(s),
        )

    monkeypatch.setattr(avrig.pipelines, "open_backend", fake_open)
    return opts


def _record_cli(tmp_path: Path, *extra: str) -> int:
    from avrig.cli import main

    return main(["record", "--backend", "oak", "--subject", "S01", "--take", "t1",
                 "--out", str(tmp_path), "--status-interval", "0.2", *extra])  # fmt: skip


def test_record_command_writes_the_take_and_says_where(
    tmp_path: Path, standin_backend: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    assert _record_cli(tmp_path) == 0
    out = capsys.readouterr()
    take = tmp_path / "S01" / "t1.mcap"
    assert f"take: {take}" in out.out and "complete" in out.out
    assert "rgb 90/90 written" in out.out  # 1.5 s at 60 fps, every frame
    # not a terminal: plain status lines, no carriage returns
    lines = [ln for ln in out.err.splitlines() if "drift ppm" in ln]
    assert len(lines) >= 3 and "\r" not in out.err
    with SessionReader(take) as r:
        assert r.complete and r.info.backend == "oak"


def test_record_command_exit_2_on_an_unplugged_device_keeping_the_take(
    tmp_path: Path, standin_backend: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    standin_backend.update(seconds=10.0, disconnect_after=60)
    assert _record_cli(tmp_path) == 2
    out = capsys.readouterr()
    assert "unplugged" in out.err and "Plug it back in" in out.err
    assert f"take: {tmp_path / 'S01' / 't1.mcap'}" in out.out
    with SessionReader(tmp_path / "S01" / "t1.mcap") as r:
        assert r.complete and r.info.loss["rgb"]["written"] == 40


def test_record_command_exit_130_on_ctrl_c_after_a_clean_close(
    tmp_path: Path, standin_backend: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    standin_backend.update(seconds=10.0)
    with ctrl_c_after(1.0):
        code = _record_cli(tmp_path)
    assert code == 130
    assert "interrupted" in capsys.readouterr().out
    with SessionReader(tmp_path / "S01" / "t1.mcap") as r:
        assert r.complete and r.info.clocks and r.info.loss["rgb"]["written"] > 30


def test_status_printer_rewrites_one_line_on_a_terminal() -> None:
    from avrig.commands.record import StatusPrinter

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    class Line:
        def __init__(self, text: str) -> None:
            self.text = text
            self.elapsed_s = 0.0  # the take's time: no pace to report (StatusPrinter.pace_note)
            self.rate_hz: dict[str, float] = {}

        def line(self) -> str:
            return self.text

    tty = Tty()
    p = StatusPrinter(tty)
    p(Line("a long first line"))
    p(Line("short"))
    p.end()
    assert tty.getvalue() == "\ra long first line\rshort            \n"
