"""Live outputs: one frame of predictions out to VMC (OSC/UDP), Live Link Face (UDP) or CSV.

Every output is a small class with ``send(frame)`` and ``close()`` (and is a context manager);
``frame`` is a :class:`LiveFrame`, the one record the live pipeline makes per video frame.
Outputs never block the caller for long: the sockets are non-blocking, and a datagram the
kernel will not take is counted in ``stats``, not retried (a late face is worth nothing).
See ``docs/live_outputs.md`` for the wire layouts.

Coordinates. avrig's head pose is the head in the RGB camera's frame (x right, y down,
z forward, right-handed; axis-angle radians + millimetres; identity = looking straight into
the camera). VMC uses Unity's left-handed frame (x right, y up, z forward). We map the scene
as a Unity camera facing the avatar would see it, the avatar standing in for the performer:
``unity = -camera`` on all three axes (the performer's right is the avatar's right (+x),
up is +y, the performer's forward, toward the camera, is the avatar's forward +z). This map
has determinant -1, which is exactly the change of handedness, and conjugating a rotation
by ``-I`` leaves its matrix unchanged: the quaternion's four numbers are the same in both
frames. Positions are the head's displacement from a reference point (``reference_mm``,
a performer about 60 cm in front of the camera by default), in metres.
"""

from __future__ import annotations

import errno
import math
import socket
import struct
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from capture.errors import AvrigError
from fitting.arkit import BLENDSHAPE_NAMES, N_BLENDSHAPES

VMC_DEFAULT_PORT = 39539
LIVE_LINK_DEFAULT_PORT = 11111
LIVE_LINK_PACKET_VERSION = 6
# Live Link Face sends 61 curves: the 52 ARKit shapes (in BLENDSHAPE_NAMES' order), then
# head yaw/pitch/roll and each eye's yaw/pitch/roll.
LIVE_LINK_EXTRA_CURVES: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll",
    "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)  # fmt: skip
LIVE_LINK_N_CURVES = N_BLENDSHAPES + len(LIVE_LINK_EXTRA_CURVES)
assert LIVE_LINK_N_CURVES == 61


def _pascal(name: str) -> str:
    return name[0].upper() + name[1:]


# The column order of a CSV the Live Link Face app exports: its own quirk swaps jaw and
# mouth Left/Right against ARKit's enum order (JawRight before JawLeft, MouthRight before
# MouthLeft). Columns are matched by name, so every value lands under its own name.
_CSV_ORDER = list(BLENDSHAPE_NAMES)
for _a, _b in (("jawLeft", "jawRight"), ("mouthLeft", "mouthRight")):
    _i, _j = _CSV_ORDER.index(_a), _CSV_ORDER.index(_b)
    _CSV_ORDER[_i], _CSV_ORDER[_j] = _CSV_ORDER[_j], _CSV_ORDER[_i]
# avrig adds two columns after the app's 63 (receivers match columns by name): the frame's
# input coverage and which inputs fed it (LiveFrame.confidence, LiveFrame.modalities).
AVRIG_CSV_EXTRA: tuple[str, ...] = ("Confidence", "Modalities")
LIVE_LINK_CSV_HEADER: tuple[str, ...] = (
    "Timecode",
    "BlendShapeCount",
    *(_pascal(n) for n in _CSV_ORDER),
    *LIVE_LINK_EXTRA_CURVES,
    *AVRIG_CSV_EXTRA,
)
_CSV_INDEX = np.array([BLENDSHAPE_NAMES.index(n) for n in _CSV_ORDER])
del _a, _b, _i, _j


class OutputError(AvrigError):
    """A live output cannot start or has failed: a bad host or port, a port in use, a file."""


# ---------------------------------------------------------------------------------------------
# The frame record


@dataclass(frozen=True, eq=False)
class LiveFrame:
    """The live pipeline's result for one video frame.

    Attributes:
        t_host_ns: host monotonic time of the video frame (mid-exposure) it belongs to.
        seq: the video frame's device sequence number.
        blendshapes: (52,) ARKit coefficients in ``BLENDSHAPE_NAMES`` order, clipped to [0, 1].
        head_pose: (6,) rx ry rz (axis-angle, rad) tx ty tz (mm), head in the camera frame.
        video_ok: the face crop was valid (a face was tracked) for this frame.
        audio_ok: the audio window was complete for this frame.
        face_box: the crop box in pixels (x0, y0, x1, y1), or None when no face is tracked.
        added_latency_ns: avrig's own latency: from the last input's arrival on the host to
            this result (None when not measured).
        end_to_end_latency_ns: from the frame's mid-exposure to this result (None when not
            measured).

    ``modalities`` ("both", "audio", "video", "none") says which inputs fed the frame and
    ``confidence`` how much of the model's input the frame had (see :func:`input_coverage`).

    Raises:
        ValueError: arrays of the wrong shape or not finite.
    """

    t_host_ns: int
    seq: int
    blendshapes: npt.NDArray[np.float32]
    head_pose: npt.NDArray[np.float64]
    video_ok: bool = True
    audio_ok: bool = True
    face_box: tuple[float, float, float, float] | None = None
    added_latency_ns: int | None = None
    end_to_end_latency_ns: int | None = None

    def __post_init__(self) -> None:
        w = np.asarray(self.blendshapes, dtype=np.float32).reshape(-1)
        pose = np.asarray(self.head_pose, dtype=np.float64).reshape(-1)
        if w.shape != (N_BLENDSHAPES,) or not np.isfinite(w).all():
            raise ValueError(f"blendshapes must be 52 finite values, got shape {w.shape}")
        if pose.shape != (6,) or not np.isfinite(pose).all():
            raise ValueError(f"head_pose must be 6 finite values, got shape {pose.shape}")
        w = np.clip(w, 0.0, 1.0)
        w.setflags(write=False)
        pose = pose.copy()
        pose.setflags(write=False)
        object.__setattr__(self, "blendshapes", w)
        object.__setattr__(self, "head_pose", pose)
        if self.face_box is not None:
            object.__setattr__(self, "face_box", tuple(float(v) for v in self.face_box))

    @property
    def modalities(self) -> str:
        """Which inputs fed this frame: "both", "audio" (face lost), "video" (no audio in
        time) or "none"."""
        return modalities(self.video_ok, self.audio_ok)

    @property
    def confidence(self) -> float:
        """The frame's input coverage in [0, 1] (:func:`input_coverage`)."""
        return input_coverage(self.video_ok, self.audio_ok)


# The network's two kinds of control (docs/architecture.md): the 31 speech controls (x_av)
# take audio and video, the 21 others (x_v: eyes, brows, nose) video alone.
N_SPEECH_CONTROLS = 31
N_VIDEO_CONTROLS = N_BLENDSHAPES - N_SPEECH_CONTROLS


def modalities(video_ok: bool, audio_ok: bool) -> str:
    """ "both", "audio", "video" or "none": the inputs a frame had."""
    if video_ok and audio_ok:
        return "both"
    if audio_ok:
        return "audio"
    return "video" if video_ok else "none"


def input_coverage(video_ok: bool, audio_ok: bool) -> float:
    """The share of the model's per-control inputs that a frame had: each speech control
    counts its two inputs (audio, video), each video-only control its one, over all 52.

    Both present: 1.0; video only: (21 + 31/2) / 52 = 0.70 (the speech controls lose their
    audio); audio only: (31/2) / 52 = 0.30 (the eyes, brows and nose have no input and ease
    to neutral); neither: 0. It says how much of the input the frame had, not how right
    the prediction is: the network reports no uncertainty of its own.
    """
    speech = N_SPEECH_CONTROLS * (int(video_ok) + int(audio_ok)) / 2.0
    video = N_VIDEO_CONTROLS * int(video_ok)
    return (speech + video) / N_BLENDSHAPES


# ---------------------------------------------------------------------------------------------
# Pose conversions


def head_quaternion(rvec: npt.ArrayLike) -> tuple[float, float, float, float]:
    """Axis-angle (rad) -> unit quaternion (qx, qy, qz, qw), qw >= 0."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return (0.0, 0.0, 0.0, 1.0)
    s = math.sin(theta / 2.0) / theta
    return (float(r[0] * s), float(r[1] * s), float(r[2] * s), math.cos(theta / 2.0))


def vmc_root(
    head_pose: npt.ArrayLike, reference_mm: Sequence[float] = (0.0, 0.0, 600.0)
) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """The head pose as VMC's root: position (m, Unity axes) and quaternion (qx qy qz qw).

    Unity axes are the camera's negated (module docstring); the quaternion's numbers are
    unchanged by that map.
    """
    pose = np.asarray(head_pose, dtype=np.float64).reshape(6)
    d = -(pose[3:] - np.asarray(reference_mm, dtype=np.float64)) / 1000.0
    return (float(d[0]), float(d[1]), float(d[2])), head_quaternion(pose[:3])


def head_yaw_pitch_roll(rvec: npt.ArrayLike) -> tuple[float, float, float]:
    """Yaw, pitch, roll (rad) of a head rotation in the camera frame.

    The rotation is split as ``R = Ry(a) Rx(b) Rz(c)`` about the camera's axes (y down), and
    signed for the performer: yaw > 0 turns to their left (the face moves to image right),
    pitch > 0 looks up, roll > 0 tilts the crown toward their left shoulder.
    """
    from fitting.geometry import axis_angle_to_matrix

    m = axis_angle_to_matrix(np.asarray(rvec, dtype=np.float64).reshape(3))
    a = math.atan2(m[0, 2], m[2, 2])
    b = math.asin(max(-1.0, min(1.0, -m[1, 2])))
    c = math.atan2(m[1, 0], m[1, 1])
    return -a, -b, c


# How far an eye turns when its eyeLook coefficient is 1, radians. ARKit does not publish
# the angle at which eyeLookIn/Out/Up/Down saturate; these are the convention avrig sends
# (about the range of human gaze without turning the head), applied the same way in both
# directions so a receiver can undo them.
EYE_YAW_AT_FULL_RAD = math.radians(30.0)
EYE_PITCH_AT_FULL_RAD = math.radians(25.0)
_IX = {n: i for i, n in enumerate(BLENDSHAPE_NAMES)}


def eye_yaw_pitch_roll(blendshapes: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """(left yaw, pitch, roll, right yaw, pitch, roll), radians, from the eyeLook shapes.

    Signed as the head's angles (:func:`head_yaw_pitch_roll`): yaw > 0 looks toward the
    performer's left (the left eye's "out", the right eye's "in"), pitch > 0 looks up; roll
    is 0 (ARKit has no eye-roll shape).
    """
    w = np.asarray(blendshapes, dtype=np.float64).reshape(-1)

    def g(name: str) -> float:
        return float(w[_IX[name]])

    left_yaw = (g("eyeLookOutLeft") - g("eyeLookInLeft")) * EYE_YAW_AT_FULL_RAD
    right_yaw = (g("eyeLookInRight") - g("eyeLookOutRight")) * EYE_YAW_AT_FULL_RAD
    left_pitch = (g("eyeLookUpLeft") - g("eyeLookDownLeft")) * EYE_PITCH_AT_FULL_RAD
    right_pitch = (g("eyeLookUpRight") - g("eyeLookDownRight")) * EYE_PITCH_AT_FULL_RAD
    return np.array([left_yaw, left_pitch, 0.0, right_yaw, right_pitch, 0.0])


def live_link_curves(frame: LiveFrame) -> npt.NDArray[np.float32]:
    """The 61 Live Link Face curves of a frame: 52 shapes, head yaw/pitch/roll (rad), and
    each eye's yaw/pitch/roll (rad, from the eyeLook shapes: :func:`eye_yaw_pitch_roll`)."""
    out = np.zeros(LIVE_LINK_N_CURVES, dtype=np.float32)
    out[:N_BLENDSHAPES] = frame.blendshapes
    out[N_BLENDSHAPES : N_BLENDSHAPES + 3] = head_yaw_pitch_roll(frame.head_pose[:3])
    out[N_BLENDSHAPES + 3 :] = eye_yaw_pitch_roll(frame.blendshapes)
    return out


# ---------------------------------------------------------------------------------------------
# Timecode from the rig's clock


def wall_offset_ns() -> int:
    """Local wall-clock time minus host monotonic time, ns, measured now: the map from
    the rig's clock to time of day (what a timecode counts from), local time as the Live
    Link Face app's timecode is."""
    import time

    mono = time.monotonic_ns()
    wall = time.time_ns()
    utc_offset_s = time.localtime(wall // 1_000_000_000).tm_gmtoff
    return wall + utc_offset_s * 1_000_000_000 - mono


def time_of_day_ns(t_host_ns: int, offset_ns: int) -> int:
    """Nanoseconds since local midnight of host time ``t_host_ns`` (see :func:`wall_offset_ns`)."""
    return (t_host_ns + offset_ns) % (86_400 * 1_000_000_000)


# ---------------------------------------------------------------------------------------------
# Shared UDP plumbing


def _check_port(port: int, what: str) -> None:
    if not isinstance(port, int) or not 1 <= port <= 65535:
        raise OutputError(
            f"{what} port {port!r} is not a UDP port number.", hint="Use a port in 1..65535."
        )


def _resolve_udp(host: str, port: int, what: str) -> tuple[socket.socket, Any]:
    """An unconnected non-blocking UDP socket and the resolved address of (host, port).

    Raises:
        OutputError: the host does not resolve, or no socket can be made.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise OutputError(
            f"{what}: cannot resolve host {host!r} ({exc}).",
            hint="Give an IP address or a host name this machine can resolve (127.0.0.1 for "
            "a receiver on this machine).",
        ) from None
    family, _, _, _, addr = infos[0]
    try:
        sock = socket.socket(family, socket.SOCK_DGRAM)
    except OSError as exc:
        raise OutputError(f"{what}: cannot open a UDP socket ({exc}).") from exc
    sock.setblocking(False)
    return sock, addr


@dataclass
class OutputStats:
    """Counts of one output: frames and datagrams sent, datagrams the kernel refused."""

    frames: int = 0
    datagrams: int = 0
    bytes: int = 0
    dropped: int = 0
    errors: int = 0
    last_error: str | None = None


class _UdpOutput:
    _what = "UDP output"

    def __init__(self, host: str, port: int) -> None:
        self.stats = OutputStats()
        self._sock, self._addr = _resolve_udp(host, port, self._what)

    def _send_datagram(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self._addr)
        except BlockingIOError:
            self.stats.dropped += 1  # the socket buffer is full: drop, never wait
            return
        except OSError as exc:
            # A receiver that went away (ICMP unreachable) or a network that is down must not
            # stop the live pipeline: count it and carry on.
            if exc.errno == errno.EMSGSIZE:
                raise OutputError(
                    f"{self._what}: a {len(data)}-byte datagram is too large to send.",
                    hint="Lower max_datagram_bytes.",
                ) from exc
            self.stats.errors += 1
            self.stats.last_error = str(exc)
            return
        self.stats.datagrams += 1
        self.stats.bytes += len(data)

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# VMC protocol (OSC over UDP)


@dataclass(frozen=True)
class VmcConfig:
    """Where and how to send VMC.

    ``max_datagram_bytes``: one frame goes out as one OSC bundle (about 3 kB: the receiver
    applies the 52 values together at ``/VMC/Ext/Blend/Apply``). Over loopback or wired
    LAN that is one datagram (IP fragments it). On a lossy link set it to about 1400: the
    frame is then split into several bundles that each fit one Ethernet frame, with Apply
    in the last one.

    Raises:
        OutputError: a port outside 1..65535 or a datagram limit below 512 bytes.
    """

    host: str = "127.0.0.1"
    port: int = VMC_DEFAULT_PORT
    reference_mm: tuple[float, float, float] = (0.0, 0.0, 600.0)
    send_root: bool = True
    send_head_bone: bool = True
    max_datagram_bytes: int = 65000

    def __post_init__(self) -> None:
        _check_port(self.port, "VMC")
        if not 512 <= self.max_datagram_bytes <= 65507:
            raise OutputError(
                f"max_datagram_bytes {self.max_datagram_bytes} is outside 512..65507.",
                hint="Use 1400 for Wi-Fi, the default otherwise.",
            )


class VmcSender(_UdpOutput):
    """Sends each frame as VMC, in one OSC bundle with an immediate time tag:

    * ``/VMC/Ext/OK`` (int loaded 1, int calibration state 3 "calibrated", int calibration
      mode 0 "normal", int tracking status: 1 while the face is tracked, 0 when lost);
    * ``/VMC/Ext/T`` (float seconds since the first frame, on the rig's clock);
    * ``/VMC/Ext/Root/Pos`` ("root", p.x p.y p.z, q.x q.y q.z q.w) for the head;
    * ``/VMC/Ext/Bone/Pos`` ("Head", 0 0 0, q.x q.y q.z q.w): the head's rotation on the
      humanoid Head bone (its local position left at 0: avrig knows no skeleton);
    * ``/VMC/Ext/Blend/Val`` (name, value) for each of the 52 ARKit names (VRM "perfect
      sync" names, case-sensitive), then ``/VMC/Ext/Blend/Apply``.

    Raises:
        OutputError: the host does not resolve.
    """

    _what = "VMC"

    def __init__(self, config: VmcConfig | None = None) -> None:
        self.config = config if config is not None else VmcConfig()
        super().__init__(self.config.host, self.config.port)
        from pythonosc import osc_message_builder

        self._osc = osc_message_builder
        self._t0_ns: int | None = None

    def _message(self, address: str, *args: tuple[Any, str]) -> bytes:
        b = self._osc.OscMessageBuilder(address=address)
        for value, kind in args:
            b.add_arg(value, kind)
        return bytes(b.build().dgram)

    def encode(self, frame: LiveFrame) -> list[bytes]:
        """The frame's datagrams (OSC bundles), in sending order."""
        if self._t0_ns is None:
            self._t0_ns = frame.t_host_ns
        f, s, i = "f", "s", "i"
        messages: list[bytes] = [
            self._message("/VMC/Ext/OK", (1, i), (3, i), (0, i), (int(frame.video_ok), i)),
            self._message("/VMC/Ext/T", ((frame.t_host_ns - self._t0_ns) / 1e9, f)),
        ]
        (px, py, pz), (qx, qy, qz, qw) = vmc_root(frame.head_pose, self.config.reference_mm)
        if self.config.send_root:
            messages.append(
                self._message(
                    "/VMC/Ext/Root/Pos",
                    ("root", s),
                    *((v, f) for v in (px, py, pz, qx, qy, qz, qw)),
                )
            )
        if self.config.send_head_bone:
            messages.append(
                self._message(
                    "/VMC/Ext/Bone/Pos",
                    ("Head", s),
                    *((v, f) for v in (0.0, 0.0, 0.0, qx, qy, qz, qw)),
                )
            )
        values = np.asarray(frame.blendshapes, dtype=">f4").tobytes()
        messages += [p + values[4 * k : 4 * k + 4] for k, p in enumerate(_BLEND_VAL_PREFIXES)]
        messages.append(_BLEND_APPLY)
        return _bundles(messages, self.config.max_datagram_bytes)

    def send(self, frame: LiveFrame) -> None:
        """Send one frame (never blocks; refused datagrams are counted in ``stats``)."""
        for datagram in self.encode(frame):
            self._send_datagram(datagram)
        self.stats.frames += 1


def _osc_string(text: str) -> bytes:
    """An OSC string: its UTF-8 bytes, NUL-terminated, padded with NULs to a multiple of 4."""
    raw = text.encode()
    return raw + b"\0" * (4 - len(raw) % 4)


# The 52 ``/VMC/Ext/Blend/Val`` messages of a frame differ only by their float: each is its
# address, type tags ",sf" and name (built once here) followed by the big-endian float32, so
# a frame's blendshapes encode in one array conversion instead of 52 OSC message builds
# (they were a sixth of the live worker's time spent sending; byte-for-byte the same as
# pythonosc's, tested).
_BLEND_VAL_PREFIXES = tuple(
    _osc_string("/VMC/Ext/Blend/Val") + _osc_string(",sf") + _osc_string(n)
    for n in BLENDSHAPE_NAMES
)
_BLEND_APPLY = _osc_string("/VMC/Ext/Blend/Apply") + _osc_string(",")

# OSC bundle: "#bundle\0", 8-byte time tag (1 = immediately), then (int32 size, element)*.
_BUNDLE_HEAD = b"#bundle\0" + (1).to_bytes(8, "big")


def _bundles(messages: list[bytes], max_bytes: int) -> list[bytes]:
    out: list[bytes] = []
    current = bytearray(_BUNDLE_HEAD)
    for m in messages:
        element = len(m).to_bytes(4, "big") + m
        if len(current) + len(element) > max_bytes and len(current) > len(_BUNDLE_HEAD):
            out.append(bytes(current))
            current = bytearray(_BUNDLE_HEAD)
        current += element
    out.append(bytes(current))
    return out


# ---------------------------------------------------------------------------------------------
# Live Link Face (UDP)


@dataclass(frozen=True)
class LiveLinkConfig:
    """Where to send Live Link Face packets, and as whom.

    ``fps``/``fps_denominator`` is the frame rate the frame time is counted in (the app's
    default is 60). ``timecode``: "time_of_day" (default) counts frames since local
    midnight on the rig's clock (host monotonic mapped to wall time once, at start), the
    timecode the app sends and Take Recorder lines up; "from_start" counts from
    ``t0_host_ns`` (None: the first frame sent).

    Raises:
        OutputError: a bad port, frame rate, or a name that does not fit the packet.
    """

    host: str = "127.0.0.1"
    port: int = LIVE_LINK_DEFAULT_PORT
    subject_name: str = "avrig"
    device_id: str = field(default_factory=lambda: str(uuid.uuid4()))
    fps: int = 60
    fps_denominator: int = 1
    t0_host_ns: int | None = None
    timecode: str = "time_of_day"

    def __post_init__(self) -> None:
        _check_port(self.port, "Live Link")
        if self.timecode not in ("time_of_day", "from_start"):
            raise OutputError(
                f"unknown timecode {self.timecode!r}.", hint="Use time_of_day or from_start."
            )
        if not (0 < self.fps <= 1000 and 0 < self.fps_denominator <= 1000):
            raise OutputError(
                f"frame rate {self.fps}/{self.fps_denominator} is not a positive rate.",
                hint="Use the camera's rate, e.g. fps=60, fps_denominator=1.",
            )
        for what, text in (("subject name", self.subject_name), ("device id", self.device_id)):
            if not text or len(text.encode("utf-8")) > 255:
                raise OutputError(
                    f"the Live Link {what} must be 1..255 bytes of UTF-8, got {text!r}.",
                    hint="Pick a short name, e.g. 'avrig'.",
                )


def frame_time(t_host_ns: int, t0_ns: int, fps: int, denominator: int) -> tuple[int, float]:
    """Frame number and sub-frame fraction of ``t_host_ns`` counted from ``t0_ns`` at
    ``fps / denominator`` frames per second (exact integer arithmetic for the frame)."""
    num = (t_host_ns - t0_ns) * fps
    den = denominator * 1_000_000_000
    frame = num // den
    return int(frame), (num - frame * den) / den


class LiveLinkSender(_UdpOutput):
    """Sends each frame as one legacy Live Link Face packet (version 6, the ARKit layout
    Epic's iOS app sends to Unreal's "LiveLinkFace" ARKit source): big-endian throughout.

    ``uint8 version`` ``int32 len`` + device id (UTF-8) ``int32 len`` + subject name (UTF-8)
    ``int32 frame number`` ``float32 sub-frame`` ``int32 fps numerator`` ``int32 fps
    denominator`` ``uint8 curve count (61)`` ``61 x float32`` (52 shapes, head yaw pitch roll,
    left eye yaw pitch roll, right eye yaw pitch roll).

    Raises:
        OutputError: the host does not resolve.
    """

    _what = "Live Link"

    def __init__(self, config: LiveLinkConfig | None = None) -> None:
        self.config = config if config is not None else LiveLinkConfig()
        super().__init__(self.config.host, self.config.port)
        dev = self.config.device_id.encode("utf-8")
        name = self.config.subject_name.encode("utf-8")
        self._prefix = (
            bytes([LIVE_LINK_PACKET_VERSION])
            + len(dev).to_bytes(4, "big")
            + dev
            + len(name).to_bytes(4, "big")
            + name
        )
        self._clock = _FrameClock(self.config)

    def encode(self, frame: LiveFrame) -> bytes:
        """The frame's packet."""
        cfg = self.config
        number, sub = self._clock.frame_time(frame.t_host_ns)
        return (
            self._prefix
            + struct.pack(">ifii", number, sub, cfg.fps, cfg.fps_denominator)
            + bytes([LIVE_LINK_N_CURVES])
            + live_link_curves(frame).astype(">f4").tobytes()
        )

    def send(self, frame: LiveFrame) -> None:
        """Send one frame (never blocks; refused datagrams are counted in ``stats``)."""
        self._send_datagram(self.encode(frame))
        self.stats.frames += 1


class _FrameClock:
    """Frame number and sub-frame of a host time, as a Live Link config asks (timecode)."""

    def __init__(self, cfg: LiveLinkConfig | MetaHumanLinkConfig) -> None:
        self.cfg = cfg
        self._t0_ns = cfg.t0_host_ns
        self._offset_ns = wall_offset_ns() if cfg.timecode == "time_of_day" else None

    def frame_time(self, t_host_ns: int) -> tuple[int, float]:
        cfg = self.cfg
        if self._offset_ns is not None:
            t = time_of_day_ns(t_host_ns, self._offset_ns)
            return frame_time(t, 0, cfg.fps, cfg.fps_denominator)
        if self._t0_ns is None:
            self._t0_ns = t_host_ns
        return frame_time(t_host_ns, self._t0_ns, cfg.fps, cfg.fps_denominator)


# ---------------------------------------------------------------------------------------------
# MetaHuman Live Link (Unreal 5.6+): the LiveLinkFaceSource UDP packet

METAHUMAN_PACKET_VERSION = 1
METAHUMAN_CONTROL_SCALE = 65535  # the receiver divides each uint16 by UINT16_MAX


@dataclass(frozen=True)
class MetaHumanLinkConfig:
    """Where to send MetaHuman Live Link packets (Unreal 5.6's ``LiveLinkFaceSource``).

    ``subject_id`` must be the id the receiver selected for this subject and ``port`` the
    UDP port it listens on: Unreal 5.6 learns both, and the control names, over the Live
    Link Face control session (a TCP connection it opens to the app), which
    :mod:`inference.metahuman_control` serves. ``control_names`` are the controls in
    packet order (default: the 52 ARKit names). Timecode as :class:`LiveLinkConfig`.

    ``wait_for_control``: send nothing until a control session asks for the stream
    (:meth:`MetaHumanLinkSender.stream_to`); ``host`` then only picks the address family
    (IPv4 by default) and ``port`` is a placeholder.

    Raises:
        OutputError: a bad port, frame rate, or an id that does not fit the packet.
    """

    host: str = "127.0.0.1"
    port: int = LIVE_LINK_DEFAULT_PORT
    subject_id: str = "avrig"
    control_names: tuple[str, ...] = BLENDSHAPE_NAMES
    fps: int = 60
    fps_denominator: int = 1
    t0_host_ns: int | None = None
    timecode: str = "time_of_day"
    version: int = METAHUMAN_PACKET_VERSION
    wait_for_control: bool = False

    def __post_init__(self) -> None:
        _check_port(self.port, "MetaHuman Live Link")
        if not (0 < self.fps <= 1000 and 0 < self.fps_denominator <= 1000):
            raise OutputError(
                f"frame rate {self.fps}/{self.fps_denominator} is not a positive rate.",
                hint="Use the camera's rate, e.g. fps=60, fps_denominator=1.",
            )
        if not self.subject_id or len(self.subject_id.encode("utf-8")) > 65535:
            raise OutputError(
                "the subject id must be 1..65535 bytes of UTF-8.", hint="Use 'avrig'."
            )
        if set(self.control_names) - set(BLENDSHAPE_NAMES):
            raise OutputError(
                "control_names holds names that are not ARKit blendshapes.",
                hint="Use names from fitting.arkit.BLENDSHAPE_NAMES.",
            )
        if self.timecode not in ("time_of_day", "from_start"):
            raise OutputError(
                f"unknown timecode {self.timecode!r}.", hint="Use time_of_day or from_start."
            )


def metahuman_head_pose(
    head_pose: npt.ArrayLike, reference_mm: Sequence[float] = (0.0, 0.0, 600.0)
) -> tuple[float, ...]:
    """The packet's 6 head values: roll, pitch, yaw (degrees), x, y, z (centimetres, the
    head's displacement from ``reference_mm`` in the camera frame). The receiver does not
    state units; these are Unreal's own (degrees, cm)."""
    pose = np.asarray(head_pose, dtype=np.float64).reshape(6)
    yaw, pitch, roll = head_yaw_pitch_roll(pose[:3])
    d_cm = (pose[3:] - np.asarray(reference_mm, dtype=np.float64)) / 10.0
    return (math.degrees(roll), math.degrees(pitch), math.degrees(yaw), *map(float, d_cm))


class MetaHumanLinkSender(_UdpOutput):
    """Sends each frame as one MetaHuman Live Link packet, the layout Unreal 5.6's
    ``FLiveLinkFacePacket::Read`` takes (little-endian: ``FArrayReader`` without byte
    swapping):

    ``uint16 version`` ``uint16 len`` + subject id (UTF-8) ``int32 frame number`` ``float32
    sub-frame`` ``int32 fps numerator`` ``int32 fps denominator`` ``uint16 control count``
    ``count x uint16`` (value x 65535, rounded) ``6 x float32`` head roll pitch yaw x y z.

    The destination can change while frames go out: a control session's thread calls
    :meth:`stream_to` and :meth:`stop_streaming`; each swaps one attribute, which ``send``
    reads once (at worst one more packet goes to the previous receiver). Frames while no
    receiver asked are counted in ``held``, not sent.

    Raises:
        OutputError: the host does not resolve.
    """

    _what = "MetaHuman Live Link"

    def __init__(self, config: MetaHumanLinkConfig | None = None) -> None:
        self.config = config if config is not None else MetaHumanLinkConfig()
        super().__init__(self.config.host, self.config.port)
        sid = self.config.subject_id.encode("utf-8")
        self._prefix = struct.pack("<HH", self.config.version, len(sid)) + sid
        self._index = np.array([_IX[n] for n in self.config.control_names], dtype=np.int64)
        self._clock = _FrameClock(self.config)
        self._streaming = not self.config.wait_for_control
        self.held = 0

    @property
    def destination(self) -> tuple[str, int] | None:
        """Where packets go now (host, port), or None while no receiver asked."""
        return (str(self._addr[0]), int(self._addr[1])) if self._streaming else None

    def stream_to(self, host: str, port: int) -> None:
        """Send the packets to ``host:port`` from the next frame on.

        Raises:
            OutputError: a bad port, or a host that does not resolve in the socket's
                address family.
        """
        _check_port(port, self._what)
        try:
            infos = socket.getaddrinfo(host, port, self._sock.family, socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as exc:
            raise OutputError(
                f"{self._what}: cannot send to {host!r} ({exc}).",
                hint="The receiver's address must be of the sender's family (IPv4 by default).",
            ) from None
        self._addr = infos[0][4]  # before the flag: a send that sees the flag sees the address
        self._streaming = True

    def stop_streaming(self) -> None:
        """Send nothing until the next :meth:`stream_to`."""
        self._streaming = False

    def encode(self, frame: LiveFrame) -> bytes:
        """The frame's packet."""
        cfg = self.config
        number, sub = self._clock.frame_time(frame.t_host_ns)
        values = np.rint(
            frame.blendshapes[self._index].astype(np.float64) * METAHUMAN_CONTROL_SCALE
        )
        return (
            self._prefix
            + struct.pack("<ifiiH", number, sub, cfg.fps, cfg.fps_denominator, len(values))
            + values.astype("<u2").tobytes()
            + struct.pack("<6f", *metahuman_head_pose(frame.head_pose))
        )

    def send(self, frame: LiveFrame) -> None:
        """Send one frame (never blocks; refused datagrams are counted in ``stats``, frames
        while no receiver asked in ``held``)."""
        if not self._streaming:
            self.held += 1
            return
        self._send_datagram(self.encode(frame))
        self.stats.frames += 1


# ---------------------------------------------------------------------------------------------
# CSV in Live Link Face's layout


def live_link_timecode(t_ns: int, fps: int, denominator: int = 1) -> str:
    """``HH:MM:SS:FF.mmm`` of a time ``t_ns`` >= 0: frames FF within the second at
    ``fps/denominator``, and the sub-frame fraction in thousandths after the dot."""
    whole_s, rem_ns = divmod(int(t_ns), 1_000_000_000)
    ff, sub = frame_time(rem_ns, 0, fps, denominator)
    h, rest = divmod(whole_s, 3600)
    m, s = divmod(rest, 60)
    return f"{h:02d}:{m:02d}:{s:02d}:{ff:02d}.{min(int(sub * 1000), 999):03d}"


@dataclass(frozen=True)
class CsvConfig:
    """Where to write the CSV and the frame rate of its timecode (the app's default: 60).

    ``t0_host_ns`` is the host time of timecode 00:00:00:00; None takes the first frame.

    Raises:
        OutputError: a frame rate that is not positive.
    """

    path: Path
    fps: int = 60
    fps_denominator: int = 1
    t0_host_ns: int | None = None
    flush_every_frames: int = 30

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))
        if not (0 < self.fps <= 1000 and 0 < self.fps_denominator <= 1000):
            raise OutputError(
                f"frame rate {self.fps}/{self.fps_denominator} is not a positive rate.",
                hint="Use the camera's rate, e.g. fps=60.",
            )
        if self.flush_every_frames < 1:
            raise OutputError("flush_every_frames must be at least 1.", hint="Use 30.")


class CsvWriter:
    """Writes frames as rows of a Live Link Face CSV: header ``Timecode,BlendShapeCount,``
    then the 61 curves with the app's capitalised names, in the app's column order, then
    avrig's ``Confidence`` (input coverage, 0-1) and ``Modalities`` (both/audio/video/none).

    Raises:
        OutputError: the file cannot be created.
    """

    def __init__(self, config: CsvConfig) -> None:
        self.config = config
        self.stats = OutputStats()
        try:
            config.path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[str] = open(config.path, "w", encoding="utf-8", newline="")
        except OSError as exc:
            raise OutputError(
                f"cannot create the CSV {config.path} ({exc.strerror}).",
                hint="Choose a writable path.",
            ) from None
        self._file.write(",".join(LIVE_LINK_CSV_HEADER) + "\n")
        self._t0_ns = config.t0_host_ns

    def send(self, frame: LiveFrame) -> None:
        """Append one row (flushed every ``flush_every_frames`` rows and on close)."""
        if self._t0_ns is None:
            self._t0_ns = frame.t_host_ns
        cfg = self.config
        tc = live_link_timecode(max(0, frame.t_host_ns - self._t0_ns), cfg.fps, cfg.fps_denominator)
        curves = live_link_curves(frame)
        values = np.concatenate([curves[_CSV_INDEX], curves[N_BLENDSHAPES:]])
        # 9 significant digits round-trip a float32 exactly.
        row = ",".join(format(float(v), ".9g") for v in values)
        extra = f"{frame.confidence:.4f},{frame.modalities}"
        self._file.write(f"{tc},{LIVE_LINK_N_CURVES},{row},{extra}\n")
        self.stats.frames += 1
        if self.stats.frames % cfg.flush_every_frames == 0:
            self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> CsvWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# JSON lines


@dataclass(frozen=True)
class JsonlConfig:
    """Where to write one JSON object per frame (``flush_every_frames`` as the CSV)."""

    path: Path
    flush_every_frames: int = 30

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))
        if self.flush_every_frames < 1:
            raise OutputError("flush_every_frames must be at least 1.", hint="Use 30.")


def frame_record(frame: LiveFrame) -> dict[str, Any]:
    """A frame as plain JSON types: ``t_host_ns``, ``seq``, ``blendshapes`` (name -> value),
    ``head_pose`` (rx ry rz rad, tx ty tz mm), ``video_ok``, ``audio_ok``, ``modalities``,
    ``confidence``, ``face_box`` and the latencies (ns, or null)."""
    return {
        "t_host_ns": int(frame.t_host_ns),
        "seq": int(frame.seq),
        "blendshapes": dict(
            zip(BLENDSHAPE_NAMES, (float(v) for v in frame.blendshapes), strict=True)
        ),
        "head_pose": [float(v) for v in frame.head_pose],
        "video_ok": bool(frame.video_ok),
        "audio_ok": bool(frame.audio_ok),
        "modalities": frame.modalities,
        "confidence": round(frame.confidence, 6),
        "face_box": None if frame.face_box is None else list(frame.face_box),
        "added_latency_ns": frame.added_latency_ns,
        "end_to_end_latency_ns": frame.end_to_end_latency_ns,
    }


class JsonlWriter:
    """Writes each frame as one line of JSON (:func:`frame_record`).

    Raises:
        OutputError: the file cannot be created.
    """

    def __init__(self, config: JsonlConfig) -> None:
        import json

        self._json = json
        self.config = config
        self.stats = OutputStats()
        try:
            config.path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[str] = open(config.path, "w", encoding="utf-8")
        except OSError as exc:
            raise OutputError(
                f"cannot create {config.path} ({exc.strerror}).", hint="Choose a writable path."
            ) from None

    def send(self, frame: LiveFrame) -> None:
        self._file.write(self._json.dumps(frame_record(frame)) + "\n")
        self.stats.frames += 1
        if self.stats.frames % self.config.flush_every_frames == 0:
            self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
