"""Live Link Face discovery (Unreal's server list) over loopback, then the control session.

Loopback only: the discovery socket is bound to 127.0.0.1 on a free port, joins no group,
and notifies the test's own socket; nothing is sent to a multicast group or a broadcast
address. The client is written from docs/live_outputs.md ("Discovery"), as Unreal's
``FDiscoveryMessenger`` and ``FLiveLinkFaceDiscovery`` read the packets, not from the
server's encoder.
"""

from __future__ import annotations

import argparse
import socket
import struct
import time
import uuid
from dataclasses import dataclass
from typing import Any

import pytest

from inference.metahuman_control import ControlledMetaHumanOutput, MetaHumanControlConfig
from inference.metahuman_discovery import MetaHumanDiscoveryConfig
from inference.outputs import MetaHumanLinkConfig
from tests.unit.test_metahuman_control import CpsClient, _session_until_streaming
from tests.unit.test_outputs import decode_metahuman, make_frame

HEADER = b"CPSDISCOVER\0"


@dataclass(frozen=True)
class Announcement:
    kind: str  # "response" or "notify"
    server_id: uuid.UUID
    name: str
    control_port: int
    online: bool | None  # notify only
    source: tuple[str, int]


def parse(packet: bytes, source: tuple[str, int]) -> Announcement:
    """As Unreal: header, version 2, type, then id(16), name length(1), name, port(2)[, state]."""
    assert packet[:12] == HEADER
    (version,) = struct.unpack_from("<H", packet, 12)
    assert version == 2
    kind = {1: "response", 2: "notify"}[packet[14]]
    payload = packet[15:]
    assert len(payload) >= (20 if kind == "notify" else 19)
    # Unreal: four big-endian uint32 of an FGuid, i.e. the UUID's bytes in RFC order
    a, b, c, d = struct.unpack(">4I", payload[:16])
    guid = uuid.UUID(int=(a << 96) | (b << 64) | (c << 32) | d)
    n = payload[16]
    name = payload[17 : 17 + n].decode("utf-8")
    (port,) = struct.unpack_from("<H", payload, 17 + n)
    rest = payload[19 + n :]
    if kind == "response":
        assert rest == b""
        return Announcement(kind, guid, name, port, None, source)
    assert len(rest) == 1 and rest[0] in (0, 1)
    return Announcement(kind, guid, name, port, rest[0] == 1, source)


class DiscoveryClient:
    """What Unreal's panel does: ask, and gather what comes back."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]

    def close(self) -> None:
        self.sock.close()

    def request(self, to_port: int, packet: bytes | None = None) -> None:
        self.sock.sendto(packet if packet is not None else HEADER + struct.pack("<HB", 2, 0),
                         ("127.0.0.1", to_port))  # fmt: skip

    def gather(self, seconds: float) -> list[Announcement]:
        out, deadline = [], time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                data, src = self.sock.recvfrom(2048)
            except TimeoutError:
                break
            out.append(parse(data, src))
        return out

    def first(self, kind: str, timeout_s: float = 2.0) -> Announcement:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for a in self.gather(min(0.2, deadline - time.monotonic())):
                if a.kind == kind:
                    return a
        raise AssertionError(f"no {kind} within {timeout_s} s")


@pytest.fixture
def client():
    c = DiscoveryClient()
    yield c
    c.close()


def _output(client: DiscoveryClient, control_port: int = 0, **discovery: Any):
    control = MetaHumanControlConfig(host="127.0.0.1", port=control_port, server_name="test rig")
    disc = MetaHumanDiscoveryConfig(**{"host": "127.0.0.1", "port": 0, "group": None,
        "announce_to": ("127.0.0.1", client.port), **discovery})  # fmt: skip
    link = MetaHumanLinkConfig(subject_id="avrig-7c1e", fps=50, timecode="from_start")
    return ControlledMetaHumanOutput(control, link, disc)


def test_a_request_finds_the_server_and_its_control_port_serves_a_session(client) -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    try:
        with _output(client) as out:
            assert out.discovery is not None and out.discovery_error is None
            online = client.first("notify")
            assert online.online is True
            client.request(out.discovery.port)
            found = client.first("response")
            assert found.control_port == out.server.port
            assert found.name == "test rig" == online.name
            assert found.server_id == online.server_id
            # Unreal connects to the answer's source address and the announced port
            control = CpsClient(found.control_port)
            assert control.sock.getpeername()[0] == found.source[0]
            _session_until_streaming(control, rx.getsockname()[1])
            assert uuid.UUID(control.ok("/information")["id"]) == found.server_id
            out.send(make_frame(0))
            assert decode_metahuman(rx.recv(4096))["subject"] == "avrig-7c1e"
            control.close()
            assert out.discovery.stats.responses == 1
        offline = [a for a in client.gather(1.0) if a.kind == "notify" and not a.online]
        assert len(offline) == 1 and offline[0].server_id == found.server_id
    finally:
        rx.close()


def test_online_is_repeated_under_unreals_expiry(client) -> None:
    with _output(client, announce_interval_s=0.1):
        got = client.gather(1.0)
    online = [a for a in got if a.kind == "notify" and a.online]
    assert len(online) >= 3  # 0, 0.1, 0.2 s ... (10 due in 1 s; slack for a loaded machine)
    assert len({a.server_id for a in online}) == 1


def test_the_id_is_the_same_on_the_next_run_and_differs_by_control_port(client) -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port_a = probe.getsockname()[1]
    ids = []
    for port in (port_a, port_a, 0):
        with _output(client, control_port=port) as out:
            client.request(out.discovery.port)
            found = client.first("response")
            assert found.control_port == out.server.port
            ids.append(found.server_id)
        client.gather(0.3)  # the offline notification
    assert ids[0] == ids[1] and ids[2] != ids[0]


def test_foreign_and_malformed_datagrams_get_no_answer(client) -> None:
    with _output(client, announce_to=None) as out:
        assert out.discovery is not None
        good = HEADER + struct.pack("<HB", 2, 0)
        for bad in (
            b"",
            b"hello",
            b"CPSCONTROL\0\0" + struct.pack("<HB", 2, 0),  # another protocol's magic
            HEADER + struct.pack("<HB", 1, 0),  # version 1
            HEADER + struct.pack("<HB", 2, 1) + bytes(19),  # a response from another server
            HEADER + struct.pack("<HB", 2, 7),  # no such type
        ):
            client.request(out.discovery.port, bad)
        assert client.gather(0.5) == []
        client.request(out.discovery.port, good)
        assert client.first("response").control_port == out.server.port
        assert out.discovery.stats.ignored == 6 and out.discovery.stats.requests == 1


def test_a_taken_discovery_port_leaves_the_control_session_working(client) -> None:
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # bound without SO_REUSEADDR
    holder.bind(("127.0.0.1", 0))
    try:
        with _output(client, port=holder.getsockname()[1]) as out:
            assert out.discovery is None
            assert out.discovery_error is not None
            assert "in use" in out.discovery_error and "control session still works" in (
                out.discovery_error
            )
            assert f"control port {out.server.port}" in out.discovery_error
            control = CpsClient(out.server.port)
            control.start_session()
            assert control.ok("/stream/subjects")["subjects"][0]["id"] == "avrig-7c1e"
            control.close()
    finally:
        holder.close()


def test_the_cli_turns_discovery_on_with_unreals_group_and_off_on_request() -> None:
    from avrig.commands.live import add_sink_arguments, metahuman_discovery_config

    parser = argparse.ArgumentParser()
    add_sink_arguments(parser)
    cfg = metahuman_discovery_config(parser.parse_args(["--metahuman-control"]))
    assert cfg is not None
    assert (cfg.host, cfg.port, cfg.group) == ("0.0.0.0", 27838, "239.255.137.139")
    assert cfg.announce_to == ("239.255.137.139", 27838)
    lan = metahuman_discovery_config(parser.parse_args(["--metahuman-control", "10.1.2.3:9"]))
    assert lan is not None and lan.interface == "10.1.2.3"
    off = parser.parse_args(["--metahuman-control", "--no-discovery"])
    assert metahuman_discovery_config(off) is None
    loop = parser.parse_args(["--metahuman-control", "127.0.0.1:0"])
    assert metahuman_discovery_config(loop) is None
