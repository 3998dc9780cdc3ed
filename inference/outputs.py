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
LIVE_LINK_CSV_HEADER: tuple[str, ...] = (
    "Timecode",
    "BlendShapeCount",
    *(_pascal(n) for n in _CSV_ORDER),
    *LIVE_LINK_EXTRA_CURVES,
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


def live_link_curves(frame: LiveFrame) -> npt.NDArray[np.float32]:
    """The 61 Live Link Face curves of a frame: 52 shapes, head yaw/pitch/roll (rad), and
    eye yaw/pitch/roll, sent as 0 (avrig predicts gaze only as the eyeLook shapes)."""
    out = np.zeros(LIVE_LINK_N_CURVES, dtype=np.float32)
    out[:N_BLENDSHAPES] = frame.blendshapes
    out[N_BLENDSHAPES : N_BLENDSHAPES + 3] = head_yaw_pitch_roll(frame.head_pose[:3])
    return out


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
    max_datagram_bytes: int = 65000

    def __post_init__(self) -> None:
        _check_port(self.port, "VMC")
        if not 512 <= self.max_datagram_bytes <= 65507:
            raise OutputError(
                f"max_datagram_bytes {self.max_datagram_bytes} is outside 512..65507.",
                hint="Use 1400 for Wi-Fi, the default otherwise.",
            )


class VmcSender(_UdpOutput):
    """Sends each frame as VMC: ``/VMC/Ext/Root/Pos`` ("root", p.x p.y p.z, q.x q.y q.z q.w)
    for the head, ``/VMC/Ext/Blend/Val`` (name, value) for each of the 52 ARKit names (VRM
    "perfect sync" names, case-sensitive), ``/VMC/Ext/Blend/Apply``, and ``/VMC/Ext/T``
    (seconds since the first frame), in one OSC bundle with an immediate time tag.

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
        f, s = "f", "s"
        messages: list[bytes] = []
        if self.config.send_root:
            (px, py, pz), (qx, qy, qz, qw) = vmc_root(frame.head_pose, self.config.reference_mm)
            messages.append(
                self._message(
                    "/VMC/Ext/Root/Pos",
                    ("root", s),
                    *((v, f) for v in (px, py, pz, qx, qy, qz, qw)),
                )
            )
        for name, value in zip(BLENDSHAPE_NAMES, frame.blendshapes.tolist(), strict=True):
            messages.append(self._message("/VMC/Ext/Blend/Val", (name, s), (value, f)))
        messages.append(self._message("/VMC/Ext/Blend/Apply"))
        messages.append(self._message("/VMC/Ext/T", ((frame.t_host_ns - self._t0_ns) / 1e9, f)))
        return _bundles(messages, self.config.max_datagram_bytes)

    def send(self, frame: LiveFrame) -> None:
        """Send one frame (never blocks; refused datagrams are counted in ``stats``)."""
        for datagram in self.encode(frame):
            self._send_datagram(datagram)
        self.stats.frames += 1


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
    default is 60). ``t0_host_ns`` is the host time of frame 0; None takes the first frame
    sent, so one output's frame numbers start at 0.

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

    def __post_init__(self) -> None:
        _check_port(self.port, "Live Link")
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
    """Sends each frame as one Live Link Face packet (version 6), the layout Epic's iOS app
    sends to Unreal's Live Link: all integers and floats big-endian.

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
        self._t0_ns = self.config.t0_host_ns

    def encode(self, frame: LiveFrame) -> bytes:
        """The frame's packet."""
        if self._t0_ns is None:
            self._t0_ns = frame.t_host_ns
        cfg = self.config
        number, sub = frame_time(frame.t_host_ns, self._t0_ns, cfg.fps, cfg.fps_denominator)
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
    then the 61 curves with the app's capitalised names, in the app's column order.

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
        self._file.write(f"{tc},{LIVE_LINK_N_CURVES},{row}\n")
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
