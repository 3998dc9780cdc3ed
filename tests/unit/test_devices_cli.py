"""``avrig devices``: works offline with no hardware, lists the simulator, shows OAK speed."""

from __future__ import annotations

import argparse
import json

import pytest

from avrig.cli import main
from avrig.commands import devices
from capture.errors import MissingBackend
from capture.messages import DeviceInfo
from tests.unit.test_usb import SPEED_HIGH, SPEED_SUPER, FakeUsbBackend, oak


def no_mics() -> list[DeviceInfo]:
    return []


def test_json_lists_the_simulator_without_hardware(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["devices", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    sims = [d for d in listing["devices"] if d["backend"] == "sim"]
    assert len(sims) == 1 and sims[0]["available"] is True
    backends = {d["backend"] for d in listing["devices"]}
    assert backends <= {"oak", "sounddevice", "sim"}


def test_oak_from_usb_shows_state_and_speed(capsys: pytest.CaptureFixture[str]) -> None:
    usb = FakeUsbBackend([oak(0xF63B, SPEED_SUPER, (2, 1))])
    assert (
        devices.run(argparse.Namespace(json=True), usb_backend=usb, list_audio_inputs=no_mics) == 0
    )
    listing = json.loads(capsys.readouterr().out)
    (cam,) = [d for d in listing["devices"] if d["backend"] == "oak"]
    assert cam["details"]["speed"] == "super" and cam["details"]["usb"] == "USB3"
    assert cam["details"]["state"] == "booted" and cam["serial"] == "1844301041C7D90F00"


def test_table_warns_about_usb2_and_unreadable_serial(capsys: pytest.CaptureFixture[str]) -> None:
    usb = FakeUsbBackend([oak(0xF63B, SPEED_HIGH, (1,), openable=False)])
    devices.run(argparse.Namespace(json=False), usb_backend=usb, list_audio_inputs=no_mics)
    out = capsys.readouterr().out
    assert "03e7:f63b" in out and "USB2 high" in out
    assert "USB3 port" in out, "a USB2 link must come with the advice to move it"
    assert "serial unreadable" in out and "udev" in out
    assert "sim" in out


def test_table_without_oak_says_what_to_check(capsys: pytest.CaptureFixture[str]) -> None:
    devices.run(
        argparse.Namespace(json=False), usb_backend=FakeUsbBackend([]), list_audio_inputs=no_mics
    )
    out = capsys.readouterr().out
    assert "none found (USB vendor 03e7)" in out
    assert "udev" in out and "USB3" in out
    assert "No audio input found" in out


def test_missing_portaudio_is_listed_not_fatal(capsys: pytest.CaptureFixture[str]) -> None:
    def no_portaudio() -> list[DeviceInfo]:
        raise MissingBackend("sounddevice", hint="sudo apt-get install libportaudio2")

    usb = FakeUsbBackend([])
    rc = devices.run(argparse.Namespace(json=True), usb_backend=usb, list_audio_inputs=no_portaudio)
    listing = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert any("libportaudio2" in p for p in listing["problems"])
    assert [d["backend"] for d in listing["devices"]] == ["sim"]


def test_audio_inputs_are_listed_with_their_rate(capsys: pytest.CaptureFixture[str]) -> None:
    def one_mic() -> list[DeviceInfo]:
        details = {"hostapi": "ALSA", "channels": "1", "default_rate_hz": "48000"}
        return [DeviceInfo("sounddevice", "USB PnP Sound Device: Audio (hw:1,0)", "3", details)]

    devices.run(
        argparse.Namespace(json=False), usb_backend=FakeUsbBackend([]), list_audio_inputs=one_mic
    )
    out = capsys.readouterr().out
    assert "USB PnP Sound Device" in out and "48000 Hz" in out and "[ 3]" in out


def test_unbooted_oak_on_usb2_is_not_told_to_move(capsys: pytest.CaptureFixture[str]) -> None:
    # The boot ROM (0x2485) always enumerates at USB2; only the booted link's speed counts.
    usb = FakeUsbBackend([oak(0x2485, SPEED_HIGH, (1,))])
    devices.run(argparse.Namespace(json=False), usb_backend=usb, list_audio_inputs=no_mics)
    out = capsys.readouterr().out
    assert "unbooted" in out and "re-enumerates" in out
    assert "move it to a USB3 port" not in out


@pytest.mark.parametrize(
    ("usb", "n_problems"),
    [
        ([], 2),  # no camera, no microphone
        ([oak(0xF63B, SPEED_HIGH, (1,), openable=False)], 3),  # + USB2, + serial unreadable
        ([oak(0xF63B, SPEED_SUPER, (2, 1))], 1),  # only the microphone
    ],
    ids=["no-oak", "usb2-no-serial", "good-oak"],
)
def test_json_problems_are_the_tables_problems(
    usb: list, n_problems: int, capsys: pytest.CaptureFixture[str]
) -> None:
    def run(as_json: bool) -> str:
        devices.run(
            argparse.Namespace(json=as_json),
            usb_backend=FakeUsbBackend(usb),
            list_audio_inputs=no_mics,
        )
        return capsys.readouterr().out

    problems = json.loads(run(True))["problems"]
    shown = [line[2:] for line in run(False).splitlines() if line.startswith("! ")]
    assert problems == shown and len(problems) == n_problems
    assert any("No audio input found" in p for p in problems)
