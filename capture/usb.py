"""USB discovery of OAK cameras, through libusb (pyusb): passive, no network, no depthai.

depthai's own discovery (``getAllAvailableDevices``) also broadcasts on the network; this
module only reads the USB device list, so ``avrig devices`` can run anywhere.

An OAK has USB vendor id 0x03e7 (Intel Movidius) and changes its product id while it
boots: the Myriad X's boot ROM enumerates as 0x2485 ("unbooted": waiting for firmware),
depthai uploads the firmware and the device re-enumerates as 0xf63b ("booted"). A device
with flash runs the depthai bootloader as 0xf63c and, booted from flash, shows 0xf63d.
So a device must be matched by vendor id alone, and a listing taken while a device boots
may see it under either id (or miss it for a moment).

The link speed matters: an OAK-D on a USB2 (high-speed, 480 Mbit/s) link cannot carry
1280x720 RGB at 60 fps plus depth; avrig wants USB3 (super-speed) or better.

``usb`` (pyusb) is imported lazily, in this module only.
"""

from __future__ import annotations

import errno as errno_codes
from dataclasses import dataclass
from typing import Any

from capture.errors import MissingBackend
from capture.messages import DeviceInfo

OAK_VENDOR_ID = 0x03E7
LIBUSB_HINT = "sudo apt-get install libusb-1.0-0"

# Product id -> boot state (XLink's names). Anything else under 0x03e7 is listed as
# "unknown" rather than hidden: a newer OAK still shows up.
OAK_PRODUCT_STATES: dict[int, str] = {
    0x2485: "unbooted",  # Myriad X boot ROM, waiting for depthai to upload firmware
    0x2150: "unbooted",  # Myriad 2 boot ROM (older NCS-class devices)
    0xF63B: "booted",  # depthai firmware running (after the upload)
    0xF63C: "bootloader",  # depthai bootloader (devices with flash), waiting for a host
    0xF63D: "flash-booted",  # running an application booted from flash
}

# libusb_speed (pyusb passes it through as ``Device.speed``) -> name, USB generation.
SPEEDS: dict[int, tuple[str, str]] = {
    0: ("unknown", "unknown"),
    1: ("low", "USB1"),  # 1.5 Mbit/s
    2: ("full", "USB1"),  # 12 Mbit/s
    3: ("high", "USB2"),  # 480 Mbit/s
    4: ("super", "USB3"),  # 5 Gbit/s
    5: ("super-plus", "USB3"),  # 10 Gbit/s (USB 3.1 Gen 2)
    6: ("super-plus-x2", "USB3"),  # 20 Gbit/s (USB 3.2 Gen 2x2)
}


@dataclass(frozen=True, slots=True)
class UsbDevice:
    """One OAK device on USB, as libusb sees it.

    Attributes:
        vendor_id, product_id: the USB ids; ``product_id`` tells the boot state.
        state: "unbooted", "booted", "bootloader", "flash-booted" or "unknown".
        bus: USB bus number; ``port_path`` is the chain of hub ports from the root, as in
            sysfs (``"2.1"`` = port 1 of the hub on root port 2); ``address`` the device
            address on the bus (changes at every re-enumeration).
        speed: "low", "full", "high", "super", "super-plus" (or "unknown"); ``usb`` the
            generation that speed belongs to, "USB2" or "USB3".
        serial: the serial number string, or "" where this user may not read it (no udev
            rule: reading it needs to open the device); ``serial_error`` then says why.
    """

    vendor_id: int
    product_id: int
    state: str
    bus: int | None
    address: int | None
    port_path: str
    speed: str
    usb: str
    serial: str = ""
    serial_error: str = ""

    @property
    def is_usb3(self) -> bool:
        return self.usb == "USB3"

    @property
    def location(self) -> str:
        """sysfs-style location, e.g. ``"3-2.1"`` (bus 3, ports 2 then 1)."""
        bus = "?" if self.bus is None else str(self.bus)
        return f"{bus}-{self.port_path}" if self.port_path else bus

    def as_info(self) -> DeviceInfo:
        return DeviceInfo(
            backend="oak",
            name=f"OAK ({self.state})",
            serial=self.serial,
            details={
                "usb_id": f"{self.vendor_id:04x}:{self.product_id:04x}",
                "state": self.state,
                "location": self.location,
                "speed": self.speed,
                "usb": self.usb,
                **({"serial_error": self.serial_error} if self.serial_error else {}),
            },
        )


def _read_serial(dev: Any, usb_core: Any) -> tuple[str, str]:
    """(serial, why not) for a pyusb device; reading opens the device, which needs permission.

    pyusb turns a refused open into an empty language list and then a ``ValueError``
    ("The device has no langid (permission issue...)"); other backends raise ``USBError``
    with errno EACCES.
    """
    if not getattr(dev, "iSerialNumber", 0):
        return "", "the device reports no serial number"
    try:
        serial = dev.serial_number
    except usb_core.USBError as e:
        if e.errno in (errno_codes.EACCES, errno_codes.EPERM):
            return "", "no permission to open the device (install the udev rule)"
        return "", f"USB error reading the serial: {e}"
    except ValueError:
        return "", "no permission to open the device (install the udev rule)"
    except NotImplementedError:
        return "", "this libusb backend cannot read strings"
    finally:
        try:
            import usb.util

            usb.util.dispose_resources(dev)
        except Exception:  # releasing a handle we may not hold must not fail a listing
            pass
    return (serial or ""), ""


def find_oak_devices(backend: Any = None) -> list[UsbDevice]:
    """All USB devices with the OAK vendor id 0x03e7, whatever their product id.

    ``backend`` is a pyusb backend (``usb.backend.IBackend``); ``None`` means libusb 1.0.
    With no device attached the list is empty (libusb reports no error).

    Raises:
        MissingBackend: pyusb or libusb is not installed.
    """
    try:
        import usb.core
    except ImportError as e:
        raise MissingBackend("pyusb", hint=f"pip install pyusb && {LIBUSB_HINT}") from e
    try:
        found = list(usb.core.find(find_all=True, idVendor=OAK_VENDOR_ID, backend=backend))
    except usb.core.NoBackendError as e:
        raise MissingBackend("pyusb", hint=LIBUSB_HINT) from e
    devices = []
    for dev in found:
        speed, generation = SPEEDS.get(int(dev.speed or 0), ("unknown", "unknown"))
        ports = getattr(dev, "port_numbers", None) or ()
        serial, serial_error = _read_serial(dev, usb.core)
        devices.append(
            UsbDevice(
                vendor_id=int(dev.idVendor),
                product_id=int(dev.idProduct),
                state=OAK_PRODUCT_STATES.get(int(dev.idProduct), "unknown"),
                bus=dev.bus,
                address=dev.address,
                port_path=".".join(str(p) for p in ports),
                speed=speed,
                usb=generation,
                serial=serial,
                serial_error=serial_error,
            )
        )
    devices.sort(key=lambda d: (d.bus or 0, d.port_path))
    return devices
