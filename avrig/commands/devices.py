"""List what avrig can capture from: OAK cameras on USB, webcams, audio inputs, the simulator.

Discovery is passive: OAK cameras are found by their USB vendor id (libusb), never by
depthai's discovery, which broadcasts on the network. Audio inputs come from PortAudio.
A missing library is reported in the listing instead of failing it, and the simulator
(which needs no hardware) is always listed. ``--json`` prints the same as data: its
``problems`` are the ``!`` lines at the end of the table, one for each thing to fix.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import Any

NO_OAK_HINT = """\
  none found (USB vendor 03e7). Check:
    - the cable, in a USB3 port (blue, or marked SS) with a USB3 cable;
    - on Linux, the udev rule that lets you open it:
        echo 'SUBSYSTEM=="usb", ATTRS{idVendor}=="03e7", MODE="0666"' \\
          | sudo tee /etc/udev/rules.d/80-movidius.rules
        sudo udevadm control --reload-rules && sudo udevadm trigger
    then run `avrig devices` again. Without a camera, `sim` below works."""
USB2_HINT = "on a USB2 link: move it to a USB3 port and use a USB3 cable for RGB + depth"
NO_AUDIO_HINT = "No audio input found. Plug in the USB microphone and check `arecord -l`."
NO_OAK_PROBLEM = (
    "No OAK camera found (USB vendor 03e7). Check the cable, the USB3 port and the udev rule "
    "(`avrig devices` prints it), or record from the simulator with --backend sim."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the listing as JSON")


def sim_entry() -> dict[str, Any]:
    """The simulator backend: always available, needs no hardware."""
    return {
        "backend": "sim",
        "kind": "camera+microphone",
        "name": "simulator (synthetic talking faces with ground truth)",
        "serial": "",
        "available": True,
        "details": {"hardware": "none needed"},
    }


def oak_entries(usb_backend: Any = None) -> tuple[list[dict[str, Any]], list[str]]:
    """OAK cameras from libusb, and the problems met listing them."""
    from capture.errors import MissingBackend
    from capture.usb import find_oak_devices

    try:
        found = find_oak_devices(backend=usb_backend)
    except MissingBackend as e:
        return [], [f"OAK cameras not listed: {e}"]
    entries = []
    for d in found:
        info = d.as_info()
        entries.append(
            {
                "backend": "oak",
                "kind": "camera",
                "name": info.name,
                "serial": d.serial,
                "available": True,
                "details": info.details,
            }
        )
    return entries, []


def audio_entries(
    list_inputs: Callable[[], list[Any]] | None = None,
) -> tuple[list[dict[str, Any]], list[str]]:
    """Audio inputs from PortAudio, and the problems met listing them."""
    from capture.errors import MissingBackend

    if list_inputs is None:
        from capture.microphone import list_input_devices

        list_inputs = list_input_devices
    try:
        found = list_inputs()
    except MissingBackend as e:
        return [], [f"Audio inputs not listed: {e}"]
    entries = [
        {
            "backend": "sounddevice",
            "kind": "microphone",
            "name": d.name,
            "serial": d.serial,
            "available": True,
            "details": dict(d.details),
        }
        for d in found
    ]
    return entries, []


def webcam_entries(sysfs: Any = None) -> list[dict[str, Any]]:
    """V4L2 webcams from sysfs (nothing is opened)."""
    from pathlib import Path

    from capture.webcam import list_webcams

    found = list_webcams(Path(sysfs)) if sysfs is not None else list_webcams()
    return [
        {
            "backend": "webcam",
            "kind": "camera",
            "name": d["name"],
            "serial": d["device"],
            "available": True,
            "details": {"index": str(d["index"]), "device": d["device"]},
        }
        for d in found
    ]


def collect(
    *,
    usb_backend: Any = None,
    list_audio_inputs: Callable[[], list[Any]] | None = None,
    video4linux: Any = None,
) -> dict[str, Any]:
    """Everything avrig can open, as plain data (what ``--json`` prints).

    ``usb_backend`` (a pyusb backend), ``list_audio_inputs`` and ``video4linux`` (a folder
    laid out as /sys/class/video4linux) replace the real listings, for tests.
    """
    oaks, oak_problems = oak_entries(usb_backend)
    mics, audio_problems = audio_entries(list_audio_inputs)
    webcams = webcam_entries(video4linux)
    return {
        "devices": [*oaks, *webcams, *mics, sim_entry()],
        "problems": [
            *oak_problems,
            *device_problems(oaks, listed=not oak_problems),
            *audio_problems,
            *([NO_AUDIO_HINT] if not mics and not audio_problems else []),
        ],
    }


def device_problems(oaks: list[dict[str, Any]], *, listed: bool) -> list[str]:
    """What is wrong with the OAK cameras found (or that none is, when USB was listed)."""
    if not oaks:
        return [NO_OAK_PROBLEM] if listed else []
    out = []
    for d in oaks:
        det = d["details"]
        name = f"OAK {det.get('usb_id', '?')} at bus-port {det.get('location', '?')}"
        if det.get("state") != "unbooted" and det.get("usb") != "USB3":
            out.append(f"{name} is {USB2_HINT}.")
        if not d["serial"]:
            out.append(
                f"{name}: serial unreadable ({det.get('serial_error', '?')}); check the udev "
                "rule (`avrig devices` prints it)."
            )
    return out


def render(listing: dict[str, Any]) -> str:
    """The listing as a short table for the operator, with what to do when something lacks."""
    devices = listing["devices"]
    oaks = [d for d in devices if d["backend"] == "oak"]
    mics = [d for d in devices if d["backend"] == "sounddevice"]
    lines = ["Cameras (OAK, USB):"]
    for d in oaks:
        det = d["details"]
        serial = d["serial"] or f"(serial unreadable: {det.get('serial_error', '?')})"
        lines.append(
            f"  {det['usb_id']}  {det['state']:<12} {det['usb']} {det['speed']:<10} "
            f"bus-port {det['location']:<8} {serial}"
        )
        if det["state"] == "unbooted":
            # The Myriad X boot ROM enumerates at USB2 whatever the port; the link that
            # counts is the one the booted device comes back on.
            lines.append(
                "    (unbooted: depthai uploads its firmware when avrig opens it; the speed "
                "shown is the boot ROM's, the booted device re-enumerates)"
            )
        elif det["usb"] != "USB3":
            lines.append(f"    ! {USB2_HINT}")
    if not oaks:
        lines.append(NO_OAK_HINT)
    lines.append("Webcams (V4L2; `--backend webcam --camera INDEX`):")
    cams = [d for d in devices if d["backend"] == "webcam"]
    for d in cams:
        lines.append(f"  [{d['details']['index']:>2}] {d['name']:<40} {d['serial']}")
    if not cams:
        lines.append("  none found (a video file works too: `--camera clip.mp4`).")
    lines.append("Audio inputs (PortAudio):")
    for d in mics:
        det = d["details"]
        lines.append(
            f"  [{d['serial']:>2}] {d['name']:<40} {det.get('hostapi', '')}, "
            f"{det.get('channels', '?')} ch, default {det.get('default_rate_hz', '?')} Hz"
        )
    if not mics:
        lines.append("  none found")
    lines.append("Simulator:")
    for d in devices:
        if d["backend"] == "sim":
            lines.append(f"  sim  {d['name']}: always available")
    for problem in listing["problems"]:
        lines.append(f"! {problem}")
    return "\n".join(lines)


def run(
    args: argparse.Namespace,
    *,
    usb_backend: Any = None,
    list_audio_inputs: Callable[[], list[Any]] | None = None,
) -> int:
    listing = collect(usb_backend=usb_backend, list_audio_inputs=list_audio_inputs)
    print(json.dumps(listing, indent=2) if args.json else render(listing))
    return 0
