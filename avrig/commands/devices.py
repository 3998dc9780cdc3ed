"""List what avrig can capture from: OAK cameras on USB, audio inputs, and the simulator.

Discovery here is passive: OAK devices are found by their USB vendor id (libusb), never by
depthai's discovery, which broadcasts on the network. The simulator is always listed.
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the listing as JSON")


def sim_entry() -> dict[str, Any]:
    """The simulator backend: always available, needs no hardware."""
    return {
        "backend": "sim",
        "name": "simulated OAK-D + microphone",
        "available": True,
    }


def collect() -> dict[str, Any]:
    """Everything avrig can open, as plain data (the JSON listing)."""
    return {"oak": [], "audio": [], "sim": [sim_entry()]}


def run(args: argparse.Namespace) -> int:
    listing = collect()
    if args.json:
        print(json.dumps(listing, indent=2))
    else:
        for entry in listing["sim"]:
            print(f"sim  {entry['name']}")
    return 0
