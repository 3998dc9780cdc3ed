"""What the OAK driver decides from what a device reports, and the errors it raises.

No hardware: the inputs are real depthai values (``dai.UsbSpeed``, ``dai.CalibrationHandler``,
depthai's exception classes and messages). The one test that lets depthai search for a device
runs in a private network namespace (``unshare -n``), so its discovery broadcast reaches no one.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
dai = pytest.importorskip("depthai")

from capture.errors import (  # noqa: E402
    AvrigError,
    ConfigError,
    DeviceBusy,
    DeviceDisconnected,
    DeviceNotFound,
    DevicePermissionDenied,
    DeviceTimeout,
    MissingBackend,
    ModeMismatch,
    UsbLinkTooSlow,
)
from capture.messages import CameraMode  # noqa: E402
from capture.oak import (  # noqa: E402
    STEREO_PRESETS,
    USB2_BUDGET_MBYTES_S,
    OakCamera,
    OakConfig,
    calibration_from_handler,
    check_mode,
    check_usb_link,
    link_demand_mbytes_s,
    require_depthai,
    translate_error,
)

REPO = Path(__file__).resolve().parents[2]
NOT_FOUND = (
    "No OAK found (USB vendor 03e7). Check the cable and udev rules, then run `avrig devices`."
)


# -- error translation ----------------------------------------------------------------------


def closed_queue_exception() -> BaseException:
    """The exception depthai raises from a queue whose device went away."""
    q = dai.MessageQueue("rgb", 4, False)
    q.close()
    try:
        q.get()
    except Exception as e:  # depthai's MessageQueue.QueueException
        return e
    raise AssertionError("a closed queue returned a message")


@pytest.mark.parametrize(
    ("exc", "kwargs", "expected", "says"),
    [
        (RuntimeError("No available devices"), {}, DeviceNotFound, "udev rules"),
        (
            RuntimeError("Cannot find any device with given deviceInfo"),
            {"device_id": "1844301041C7D90F00"},
            DeviceNotFound,
            "1844301041C7D90F00",
        ),
        (
            RuntimeError("Failed to find device (ma2480), error message: X_LINK_DEVICE_NOT_FOUND"),
            {},
            DeviceNotFound,
            "avrig devices",
        ),
        (
            RuntimeError(
                "Insufficient permissions to communicate with X_LINK_UNBOOTED device with name "
                '"1.3". Make sure udev rules are set'
            ),
            {},
            DevicePermissionDenied,
            "80-movidius.rules",
        ),
        (
            RuntimeError(
                "Failed to connect to device, error message: X_LINK_DEVICE_ALREADY_IN_USE"
            ),
            {},
            DeviceBusy,
            "Close the other program",
        ),
        (RuntimeError("Failed to boot device: X_LINK_TIMEOUT"), {}, DeviceTimeout, "Replug"),
        (
            dai.XLinkReadError(
                "Communication exception - possible device error/misconfiguration. Original "
                "message 'Couldn't read data from stream: 'rgb' (X_LINK_ERROR)'"
            ),
            {"streaming": True},
            DeviceDisconnected,
            "USB3 cable",
        ),
        (closed_queue_exception(), {"streaming": True}, DeviceDisconnected, "open the camera"),
        (
            RuntimeError("something new in depthai 3.13"),
            {"streaming": True},
            DeviceDisconnected,
            "",
        ),
    ],
)
def test_depthai_errors_become_ours_and_say_what_to_do(exc, kwargs, expected, says) -> None:
    err = translate_error(exc, **kwargs)
    assert type(err) is expected
    assert err.hint, "every error says what to do next"
    assert says in str(err)
    if expected is not DeviceNotFound:
        assert str(exc) in str(err)  # depthai's own words stay in the message


def test_not_found_message_is_the_documented_one() -> None:
    assert str(translate_error(RuntimeError("No available devices"))) == NOT_FOUND


def test_not_found_while_streaming_means_disconnected() -> None:
    err = translate_error(RuntimeError("X_LINK_DEVICE_NOT_FOUND"), streaming=True)
    assert isinstance(err, DeviceDisconnected)


def test_unknown_error_while_opening_is_still_ours_with_a_hint() -> None:
    err = translate_error(RuntimeError("Unexpected thing"))
    assert type(err) is AvrigError and "Unexpected thing" in str(err) and err.hint


def test_missing_depthai_says_how_to_install(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "depthai", None)  # makes `import depthai` fail
    with pytest.raises(MissingBackend) as info:
        require_depthai()
    assert info.value.package == "depthai" and info.value.hint == "pip install depthai"


def test_importing_the_driver_neither_imports_depthai_nor_enables_telemetry() -> None:
    code = textwrap.dedent(
        """
        import os, sys
        import capture.oak as oak
        print("RESULT", "depthai" in sys.modules)
        oak.require_depthai()
        print("RESULT", os.environ["DEPTHAI_TELEMETRY"], "depthai" in sys.modules)
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "DEPTHAI_TELEMETRY"}
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60
    )
    assert r.returncode == 0, r.stderr
    results = [line.split()[1:] for line in r.stdout.splitlines() if line.startswith("RESULT")]
    assert results == [["False"], ["0", "True"]]


# -- USB link ---------------------------------------------------------------------------------


def test_usb3_carries_the_default_mode() -> None:
    cfg = OakConfig(live_frames=True)
    assert check_usb_link(dai.UsbSpeed.SUPER, cfg) is cfg
    assert check_usb_link(dai.UsbSpeed.SUPER_PLUS, cfg) is cfg
    assert check_usb_link(dai.UsbSpeed.UNKNOWN, cfg) is cfg  # PoE: no USB link to judge


def test_usb2_refuses_60fps_720p_plus_depth_and_says_what_to_do() -> None:
    cfg = OakConfig()
    assert sum(link_demand_mbytes_s(cfg).values()) > USB2_BUDGET_MBYTES_S
    with pytest.raises(UsbLinkTooSlow) as info:
        check_usb_link(dai.UsbSpeed.HIGH, cfg)
    msg = str(info.value)
    assert "USB2" in msg and "1280x720 at 60 fps" in msg and "640x400 at 30 fps" in msg
    assert "USB3" in info.value.hint and "allow_usb2" in info.value.hint


def test_usb2_with_allow_usb2_degrades_to_a_mode_that_fits() -> None:
    cfg = OakConfig(live_frames=True, allow_usb2=True)
    degraded = check_usb_link(dai.UsbSpeed.HIGH, cfg)
    assert degraded.rgb_fps == 30.0 and not degraded.live_frames and degraded.record_jpeg
    assert (degraded.rgb_width, degraded.depth_fps) == (1280, 30.0)  # only what had to change
    assert sum(link_demand_mbytes_s(degraded).values()) <= USB2_BUDGET_MBYTES_S


def test_usb2_carries_a_mode_that_fits_as_it_is() -> None:
    small = OakConfig(rgb_width=640, rgb_height=360, rgb_fps=30.0)
    assert check_usb_link(dai.UsbSpeed.HIGH, small) is small


def test_usb1_carries_nothing_even_when_usb2_is_allowed() -> None:
    with pytest.raises(UsbLinkTooSlow, match="USB 1"):
        check_usb_link(dai.UsbSpeed.FULL, OakConfig(allow_usb2=True))


# -- mode check, calibration, config -------------------------------------------------------------


def test_granted_mode_equal_or_within_tolerance_passes() -> None:
    asked = CameraMode()
    check_mode(asked, asked)
    check_mode(asked, CameraMode(rgb_fps=59.94), fps_tolerance=0.002)


def test_granted_mode_mismatch_names_each_difference() -> None:
    granted = CameraMode(rgb_width=1920, rgb_height=1080, depth_fps=15.0)
    with pytest.raises(ModeMismatch) as info:
        check_mode(CameraMode(), granted)
    msg = str(info.value)
    assert "rgb size 1920x1080 (asked 1280x720)" in msg and "depth 15 fps (asked 30)" in msg
    assert "rgb 60" not in msg and info.value.hint


def test_calibration_is_read_at_the_rgb_size() -> None:
    handler = dai.CalibrationHandler()
    a = dai.CameraBoardSocket.CAM_A
    handler.setCameraIntrinsics(a, [[1500.0, 0, 960.0], [0, 1500.0, 540.0], [0, 0, 1]], 1920, 1080)
    handler.setDistortionCoefficients(a, [0.1, -0.2, 0.001, 0.002, 0.05, 0.01, 0.0, 0.0] + [0] * 6)
    cal = calibration_from_handler(handler, a, 1280, 720)
    assert (cal.width, cal.height) == (1280, 720)
    assert cal.fx == pytest.approx(1000.0) and cal.fy == pytest.approx(1000.0)
    assert (cal.cx, cal.cy) == (pytest.approx(640.0), pytest.approx(360.0))
    assert cal.distortion_model == "rational_polynomial" and len(cal.distortion) == 8
    assert cal.distortion[0] == pytest.approx(0.1) and cal.distortion[5] == pytest.approx(0.01)
    handler.setDistortionCoefficients(a, [0.0] * 12 + [0.001, 0.0])  # a tilted sensor (tx)
    assert len(calibration_from_handler(handler, a, 1280, 720).distortion) == 14


def test_fisheye_calibration_is_refused() -> None:
    handler = dai.CalibrationHandler()
    a = dai.CameraBoardSocket.CAM_A
    handler.setCameraIntrinsics(a, [[500.0, 0, 640], [0, 500.0, 360], [0, 0, 1]], 1280, 720)
    handler.setCameraType(a, dai.CameraModel.Fisheye)
    with pytest.raises(ModeMismatch, match="Fisheye"):
        calibration_from_handler(handler, a, 1280, 720)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"rgb_fps": 0.0},
        {"record_jpeg": False, "live_frames": False},
        {"jpeg_quality": 101},
        {"stereo_preset": "FACES"},
        {"rgb_socket": "RGB"},
        {"search_timeout_s": 0.0},
        {"queue_size": 0},
        {"rgb_width": 1281},
    ],
)
def test_bad_config_is_refused_with_a_hint(kwargs) -> None:
    with pytest.raises(ConfigError) as info:
        OakConfig(**kwargs)
    assert info.value.hint


def test_config_names_are_depthai_names() -> None:
    """The names OakConfig accepts resolve in depthai (open() looks them up with getattr)."""
    assert set(STEREO_PRESETS) == set(dai.node.StereoDepth.PresetMode.__members__)
    for socket in ("CAM_A", "CAM_B", "CAM_C", "CAM_D"):
        assert hasattr(dai.CameraBoardSocket, socket)


def test_unopened_camera_reports_the_asked_mode_and_no_calibration() -> None:
    cam = OakCamera(OakConfig(rgb_fps=30.0, device_id="1.3"))
    assert cam.mode.rgb_fps == 30.0 and cam.info.serial == "1.3"
    with pytest.raises(AttributeError, match="open"):
        _ = cam.calibration


class RecordingDevice:
    """Stands in for a ``dai.Device`` on a USB2 link (no OAK here); records ``close()``."""

    def __init__(self) -> None:
        self.closed = 0

    def getDeviceId(self) -> str:
        return "14442C10D13EABCE00"

    def getUsbSpeed(self):
        return dai.UsbSpeed.HIGH

    def close(self) -> None:
        self.closed += 1


def test_a_half_done_open_releases_the_device(monkeypatch) -> None:
    device = RecordingDevice()
    monkeypatch.setattr(OakCamera, "_connect", lambda self, cfg: device)
    cam = OakCamera(OakConfig())
    with pytest.raises(UsbLinkTooSlow):
        cam.open()
    assert device.closed == 1  # released before the error went up
    cam.close()
    assert device.closed == 1  # and not twice
    with pytest.raises(UsbLinkTooSlow), OakCamera(OakConfig()) as _:
        pass  # the context manager raises from __enter__ the same way
    assert device.closed == 2


# -- with depthai's own discovery, in a network namespace of its own -----------------------------


def _unshare_argv() -> list[str]:
    """``unshare -n`` (root) or ``unshare -rn`` (a user namespace); skips where neither works."""
    if shutil.which("unshare") is None:
        pytest.skip("unshare is not installed")
    errors = []
    for argv in (["unshare", "-n"], ["unshare", "-rn"]):
        r = subprocess.run([*argv, "true"], capture_output=True, text=True, timeout=10)
        if r.returncode == 0:
            return argv
        errors.append(r.stderr.strip())
    pytest.skip(f"unshare -n is not permitted here: {'; '.join(errors)[:200]}")


def test_open_without_a_device_raises_not_found_with_the_hint() -> None:
    argv = _unshare_argv()
    code = textwrap.dedent(
        """
        from capture.errors import DeviceNotFound
        from capture.oak import OakCamera, OakConfig
        cam = OakCamera(OakConfig(search_timeout_s=1.0))
        try:
            cam.open()
        except DeviceNotFound as e:
            print("NOTFOUND", e)
        else:
            print("OPENED")
        cam.close()
        """
    )
    env = dict(os.environ, DEPTHAI_TELEMETRY="0")
    r = subprocess.run(
        [*argv, sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    # depthai logs its own warnings to stdout too; our line is the one we printed.
    ours = [line for line in r.stdout.splitlines() if line.startswith(("NOTFOUND", "OPENED"))]
    assert ours == [f"NOTFOUND {NOT_FOUND}"]


# -- the device graph type-checks against depthai's stubs ---------------------------------------


def test_device_graph_type_checks_and_a_misspelled_node_method_would_not(tmp_path) -> None:
    pytest.importorskip("mypy")
    source = (REPO / "capture" / "oak.py").read_text()
    assert "stereo.setDepthAlign(" in source and ".requestOutput(" in source
    broken = tmp_path / "oak_broken.py"
    broken.write_text(source.replace("stereo.setDepthAlign(", "stereo.setDepthAlignment("))

    def mypy(path: Path) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "mypy",
                "--follow-imports=silent",
                "--cache-dir",
                str(tmp_path / "cache"),
                str(path),
            ],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=REPO,
        )

    ok = mypy(REPO / "capture" / "oak.py")
    assert ok.returncode == 0, ok.stdout
    bad = mypy(broken)
    assert (
        bad.returncode == 1 and '"StereoDepth" has no attribute "setDepthAlignment"' in bad.stdout
    )
