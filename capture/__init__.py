"""Capture: message types, backend protocols, device drivers and errors.

Everything a sensor hands to the rest of avrig is one of the frozen message types in
:mod:`capture.messages`; every backend (OAK-D, microphone, simulator, session replay)
implements one of the protocols in :mod:`capture.protocols`. Vendor SDKs are imported
lazily, each in exactly one module (``capture.oak``, ``capture.microphone``, ``capture.usb``).
"""

from capture.errors import (
    AvrigError,
    DeviceBusy,
    DeviceDisconnected,
    DeviceNotFound,
    DevicePermissionDenied,
    DeviceTimeout,
    MissingBackend,
    ModeMismatch,
    UsbLinkTooSlow,
)
from capture.messages import (
    AudioBlock,
    AudioMode,
    CameraCalibration,
    CameraMode,
    DepthFrame,
    DeviceInfo,
    Exposure,
    Stamp,
    VideoFrame,
)
from capture.protocols import Microphone, RGBDCamera

__all__ = [
    "AudioBlock",
    "AudioMode",
    "AvrigError",
    "CameraCalibration",
    "CameraMode",
    "DepthFrame",
    "DeviceBusy",
    "DeviceDisconnected",
    "DeviceInfo",
    "DeviceNotFound",
    "DevicePermissionDenied",
    "DeviceTimeout",
    "Exposure",
    "Microphone",
    "MissingBackend",
    "ModeMismatch",
    "RGBDCamera",
    "Stamp",
    "UsbLinkTooSlow",
    "VideoFrame",
]
