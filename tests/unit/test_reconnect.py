"""A device that goes away and comes back mid-take (issue #17): clock segments in the
synchroniser, the router reopening a device while the other keeps being read, and the
session format's segment records (old takes read as one segment)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from capture.errors import DeviceDisconnected, DeviceNotFound
from capture.messages import AudioBlock, DepthFrame, VideoFrame
from sync.clock import ClockSegment, segment_at
from sync.router import Router, RouterConfig
from sync.session_reader import SessionReader
from sync.session_writer import SessionWriter
from sync.synchroniser import Message, Synchroniser
from tests.unit.test_router import ListCamera, ListMicrophone, MemorySink
from tests.unit.test_synchroniser import MS, make_take, run_virtual

S = 1_000_000_000


def _shift(m: Message, host_ns: int, clock_id: str | None = None) -> Message:
    """``m`` later by ``host_ns`` on the host (arrival and host stamp), device time as is."""
    st = m.stamp
    stamp = dataclasses.replace(
        st,
        t_arrival_ns=st.t_arrival_ns + host_ns,
        t_host_ns=None if st.t_host_ns is None else st.t_host_ns + host_ns,
        clock_id=clock_id or st.clock_id,
    )
    return dataclasses.replace(m, stamp=stamp)


def _cam(msgs: list[Message]) -> list[Message]:
    return [m for m in msgs if isinstance(m, VideoFrame | DepthFrame)]


class ReopeningCamera(ListCamera):
    """Serves ``first``, then its link breaks; ``reconnect`` fails ``misses`` times (not on
    the bus yet), then the camera is back and serves ``second`` (its clock restarted)."""

    def __init__(self, first: list[Message], second: list[Message], misses: int = 2) -> None:
        super().__init__(first + second, end=None)
        self._cut = len(first)
        self._misses = misses
        self._down = False
        self.attempts = 0

    def _next(self) -> Message:
        if self._i == self._cut and not self._down:
            self._down = True
            self._cut = -1
            raise DeviceDisconnected("stand-in OAK: X_LINK_ERROR", hint="reopened by serial")
        if self._down:
            raise DeviceDisconnected("stand-in OAK: device closed", hint="reconnect first")
        return super()._next()

    def reconnect(self, timeout_s: float) -> str:
        self.attempts += 1
        if self.attempts <= self._misses:
            raise DeviceNotFound("no OAK with that serial yet", hint="rebooting")
        self._down = False
        return "device reset"


def _camera_reset_take() -> tuple[list[Message], list[Message], list[Message], dict, int]:
    """16 s of a take; the camera resets at 8 s and is back 1.5 s later for 8 s more."""
    a = make_take(16.0, seed=41)
    b = make_take(8.0, seed=42, cam_drift_ppm=-150.0)
    cam_a = [m for m in _cam(a.messages) if m.stamp.t_arrival_ns < a.audio_t0_true_ns + 7.7 * S]
    shift = int(a.audio_t0_true_ns + 9.2 * S - (b.audio_t0_true_ns - 300 * MS))
    cam_b = [_shift(m, shift) for m in _cam(b.messages)]
    truth = {
        (0, "rgb"): a.rgb_true,
        (1, "rgb"): {k: v + shift for k, v in b.rgb_true.items()},
        (0, "depth"): a.depth_true,
        (1, "depth"): {k: v + shift for k, v in b.depth_true.items()},
    }
    mic = [m for m in a.messages if isinstance(m, AudioBlock)]
    return cam_a, cam_b, mic, truth, shift


def test_the_router_reopens_a_camera_and_the_take_has_a_segment_per_session() -> None:
    cam_a, cam_b, mic, truth, _ = _camera_reset_take()
    camera = ReopeningCamera(cam_a, cam_b)
    sink = MemorySink()
    segs_seen: list[tuple[dict, list]] = []
    sink.set_segments = lambda segs, gaps: segs_seen.append((segs, gaps))  # type: ignore[attr-defined]
    router = Router(RouterConfig(), camera=camera, microphone=ListMicrophone(mic), sink=sink)
    with router:
        result = router.wait(timeout_s=60)
    assert result.error is None and camera.attempts == 3
    # every message of both devices was written, the microphone's through the outage too
    assert len(sink.rows) == len(cam_a) + len(cam_b) + len(mic)
    segs = {k: [ClockSegment.from_dict(d) for d in v] for k, v in result.segments.items()}
    assert [s.began for s in segs["rgb"]] == ["start", "device reset"]
    assert [s.began for s in segs["depth"]] == ["start", "device reset"]
    assert [s.began for s in segs["audio"]] == ["start"]
    gaps = {(g["stream"], g["reason"]): g for g in result.gaps}
    assert set(gaps) == {("rgb", "device reset"), ("depth", "device reset")}
    assert 1.4 * S < gaps[("rgb", "device reset")]["duration_ns"] < 1.6 * S
    audio_t = [t for k, _, t in sink.rows if k == "audio"]
    g = gaps[("rgb", "device reset")]
    assert sum(g["t_from_ns"] < t < g["t_to_ns"] for t in audio_t) > 130  # ~1.5 s of blocks
    # each segment's model maps its own session (drift +280 ppm, then -150 ppm: never one
    # line across the two), within a millisecond of the truth on the stamps' 2 ms jitter
    assert segs["rgb"][0].model.drift_ppm == pytest.approx(280, abs=60)
    assert segs["rgb"][1].model.drift_ppm == pytest.approx(-150, abs=60)
    for kind in ("rgb", "depth"):
        err = []
        for k, m, t in sink.rows:
            if k == kind:
                seg = segment_at(segs[kind], t)
                true = truth[(seg.index, kind)][m.stamp.seq]
                err.append(abs(seg.model.to_host(m.stamp.t_device_ns) - true))
        assert np.percentile(err, 99) < 1.5 * MS, (kind, np.percentile(err, [50, 99]))
    # the outage, for the operator
    (outage,) = result.outages
    assert outage.device == "camera" and outage.reason == "device reset"
    assert "back after 1.5 s (device reset); recording continues" in outage.line()
    assert segs_seen and set(segs_seen[-1][0]) == {"rgb", "depth", "audio"}


def test_a_camera_that_does_not_come_back_ends_the_take_with_what_was_recorded() -> None:
    cam_a, cam_b, mic, _, _ = _camera_reset_take()
    camera = ReopeningCamera(cam_a, cam_b, misses=10**6)
    sink = MemorySink()
    router = Router(
        RouterConfig(reconnect_timeout_s=0.3),
        camera=camera,
        microphone=ListMicrophone(mic),
        sink=sink,
    )
    router.start()
    with pytest.raises(DeviceDisconnected, match="did not come back within"):
        router.wait(timeout_s=60)
    assert sum(k in ("rgb", "depth") for k, _, _ in sink.rows) == len(cam_a)
    assert router.result.outages[0].gave_up


def test_begin_session_splits_a_segment_even_where_the_clock_did_not_restart() -> None:
    # a camera unplugged and replugged without a reboot: its clock goes on, the sessions
    # are still fitted apart; the same messages without the marker make one segment
    take = make_take(6.0, seed=43)
    cam = _cam(take.messages)
    cut = len(cam) // 2
    later = [_shift(m, 0) for m in cam[cut:]]
    for mark in (True, False):
        sync = Synchroniser()
        run_virtual(sync, cam[:cut])
        if mark:
            sync.begin_session(("rgb", "depth"), "unplugged")
        run_virtual(sync, later)
        segs = sync.segments()
        assert [s.began for s in segs["rgb"]] == (["start", "unplugged"] if mark else ["start"])
        assert sum(s.n_messages for s in segs["rgb"]) == sum(isinstance(m, VideoFrame) for m in cam)
    with pytest.raises(ValueError, match="unknown session start"):
        sync.begin_session(("rgb",), "gremlins")


def test_a_mic_restarting_from_sample_zero_is_a_new_segment_and_its_samples_stay_apart() -> None:
    take = make_take(6.0, seed=44)
    mic = [m for m in take.messages if isinstance(m, AudioBlock)]
    cut = len(mic) // 2
    again = [_shift(m, 2 * S) for m in mic[:cut]]  # sample 0 again, 2 s after the first
    sync = Synchroniser()
    _, fwd = run_virtual(sync, mic[:cut] + again)
    segs = sync.segments()["audio"]
    assert [s.began for s in segs] == ["start", "clock reset"]
    assert segs[1].tick_first == 0 and segs[0].n_messages == segs[1].n_messages == cut
    assert len(fwd) == 2 * cut  # nothing merged or fabricated across the restart


def test_segments_are_written_and_an_old_take_reads_as_one_segment(tmp_path: Path) -> None:
    take = make_take(3.0, seed=45)
    sync = Synchroniser()
    _, fwd = run_virtual(sync, take.messages)
    for with_segments in (True, False):
        path = tmp_path / f"t{int(with_segments)}.mcap"
        with SessionWriter(path, {"subject": "S", "take": "t", "backend": "test"}) as w:
            for f in fwd:
                getattr(w, f"write_{f.stream}")(f.msg, f.t_host_ns)
            w.set_clocks(sync.clocks())
            if with_segments:
                segs = sync.segments()
                w.set_segments(
                    {k: [s.as_dict() for s in v] for k, v in segs.items()},
                    [g.as_dict() for g in sync.gaps()],
                )
        with SessionReader(path) as r:
            info = r.info
            rec = next(iter(r.messages(["/rgb"])))
            for stream in ("rgb", "depth", "audio"):
                (seg,) = info.clock_segments(stream)
                assert seg.model == sync.models()[stream]
            t = info.to_host("rgb", rec.message.stamp.t_device_ns, rec.t_host_ns)
            assert t == sync.models()["rgb"].to_host(rec.message.stamp.t_device_ns)
            assert info.gaps == []
