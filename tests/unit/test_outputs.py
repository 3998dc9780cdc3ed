"""Live outputs over loopback: VMC (a python-osc server), Live Link Face (a decoder written
here from the published packet layout), and the Live Link CSV (Python's csv module)."""

from __future__ import annotations

import csv
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pythonosc import dispatcher as osc_dispatcher
from pythonosc import osc_bundle, osc_server
from scipy.spatial.transform import Rotation

from fitting.arkit import BLENDSHAPE_NAMES
from inference.outputs import (
    CsvConfig,
    CsvWriter,
    LiveFrame,
    LiveLinkConfig,
    LiveLinkSender,
    OutputError,
    VmcConfig,
    VmcSender,
    eye_yaw_pitch_roll,
    head_yaw_pitch_roll,
)

N_FRAMES = 100
FRAME_NS = 1_000_000_000 // 50  # 50 fps: whole nanoseconds per frame


def frame_values(k: int) -> np.ndarray:
    """Distinct values per frame and per shape, in [0, 1]."""
    return ((k * 0.013 + np.arange(52) * 0.0191) % 1.0).astype(np.float32)


def frame_pose(k: int) -> np.ndarray:
    return np.array([0.01 * k, -0.2 + 0.003 * k, 0.05, 5.0 * k, -3.0, 620.0 + k])


def make_frame(k: int, t0_ns: int = 5_000_000_000) -> LiveFrame:
    return LiveFrame(t0_ns + k * FRAME_NS, 1000 + k, frame_values(k), frame_pose(k))


# ---------------------------------------------------------------------------------------------
# VMC


class VmcReceiver:
    """A python-osc threading server that groups each datagram's messages (one thread per
    datagram) and closes a frame at /VMC/Ext/Blend/Apply."""

    def __init__(self) -> None:
        self.frames: list[dict] = []
        self._pending: dict[int, dict] = {}
        self._lock = threading.Lock()
        d = osc_dispatcher.Dispatcher()
        d.map("/VMC/Ext/Blend/Val", self._val)
        d.map("/VMC/Ext/Blend/Apply", self._apply)
        d.map("/VMC/Ext/Root/Pos", self._root)
        self.server = osc_server.ThreadingOSCUDPServer(("127.0.0.1", 0), d)
        self.server.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self._thread.start()

    def _cur(self) -> dict:
        return self._pending.setdefault(threading.get_ident(), {"vals": {}, "order": []})

    def _val(self, _addr: str, name: str, value: float) -> None:
        cur = self._cur()
        cur["vals"][name] = value
        cur["order"].append(name)

    def _root(self, _addr: str, *args: object) -> None:
        self._cur()["root"] = args

    def _apply(self, _addr: str) -> None:
        cur = self._pending.pop(threading.get_ident())
        with self._lock:
            self.frames.append(cur)

    def wait(self, n: int, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.frames) < n and time.monotonic() < deadline:
            time.sleep(0.01)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def test_vmc_every_frame_carries_all_52_names_and_apply_with_their_values() -> None:
    rx = VmcReceiver()
    try:
        with VmcSender(VmcConfig(port=rx.port)) as tx:
            for k in range(N_FRAMES):
                tx.send(make_frame(k))
                time.sleep(0.001)
            rx.wait(N_FRAMES)
            assert tx.stats.frames == N_FRAMES and tx.stats.dropped == 0
            assert tx.stats.datagrams == N_FRAMES, "one bundle per frame by default"
    finally:
        rx.close()
    assert len(rx.frames) == N_FRAMES, "an Apply for every frame sent"
    got = {}
    for fr in rx.frames:
        assert fr["order"] == list(BLENDSHAPE_NAMES), "all 52 names, once each, in order"
        values = np.array([fr["vals"][n] for n in BLENDSHAPE_NAMES], dtype=np.float32)
        got[round(float(fr["root"][3]) * 1000)] = values  # p.z identifies the frame
    for k in range(N_FRAMES):
        # p.z = -(620 + k - 600) mm in metres
        np.testing.assert_array_equal(got[-(20 + k)], frame_values(k))


def test_vmc_blend_messages_are_byte_for_byte_pythonosc_s() -> None:
    """The precomputed Blend/Val prefixes (one array conversion per frame) encode exactly as
    pythonosc's message builder does, for every name and for awkward values."""
    from pythonosc.osc_message_builder import OscMessageBuilder

    def built(address: str, *args: tuple[object, str]) -> bytes:
        b = OscMessageBuilder(address=address)
        for v, kind in args:
            b.add_arg(v, kind)
        return bytes(b.build().dgram)

    values = np.array([0.0, -0.0, 1.0, 0.5, 1e-8, 0.123456789, 0.99999994] * 8)[:52]
    frame = LiveFrame(5_000_000_000, 7, values.astype(np.float32), frame_pose(0))
    tx = VmcSender(VmcConfig(port=9))
    try:
        (datagram,) = tx.encode(frame)
    finally:
        tx.close()
    expected = [
        built("/VMC/Ext/Blend/Val", (n, "s"), (float(np.float32(v)), "f"))
        for n, v in zip(BLENDSHAPE_NAMES, values, strict=True)
    ]
    expected.append(built("/VMC/Ext/Blend/Apply"))
    tail = b"".join(len(m).to_bytes(4, "big") + m for m in expected)
    assert datagram.endswith(tail)
    assert osc_bundle.OscBundle(datagram).num_contents == 4 + 52 + 1


def test_vmc_root_is_the_head_in_unity_axes() -> None:
    """Root position: metres from the reference, Unity axes (right = performer's right, y up,
    z toward the camera); quaternion: the head rotation's (qx, qy, qz, qw)."""
    rx = VmcReceiver()
    rvec = np.array([0.1, -0.4, 0.2])
    # 100 mm to image right (the performer's left), 50 mm up, 80 mm nearer the camera.
    pose = np.array([*rvec, 100.0, -50.0, 520.0])
    try:
        with VmcSender(VmcConfig(port=rx.port, reference_mm=(0.0, 0.0, 600.0))) as tx:
            tx.send(LiveFrame(1, 1, np.zeros(52), pose))
            rx.wait(1)
    finally:
        rx.close()
    name, px, py, pz, qx, qy, qz, qw = rx.frames[0]["root"]
    assert name == "root"
    np.testing.assert_allclose([px, py, pz], [-0.1, 0.05, 0.08], atol=1e-6)
    np.testing.assert_allclose([qx, qy, qz, qw], Rotation.from_rotvec(rvec).as_quat(), atol=1e-6)


def test_vmc_split_bundles_fit_the_limit_and_keep_apply_last() -> None:
    tx = VmcSender(VmcConfig(max_datagram_bytes=1400))
    try:
        datagrams = tx.encode(make_frame(3))
    finally:
        tx.close()
    assert len(datagrams) > 1 and all(len(d) <= 1400 for d in datagrams)
    messages = []
    for d in datagrams:
        assert osc_bundle.OscBundle.dgram_is_bundle(d)
        messages += [m for m in osc_bundle.OscBundle(d)]
    addresses = [m.address for m in messages]
    assert addresses.count("/VMC/Ext/Blend/Val") == 52
    assert addresses.index("/VMC/Ext/Blend/Apply") > max(
        i for i, a in enumerate(addresses) if a == "/VMC/Ext/Blend/Val"
    )
    assert "/VMC/Ext/Blend/Apply" in [m.address for m in osc_bundle.OscBundle(datagrams[-1])]


# ---------------------------------------------------------------------------------------------
# Live Link Face: a decoder of our own, from the published layout (big-endian throughout)


def decode_live_link(packet: bytes) -> dict:
    off = 0
    (version,) = struct.unpack_from(">B", packet, off)
    off += 1
    (n,) = struct.unpack_from(">i", packet, off)
    off += 4
    device = packet[off : off + n].decode("utf-8")
    off += n
    (n,) = struct.unpack_from(">i", packet, off)
    off += 4
    subject = packet[off : off + n].decode("utf-8")
    off += n
    frame, sub, num, den = struct.unpack_from(">ifii", packet, off)
    off += 16
    (count,) = struct.unpack_from(">B", packet, off)
    off += 1
    values = struct.unpack_from(f">{count}f", packet, off)
    off += 4 * count
    assert off == len(packet), "no trailing bytes"
    return dict(
        version=version, device=device, subject=subject, frame=frame, sub=sub,
        fps=(num, den), count=count, values=np.array(values, dtype=np.float32),
    )  # fmt: skip


def test_live_link_packets_decode_to_the_sent_values() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    cfg = LiveLinkConfig(
        port=rx.getsockname()[1], subject_name="perf1", fps=50, timecode="from_start"
    )
    packets = []
    try:
        with LiveLinkSender(cfg) as tx:
            for k in range(N_FRAMES):
                tx.send(make_frame(k))
            for _ in range(N_FRAMES):
                packets.append(decode_live_link(rx.recv(4096)))
    finally:
        rx.close()
    for k, p in enumerate(packets):
        assert p["version"] == 6 and p["count"] == 61 and p["fps"] == (50, 1)
        assert p["device"] == cfg.device_id and len(p["device"]) == 36
        assert p["subject"] == "perf1"
        assert p["frame"] + p["sub"] == pytest.approx(k, abs=1e-4), "frames at 50 fps from 0"
        np.testing.assert_array_equal(p["values"][:52], frame_values(k))
        yaw, pitch, roll = head_yaw_pitch_roll(frame_pose(k)[:3])
        np.testing.assert_allclose(p["values"][52:55], [yaw, pitch, roll], atol=1e-6)
        np.testing.assert_allclose(p["values"][55:], eye_yaw_pitch_roll(frame_values(k)), atol=1e-6)


@pytest.mark.parametrize(
    ("rvec", "expected"),
    [
        # turning to the performer's left moves the face toward +x (image right)
        ((0.0, -0.3, 0.0), (0.3, 0.0, 0.0)),
        # looking up tilts the face toward -y (image up)
        ((-0.2, 0.0, 0.0), (0.0, 0.2, 0.0)),
        ((0.0, 0.0, 0.1), (0.0, 0.0, 0.1)),
    ],
)
def test_head_angles_have_the_documented_signs(rvec: tuple, expected: tuple) -> None:
    face_dir = Rotation.from_rotvec(rvec).apply([0.0, 0.0, -1.0])
    yaw, pitch, _ = expected
    assert np.sign(face_dir[0]) == np.sign(yaw) or yaw == 0
    assert np.sign(-face_dir[1]) == np.sign(pitch) or pitch == 0
    np.testing.assert_allclose(head_yaw_pitch_roll(rvec), expected, atol=1e-9)


def test_head_angles_recover_a_composed_rotation() -> None:
    # R = Ry(a) Rx(b) Rz(c) about the camera axes; yaw = -a, pitch = -b, roll = c
    a, b, c = 0.4, -0.25, 0.15
    rot = Rotation.from_euler("YXZ", [a, b, c])  # intrinsic: Ry(a) @ Rx(b) @ Rz(c)
    np.testing.assert_allclose(head_yaw_pitch_roll(rot.as_rotvec()), (-a, -b, c), atol=1e-9)


# ---------------------------------------------------------------------------------------------
# CSV


def test_csv_has_live_link_header_and_one_row_per_frame(tmp_path: Path) -> None:
    path = tmp_path / "take.csv"
    with CsvWriter(CsvConfig(path, fps=50)) as out:
        for k in range(N_FRAMES):
            out.send(make_frame(k))
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    assert header[:4] == ["Timecode", "BlendShapeCount", "EyeBlinkLeft", "EyeLookDownLeft"]
    assert len(header) == 2 + 61 + 2 and header[-11:] == [
        "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
        "RightEyeYaw", "RightEyePitch", "RightEyeRoll", "Confidence", "Modalities",
    ]  # fmt: skip
    # the app's own column order: JawRight before JawLeft, MouthRight before MouthLeft
    assert header.index("JawRight") < header.index("JawLeft")
    assert header.index("MouthRight") < header.index("MouthLeft")
    assert {h.lower() for h in header[2:54]} == {n.lower() for n in BLENDSHAPE_NAMES}
    assert len(body) == N_FRAMES
    col = {h.lower(): i for i, h in enumerate(header)}
    for k, row in enumerate(body):
        assert len(row) == len(header) and row[1] == "61"
        values = np.array([float(row[col[n.lower()]]) for n in BLENDSHAPE_NAMES], np.float32)
        np.testing.assert_array_equal(values, frame_values(k))
    assert body[0][0] == "00:00:00:00.000"
    assert body[51][0] == "00:00:01:01.000", "frame 51 at 50 fps: second 1, frame 1"


def test_csv_unwritable_path_is_our_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="cannot create the CSV") as err:
        CsvWriter(CsvConfig(blocker / "take.csv"))
    assert err.value.hint


# ---------------------------------------------------------------------------------------------
# Bad configuration


@pytest.mark.parametrize("port", [0, 70000, -1])
def test_invalid_port_is_our_error_with_a_hint(port: int) -> None:
    with pytest.raises(OutputError, match="not a UDP port") as err:
        VmcConfig(port=port)
    assert "1..65535" in (err.value.hint or "")
    with pytest.raises(OutputError):
        LiveLinkConfig(port=port)


def test_unresolvable_host_is_our_error_with_a_hint() -> None:
    # An empty label fails IDNA encoding before any lookup: no packet leaves the machine.
    with pytest.raises(OutputError, match="cannot resolve host") as err:
        VmcSender(VmcConfig(host="studio..invalid"))
    assert "127.0.0.1" in (err.value.hint or "")
    with pytest.raises(OutputError, match="cannot resolve host"):
        LiveLinkSender(LiveLinkConfig(host="studio..invalid"))


def test_sending_to_a_closed_port_neither_raises_nor_blocks() -> None:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nobody listens there now
    with LiveLinkSender(LiveLinkConfig(port=port)) as tx:
        t = time.perf_counter()
        for k in range(20):
            tx.send(make_frame(k))
        assert time.perf_counter() - t < 0.5
        assert tx.stats.frames == 20
        assert tx.stats.datagrams + tx.stats.errors + tx.stats.dropped == 20


def test_live_frame_clips_and_checks() -> None:
    f = LiveFrame(0, 0, np.full(52, 1.2), np.zeros(6))
    assert f.blendshapes.max() == 1.0 and not f.blendshapes.flags.writeable
    with pytest.raises(ValueError, match="52 finite"):
        LiveFrame(0, 0, np.zeros(51), np.zeros(6))
    with pytest.raises(ValueError, match="6 finite"):
        LiveFrame(0, 0, np.zeros(52), np.array([0, 0, 0, 0, 0, np.nan]))


# ---------------------------------------------------------------------------------------------
# Newer receivers: VMC state/time/head bone, Live Link timecode and eyes, MetaHuman Live Link


def _osc_messages(datagrams: list[bytes]) -> list:
    out = []
    for d in datagrams:
        out += list(osc_bundle.OscBundle(d))
    return out


def test_vmc_sends_tracking_state_time_and_the_head_bone() -> None:
    tx = VmcSender(VmcConfig())
    rvec = np.array([0.2, -0.1, 0.05])
    try:
        first = _osc_messages(
            tx.encode(LiveFrame(7_000_000_000, 1, np.zeros(52), [*rvec, 0, 0, 600]))
        )
        lost = _osc_messages(
            tx.encode(LiveFrame(7_250_000_000, 2, np.zeros(52), [*rvec, 0, 0, 600], video_ok=False))
        )
    finally:
        tx.close()
    by = {m.address: m.params for m in first}
    assert by["/VMC/Ext/OK"] == [1, 3, 0, 1], "loaded, calibrated, normal mode, tracking"
    assert {m.address: m.params for m in lost}["/VMC/Ext/OK"][3] == 0, "face lost: not tracking"
    assert by["/VMC/Ext/T"][0] == 0.0
    assert {m.address: m.params for m in lost}["/VMC/Ext/T"][0] == pytest.approx(0.25)
    name, *p_q = by["/VMC/Ext/Bone/Pos"]
    assert name == "Head"
    np.testing.assert_allclose(p_q[3:], Rotation.from_rotvec(rvec).as_quat(), atol=1e-6)
    np.testing.assert_allclose(p_q[3:], by["/VMC/Ext/Root/Pos"][4:], atol=0)


def test_live_link_timecode_is_the_time_of_day_on_the_rigs_clock() -> None:
    cfg = LiveLinkConfig(fps=60)
    tx = LiveLinkSender(cfg)
    try:
        now = time.monotonic_ns()
        a = decode_live_link(tx.encode(LiveFrame(now, 1, np.zeros(52), np.zeros(6))))
        b = decode_live_link(tx.encode(LiveFrame(now + 500_000_000, 2, np.zeros(52), np.zeros(6))))
    finally:
        tx.close()
    lt = time.localtime()
    seconds_today = lt.tm_hour * 3600 + lt.tm_min * 60 + lt.tm_sec
    got_s = (a["frame"] + a["sub"]) / 60
    assert abs(got_s - seconds_today) < 2.0 or abs(got_s - seconds_today) > 86_398
    assert (b["frame"] + b["sub"]) - (a["frame"] + a["sub"]) == pytest.approx(30, abs=1e-3)


def test_eye_angles_follow_the_eye_look_shapes() -> None:
    names = list(BLENDSHAPE_NAMES)
    w = np.zeros(52)
    w[names.index("eyeLookOutLeft")] = 1.0  # left eye toward the performer's left
    w[names.index("eyeLookInRight")] = 1.0  # right eye toward the performer's left too
    w[names.index("eyeLookUpLeft")] = 0.5
    w[names.index("eyeLookDownRight")] = 0.2
    ly, lp, lr, ry, rp, rr = eye_yaw_pitch_roll(w)
    assert ly == pytest.approx(np.radians(30)) and ry == pytest.approx(np.radians(30))
    assert lp == pytest.approx(0.5 * np.radians(25)) and rp == pytest.approx(-0.2 * np.radians(25))
    assert lr == rr == 0.0


def decode_metahuman(packet: bytes) -> dict:
    """Unreal 5.6's FLiveLinkFacePacket::Read, field by field (FArrayReader: little-endian)."""
    off = 0
    (version, n) = struct.unpack_from("<HH", packet, off)
    off += 4
    subject = packet[off : off + n].decode("utf-8")
    off += n
    frame, sub, num, den = struct.unpack_from("<ifii", packet, off)
    off += 16
    (count,) = struct.unpack_from("<H", packet, off)
    off += 2
    controls = struct.unpack_from(f"<{count}H", packet, off)
    off += 2 * count
    head = struct.unpack_from("<6f", packet, off)
    off += 24
    assert off == len(packet), "no trailing bytes"
    return dict(version=version, subject=subject, frame=frame, sub=sub, fps=(num, den),
                controls=np.array(controls) / 65535.0, head=np.array(head))  # fmt: skip


def test_metahuman_packets_decode_to_the_sent_values() -> None:
    from inference.outputs import MetaHumanLinkConfig, MetaHumanLinkSender

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    cfg = MetaHumanLinkConfig(
        port=rx.getsockname()[1], subject_id="sub-7f3a", fps=50, timecode="from_start"
    )
    try:
        with MetaHumanLinkSender(cfg) as tx:
            for k in range(10):
                tx.send(make_frame(k))
            packets = [decode_metahuman(rx.recv(4096)) for _ in range(10)]
    finally:
        rx.close()
    for k, p in enumerate(packets):
        assert p["version"] == 1 and p["subject"] == "sub-7f3a" and p["fps"] == (50, 1)
        assert p["frame"] + p["sub"] == pytest.approx(k, abs=1e-4)
        np.testing.assert_allclose(p["controls"], frame_values(k), atol=0.5 / 65535 + 1e-9)
        yaw, pitch, roll = np.degrees(head_yaw_pitch_roll(frame_pose(k)[:3]))
        np.testing.assert_allclose(p["head"][:3], [roll, pitch, yaw], atol=1e-4)
        # centimetres from the reference 600 mm in front of the camera
        np.testing.assert_allclose(p["head"][3:], [0.5 * k, -0.3, 2.0 + 0.1 * k], atol=1e-5)


def test_csv_and_jsonl_say_which_inputs_fed_each_frame(tmp_path: Path) -> None:
    import json

    from inference.outputs import JsonlConfig, JsonlWriter

    flags = [(True, True), (True, False), (False, True), (False, False)]
    frames = [
        LiveFrame(10**9 + k, k, frame_values(k), frame_pose(k), video_ok=v, audio_ok=a)
        for k, (v, a) in enumerate(flags)
    ]
    with (
        CsvWriter(CsvConfig(tmp_path / "t.csv")) as c,
        JsonlWriter(JsonlConfig(tmp_path / "t.jsonl")) as j,
    ):
        for f in frames:
            c.send(f)
            j.send(f)
    with open(tmp_path / "t.csv", newline="") as f:
        rows = list(csv.reader(f))
    lines = [json.loads(x) for x in (tmp_path / "t.jsonl").read_text().splitlines()]
    expected = [("both", 1.0), ("video", (21 + 15.5) / 52), ("audio", 15.5 / 52), ("none", 0.0)]
    for row, rec, (mod, conf) in zip(rows[1:], lines, expected, strict=True):
        assert row[-1] == mod and float(row[-2]) == pytest.approx(conf, abs=1e-4)
        assert rec["modalities"] == mod and rec["confidence"] == pytest.approx(conf)
    assert lines[0]["blendshapes"]["jawOpen"] == pytest.approx(float(frame_values(0)[17]))
    assert lines[2]["head_pose"] == pytest.approx(frame_pose(2).tolist())
