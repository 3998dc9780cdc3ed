"""OAK discovery over USB, through pyusb's real Device/find code on a fake libusb backend.

``FakeUsbBackend`` is a ``usb.backend.IBackend`` serving device descriptors and string
descriptors the way libusb does (including "Access denied" when opening a device without a
udev rule), so ``usb.core.find`` and ``Device.serial_number`` run unchanged.
"""

from __future__ import annotations

import array
import errno
from dataclasses import dataclass, field

import pytest
import usb.backend
import usb.backend.libusb0
import usb.backend.libusb1
import usb.backend.openusb
import usb.core

from capture.errors import MissingBackend
from capture.usb import OAK_VENDOR_ID, find_oak_devices

SPEED_HIGH, SPEED_SUPER, SPEED_SUPER_PLUS = 3, 4, 5
LANGID_EN_US = 0x0409


@dataclass
class FakeUsbDevice:
    """What libusb would report for one attached device."""

    idVendor: int
    idProduct: int
    bus: int
    address: int
    port_numbers: tuple[int, ...]
    speed: int
    serial: str | None = "1844301041C7D90F00"
    openable: bool = True
    opened: int = field(default=0)

    # The rest of a device descriptor.
    bLength: int = 18
    bDescriptorType: int = 1
    bcdUSB: int = 0x0320
    bDeviceClass: int = 0
    bDeviceSubClass: int = 0
    bDeviceProtocol: int = 0
    bMaxPacketSize0: int = 64
    bcdDevice: int = 0x0100
    iManufacturer: int = 1
    iProduct: int = 2
    bNumConfigurations: int = 1

    @property
    def iSerialNumber(self) -> int:
        return 3 if self.serial is not None else 0

    @property
    def port_number(self) -> int | None:
        return self.port_numbers[-1] if self.port_numbers else None


def string_descriptor(text: str) -> bytes:
    body = text.encode("utf-16-le")
    return bytes([2 + len(body), 3]) + body


class FakeUsbBackend(usb.backend.IBackend):
    def __init__(self, devices: list[FakeUsbDevice]) -> None:
        self.devices = devices

    def enumerate_devices(self):  # type: ignore[no-untyped-def]
        yield from self.devices

    def get_device_descriptor(self, dev: FakeUsbDevice) -> FakeUsbDevice:
        return dev

    def open_device(self, dev: FakeUsbDevice) -> FakeUsbDevice:
        if not dev.openable:
            # What pyusb's libusb1 backend raises for LIBUSB_ERROR_ACCESS (-3).
            raise usb.core.USBError("Access denied (insufficient permissions)", -3, errno.EACCES)
        dev.opened += 1
        return dev

    def close_device(self, dev_handle: FakeUsbDevice) -> None:
        dev_handle.opened -= 1

    def ctrl_transfer(  # type: ignore[no-untyped-def]
        self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout
    ) -> int:
        desc_type, index = wValue >> 8, wValue & 0xFF
        assert bRequest == 0x06 and desc_type == 3, "only GET_DESCRIPTOR(string) is served"
        if index == 0:
            payload = bytes([4, 3]) + LANGID_EN_US.to_bytes(2, "little")
        else:
            text = {1: "Intel Movidius", 2: "Movidius MyriadX", 3: dev_handle.serial}[index]
            payload = string_descriptor(text)
        n = min(len(payload), len(data))
        data[:n] = array.array("B", payload[:n])
        return n


def oak(pid: int, speed: int, ports: tuple[int, ...], **kw: object) -> FakeUsbDevice:
    return FakeUsbDevice(OAK_VENDOR_ID, pid, 3, 7, ports, speed, **kw)  # type: ignore[arg-type]


def test_booted_oak_on_usb3_with_its_serial() -> None:
    (d,) = find_oak_devices(FakeUsbBackend([oak(0xF63B, SPEED_SUPER, (2, 1))]))
    assert (d.state, d.speed, d.usb, d.is_usb3) == ("booted", "super", "USB3", True)
    assert (d.bus, d.port_path, d.location) == (3, "2.1", "3-2.1")
    assert d.serial == "1844301041C7D90F00" and d.serial_error == ""
    assert d.as_info().details["usb_id"] == "03e7:f63b"


def test_unbooted_and_bootloader_ids_are_oaks_too() -> None:
    found = find_oak_devices(
        FakeUsbBackend(
            [
                oak(0x2485, SPEED_HIGH, (1,)),
                oak(0xF63C, SPEED_SUPER_PLUS, (4,)),
                oak(0xF63D, SPEED_SUPER, (5,)),
                oak(0x1234, SPEED_SUPER, (6,)),  # a future product id: still listed
            ]
        )
    )
    assert [(d.product_id, d.state) for d in found] == [
        (0x2485, "unbooted"),
        (0xF63C, "bootloader"),
        (0xF63D, "flash-booted"),
        (0x1234, "unknown"),
    ]
    assert [(d.speed, d.usb) for d in found[:2]] == [("high", "USB2"), ("super-plus", "USB3")]


def test_other_vendors_are_ignored() -> None:
    webcam = FakeUsbDevice(0x046D, 0x0825, 1, 2, (3,), SPEED_HIGH)
    keyboard = FakeUsbDevice(0x03E8, 0xF63B, 1, 3, (4,), 2)  # off-by-one vendor, OAK's pid
    assert find_oak_devices(FakeUsbBackend([webcam, keyboard])) == []
    found = find_oak_devices(FakeUsbBackend([webcam, oak(0xF63B, SPEED_SUPER, (1,))]))
    assert [d.vendor_id for d in found] == [OAK_VENDOR_ID]


def test_serial_without_permission_is_reported_not_raised() -> None:
    dev = oak(0xF63B, SPEED_SUPER, (2,), openable=False)
    (d,) = find_oak_devices(FakeUsbBackend([dev]))
    assert d.serial == ""
    assert "permission" in d.serial_error and "udev" in d.serial_error
    assert d.speed == "super", "the rest of the listing needs no permission"


def test_device_without_serial_string() -> None:
    (d,) = find_oak_devices(FakeUsbBackend([oak(0x2485, SPEED_HIGH, (1,), serial=None)]))
    assert d.serial == "" and "no serial" in d.serial_error


def test_reading_the_serial_leaves_the_device_closed() -> None:
    dev = oak(0xF63B, SPEED_SUPER, (2,))
    find_oak_devices(FakeUsbBackend([dev]))
    assert dev.opened == 0, "discovery must not hold a handle that depthai then cannot take"


def test_no_devices_is_an_empty_list() -> None:
    assert find_oak_devices(FakeUsbBackend([])) == []


def test_missing_libusb_names_the_package(monkeypatch: pytest.MonkeyPatch) -> None:
    # What pyusb raises when no libusb/openusb library loads: find() gets no backend.
    monkeypatch.setattr(usb.backend.libusb1, "get_backend", lambda *a, **k: None)
    monkeypatch.setattr(usb.backend.libusb0, "get_backend", lambda *a, **k: None)
    monkeypatch.setattr(usb.backend.openusb, "get_backend", lambda *a, **k: None)
    with pytest.raises(MissingBackend) as e:
        find_oak_devices()
    assert "libusb-1.0-0" in (e.value.hint or "")


def test_real_libusb_lists_without_error() -> None:
    # The machine's own libusb: whatever is attached, every entry is an OAK by vendor id.
    assert all(d.vendor_id == OAK_VENDOR_ID for d in find_oak_devices())
