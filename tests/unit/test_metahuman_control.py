"""The Live Link Face control session (Unreal 5.6's MetaHuman Live Link source) over loopback.

The client here is written from docs/live_outputs.md ("Control session"), as Unreal's
``FControlMessenger`` speaks it, not from the server's encoder: its own header packing and
JSON, and Unreal's checks on each response (same address path and transaction id, the
session id it holds, an ``error`` object on failure, no body where Unreal wants none).
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import time
from typing import Any

import numpy as np
import pytest

from fitting.arkit import BLENDSHAPE_NAMES
from inference.metahuman_control import (
    ControlledMetaHumanOutput,
    MetaHumanControlConfig,
    MetaHumanControlServer,
)
from inference.outputs import MetaHumanLinkConfig, MetaHumanLinkSender, OutputError
from tests.unit.test_outputs import decode_metahuman, frame_values, make_frame

MAGIC = b"CPSCONTROL\0"


class CpsClient:
    """What Unreal's FLiveLinkFaceControl does, one request at a time."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=3.0)
        self.session_id = "handshake"
        self.next_tid = 0

    def close(self) -> None:
        self.sock.close()

    def send_raw(self, payload: bytes, *, version: int = 1, magic: bytes = MAGIC) -> None:
        self.sock.sendall(magic + struct.pack("<HI", version, len(payload)) + payload)

    def _exact(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("server closed the connection")
            data += chunk
        return data

    def receive(self) -> dict[str, Any]:
        head = self._exact(17)
        assert head[:11] == MAGIC
        version, length = struct.unpack("<HI", head[11:])
        assert version == 1
        message = json.loads(self._exact(length).decode("utf-8"))
        for key in ("sessionId", "addressPath", "transactionId", "timestamp", "type"):
            assert key in message, f"response lacks {key}"
        assert message["type"] == "response"
        if "error" in message:
            assert set(message["error"]) == {"name", "description"}
        return message

    def request(self, path: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
        self.next_tid += 1
        message: dict[str, Any] = {
            "sessionId": self.session_id,
            "addressPath": path,
            "transactionId": self.next_tid,
            "timestamp": int(time.time() * 1000),
            "type": "request",
        }
        if body is not None:
            message["body"] = body
        self.send_raw(json.dumps(message).encode("utf-8"))
        response = self.receive()
        assert response["addressPath"] == path and response["transactionId"] == self.next_tid
        assert response["sessionId"] == self.session_id
        return response

    def ok(self, path: str, body: dict[str, Any] | None = None) -> dict[str, Any] | None:
        response = self.request(path, body)
        assert "error" not in response, response
        return response.get("body")

    def start_session(self) -> None:
        body = self.ok("/session/start")
        assert body is not None and isinstance(body["sessionId"], str)
        assert body["sessionId"] not in ("", "handshake")
        self.session_id = body["sessionId"]


@pytest.fixture
def udp_rx():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    yield rx
    rx.close()


def _output(**control: Any) -> ControlledMetaHumanOutput:
    link = MetaHumanLinkConfig(subject_id="avrig-7c1e", fps=50, timecode="from_start")
    cfg = MetaHumanControlConfig(host="127.0.0.1", port=0, server_name="test rig", **control)
    return ControlledMetaHumanOutput(cfg, link)


def _session_until_streaming(client: CpsClient, stream_port: int) -> dict[str, Any]:
    client.start_session()
    info = client.ok("/information")
    assert info is not None
    for key in ("id", "name", "model", "platformName", "platformVersion", "softwareName",
                "softwareVersion"):  # fmt: skip
        assert isinstance(info[key], str), key
    assert isinstance(info["exportPort"], int) and info["name"] == "test rig"
    body = client.ok("/stream/subjects")
    assert body is not None and len(body["subjects"]) == 1
    subject = body["subjects"][0]
    assert client.ok("/stream/start", {"streamPort": stream_port, "subjects": [
        {"id": subject["id"], "name": "Performer"}]}) is None  # fmt: skip
    return subject


def _drain(rx: socket.socket) -> list[bytes]:
    rx.settimeout(0.2)
    out = []
    try:
        while True:
            out.append(rx.recv(4096))
    except TimeoutError:
        pass
    rx.settimeout(2.0)
    return out


def test_a_whole_session_streams_the_announced_subject_stops_and_reconnects(udp_rx) -> None:
    with _output() as out:
        for k in range(3):
            out.send(make_frame(k))  # before any session: held, not sent
        assert out.sender.held == 3 and out.stats.datagrams == 0

        client = CpsClient(out.server.port)
        subject = _session_until_streaming(client, udp_rx.getsockname()[1])
        meta = subject["animationMetadata"]
        assert subject["id"] == "avrig-7c1e" and subject["name"] == "avrig"
        assert meta["type"] == "arkit" and isinstance(meta["version"], int)
        assert meta["controls"] == list(BLENDSHAPE_NAMES)

        for k in range(5):
            out.send(make_frame(k))
        packets = [decode_metahuman(udp_rx.recv(4096)) for _ in range(5)]
        for k, p in enumerate(packets):
            assert p["subject"] == subject["id"]  # Unreal drops packets of another id
            assert len(p["controls"]) == len(meta["controls"])  # ...or of another count
            np.testing.assert_allclose(p["controls"], frame_values(k), atol=0.5 / 65535 + 1e-9)

        assert client.ok("/session/keep-alive") is None
        assert client.ok("/stream/stop", {}) is None
        out.send(make_frame(5))
        assert _drain(udp_rx) == []
        assert client.ok("/session/stop") is None
        client.close()

        # Unreal reconnects (RestartConnection, or the next start) with a new connection
        rx2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx2.bind(("127.0.0.1", 0))
        rx2.settimeout(2.0)
        try:
            client = CpsClient(out.server.port)
            _session_until_streaming(client, rx2.getsockname()[1])
            out.send(make_frame(6))
            again = decode_metahuman(rx2.recv(4096))
            assert again["subject"] == "avrig-7c1e" and len(again["controls"]) == 52
            client.close()
        finally:
            rx2.close()
        assert out.server.stats.streams_started == 2 and out.server.stats.errors == 0


def test_a_disconnect_without_stop_ends_the_stream(udp_rx) -> None:
    with _output() as out:
        client = CpsClient(out.server.port)
        _session_until_streaming(client, udp_rx.getsockname()[1])
        out.send(make_frame(0))
        assert decode_metahuman(udp_rx.recv(4096))["subject"] == "avrig-7c1e"
        client.close()
        deadline = time.monotonic() + 2.0
        while out.sender.destination is not None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert out.sender.destination is None
        out.send(make_frame(1))
        assert _drain(udp_rx) == [] and out.sender.held == 1


def test_a_silent_peer_is_dropped_after_the_idle_timeout(udp_rx) -> None:
    with _output(idle_timeout_s=0.3) as out:
        client = CpsClient(out.server.port)
        _session_until_streaming(client, udp_rx.getsockname()[1])
        deadline = time.monotonic() + 3.0  # no keep-alive from here on
        while out.sender.destination is not None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert out.sender.destination is None
        with pytest.raises((ConnectionError, OSError)):
            client.request("/session/keep-alive")
        client.close()


def test_the_latest_start_wins_and_only_its_session_stops_the_stream(udp_rx) -> None:
    rx2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx2.bind(("127.0.0.1", 0))
    rx2.settimeout(2.0)
    with _output() as out:
        first, second = CpsClient(out.server.port), CpsClient(out.server.port)
        try:
            _session_until_streaming(first, udp_rx.getsockname()[1])
            _session_until_streaming(second, rx2.getsockname()[1])
            assert first.ok("/stream/stop", {"subjectIds": ["avrig-7c1e"]}) is None
            out.send(make_frame(0))
            assert decode_metahuman(rx2.recv(4096))["subject"] == "avrig-7c1e"
            assert _drain(udp_rx) == []
            assert second.ok("/stream/stop", {"subjectIds": ["avrig-7c1e"]}) is None
            assert out.sender.destination is None
        finally:
            first.close()
            second.close()
            rx2.close()


def _error(response: dict[str, Any]) -> str:
    assert "error" in response, response
    return response["error"]["name"]


def test_malformed_requests_get_an_error_response_and_the_server_carries_on(udp_rx) -> None:
    with _output() as out:
        client = CpsClient(out.server.port)
        assert _error(client.request("/information")) == "noSession"  # no session yet
        client.send_raw(b"{not json")
        assert _error(client.receive()) == "parsingRequestFailed"
        client.send_raw(json.dumps({"addressPath": "/session/start"}).encode())
        assert _error(client.receive()) == "parsingRequestFailed"
        client.send_raw(json.dumps({"sessionId": "handshake", "addressPath": "/session/start",
            "transactionId": 9, "timestamp": 0, "type": "request"}).encode(), version=2)  # fmt: skip
        reply = client.receive()
        assert _error(reply) == "unsupportedProtocolVersion" and reply["transactionId"] == 9
        client.start_session()  # the same connection still works
        assert _error(client.request("/take/list")) == "notSupported"
        assert _error(client.request("/stream/start")) == "missingBody"
        assert _error(client.request("/stream/start", {"streamPort": "x", "subjects": []})) == (
            "parsingRequestFailed"
        )
        bad = {"streamPort": udp_rx.getsockname()[1], "subjects": [{"id": "someone-else"}]}
        assert _error(client.request("/stream/start", bad)) == "requestFailed"
        assert out.sender.destination is None
        # a header out of step: an error response, then this connection closes
        client.send_raw(b"{}", magic=b"XXXXXXXXXXX")
        assert _error(client.receive()) == "parsingRequestFailed"
        with pytest.raises(ConnectionError):
            client.receive()
        client.close()
        # ...and the server still serves a whole session
        client = CpsClient(out.server.port)
        _session_until_streaming(client, udp_rx.getsockname()[1])
        out.send(make_frame(0))
        assert decode_metahuman(udp_rx.recv(4096))["subject"] == "avrig-7c1e"
        client.close()
        assert out.server.stats.errors == 9


def test_a_port_in_use_is_our_error_with_a_next_step() -> None:
    with _output() as out:
        sender = MetaHumanLinkSender(MetaHumanLinkConfig(wait_for_control=True))
        try:
            cfg = MetaHumanControlConfig(host="127.0.0.1", port=out.server.port)
            with pytest.raises(OutputError, match=r"in use.*--metahuman-control PORT"):
                MetaHumanControlServer(cfg, sender)
        finally:
            sender.close()


def test_the_cli_flag_opens_the_control_server_and_says_where() -> None:
    from avrig.commands.live import Outputs, add_sink_arguments

    parser = argparse.ArgumentParser()
    add_sink_arguments(parser)
    args = parser.parse_args(["--metahuman-control", "127.0.0.1:0"])
    assert parser.parse_args(["--metahuman-control"]).metahuman_control == ("0.0.0.0", 14785)
    assert parser.parse_args(["--metahuman-control", "15000"]).metahuman_control == (
        "0.0.0.0",
        15000,
    )
    with Outputs(args, fps=50) as outputs:
        port = outputs.metahuman_control.server.port
        assert any(f"127.0.0.1:{port}" in line for line in outputs.describe())
        # a loopback control address: no other machine could connect, so nothing announced
        assert outputs.metahuman_control.discovery is None
        assert any("discovery off" in line for line in outputs.describe())
        client = CpsClient(port)
        client.start_session()
        assert client.ok("/stream/subjects")["subjects"][0]["animationMetadata"]["controls"]
        client.close()
