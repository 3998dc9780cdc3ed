"""avrig's own error types, raised at the device boundary.

Each error says what happened and what to do next. Code above ``capture/`` catches these
types, never a vendor SDK's exceptions: the drivers translate (XLink, PortAudio, libusb).
"""

from __future__ import annotations


class AvrigError(Exception):
    """Base of every error avrig raises on purpose.

    ``hint`` is the next step for the operator; it is appended to the message.
    """

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        self.message = message
        self.hint = hint
        super().__init__(one_line(message, hint))


def one_line(message: str, hint: str | None = None) -> str:
    """``message`` and ``hint`` as one line of full sentences: "What happened. What next."

    Newlines become spaces and a sentence that lacks its full stop gets one, so errors that
    are joined or printed after ``avrig COMMAND:`` never run together.
    """
    parts = [" ".join(p.split()) for p in (message, hint or "") if p and p.strip()]
    return " ".join(p if p[-1] in ".!?" else p + "." for p in parts)


class MissingBackend(AvrigError):
    """A vendor package or system library a backend needs is not installed."""

    def __init__(self, package: str, *, hint: str) -> None:
        self.package = package
        super().__init__(f"The '{package}' backend is not available.", hint=hint)


class DeviceNotFound(AvrigError):
    """No device of the requested kind is attached (or visible to this user)."""


class DeviceBusy(AvrigError):
    """The device exists but another process holds it."""


class DevicePermissionDenied(AvrigError):
    """The device exists but this user may not open it (udev rules, audio group)."""


class DeviceTimeout(AvrigError):
    """A read did not return within its timeout."""


class ModeMismatch(AvrigError):
    """The device granted another mode (rate, size, format) than the one asked for."""


class UsbLinkTooSlow(AvrigError):
    """The device is on a USB link that cannot carry the requested streams."""


class DeviceDisconnected(AvrigError):
    """The device went away while streaming (unplugged, crashed, link reset)."""


class ConfigError(AvrigError):
    """A configuration value is out of range or inconsistent."""


class InputError(AvrigError):
    """A file or folder the operator named is missing or is not what the command reads
    (a folder for a file, an empty file, a file of another kind)."""


class EndOfStream(DeviceDisconnected):
    """A finite source (a simulated performance, a replayed take) has no more samples.

    A subclass of :class:`DeviceDisconnected`, so code that stops when a device goes away
    also stops at the end of a take; code that tells the two apart catches this first.
    """
