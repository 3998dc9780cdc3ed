"""The two backend interfaces: one per sensor kind.

The OAK-D driver, the simulator and session replay are peers behind these protocols; code
above ``capture/`` never asks which one it has.

Lifetimes are owned by context managers: ``with camera:`` opens (and releases whatever a
half-done open took if it fails), ``read`` blocks up to ``timeout_s``, leaving the ``with``
closes. ``mode`` is the mode the device *granted*, read back after opening.
"""

from __future__ import annotations

from types import TracebackType
from typing import Protocol, Self, runtime_checkable

from capture.messages import (
    AudioBlock,
    AudioMode,
    CameraCalibration,
    CameraMessage,
    CameraMode,
    DeviceInfo,
)


@runtime_checkable
class Device(Protocol):
    """What every backend shares: ``open``/``close``, and a context manager doing both."""

    def open(self) -> None: ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


@runtime_checkable
class RGBDCamera(Device, Protocol):
    """A colour camera with registered depth (OAK-D, simulator, replay).

    ``read`` returns the next :class:`~capture.messages.VideoFrame` or
    :class:`~capture.messages.DepthFrame` in arrival order.

    Raises (from ``open``/``__enter__``): DeviceNotFound, DeviceBusy, DevicePermissionDenied,
    MissingBackend, ModeMismatch, UsbLinkTooSlow. From ``read``: DeviceTimeout,
    DeviceDisconnected.
    """

    @property
    def mode(self) -> CameraMode: ...

    @property
    def calibration(self) -> CameraCalibration: ...

    @property
    def info(self) -> DeviceInfo: ...

    def read(self, timeout_s: float) -> CameraMessage: ...


@runtime_checkable
class Microphone(Device, Protocol):
    """A mono audio input (USB microphone through PortAudio, simulator, replay).

    ``read`` returns the next :class:`~capture.messages.AudioBlock`; ``overflows`` counts the
    driver-side overflows since opening (also flagged on the block that follows each).

    Raises (from ``open``/``__enter__``): DeviceNotFound, DeviceBusy, DevicePermissionDenied,
    MissingBackend, ModeMismatch. From ``read``: DeviceTimeout, DeviceDisconnected.
    """

    @property
    def mode(self) -> AudioMode: ...

    @property
    def info(self) -> DeviceInfo: ...

    @property
    def overflows(self) -> int: ...

    def read(self, timeout_s: float) -> AudioBlock: ...


class OpenCloseContext:
    """A concrete base for backends: ``with device:`` calls ``open()``, and ``close()`` on
    leaving (also on an exception). Subclasses implement ``open`` and ``close``."""

    def open(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
