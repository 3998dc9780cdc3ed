"""The Live Link Face control session Unreal 5.6's MetaHuman Live Link source needs.

Unreal's ``LiveLinkFaceSource`` takes the UDP packets of :class:`~inference.outputs.
MetaHumanLinkSender` only after a control session: Unreal (``FLiveLinkFaceControl``) opens a
TCP connection to the app and speaks the Capture Protocol Stack (CPS) control protocol
(``FControlMessenger``). This module is that app side for avrig's one subject: it listens on
a TCP port, answers the session, server information and subject requests, and on
start-streaming points the sender at the requesting peer's address and the UDP port it asked
for, until stop-streaming, stop-session, a disconnect or a silent peer.

The wire format (docs/live_outputs.md, from Unreal's ``ControlPacket.cpp``,
``ControlMessage.cpp``, ``Constants.cpp``, ``ControlRequest.cpp``, ``ControlResponse.cpp``,
``ControlMessenger.h``): each message is ``"CPSCONTROL\\0"`` (11 bytes), ``uint16`` version
(1), ``uint32`` payload length, then that many bytes of UTF-8 JSON, integers in the host
order Unreal's platforms share (little-endian). The JSON is an envelope ``sessionId``,
``addressPath``, ``transactionId``, ``timestamp`` (ms since 1970), ``type`` (request,
response or update), optional ``body`` and, in an error response, ``error`` {``name``,
``description``}. A response echoes the request's address path, transaction id and session
id (Unreal compares the session id with its own, which is ``"handshake"`` until the
start-session response's body gives it the real one).

Threads: one accepts connections, one per connection reads and answers its requests; each
closes within ``poll_s`` of :meth:`MetaHumanControlServer.close`. Nothing here runs on the
live pipeline's thread: the sender's destination is swapped between frames
(:meth:`~inference.outputs.MetaHumanLinkSender.stream_to`).
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import platform
import socket
import struct
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

from inference.metahuman_discovery import (
    MetaHumanDiscoveryConfig,
    MetaHumanDiscoveryServer,
    stable_server_id,
)
from inference.outputs import (
    LiveFrame,
    MetaHumanLinkConfig,
    MetaHumanLinkSender,
    OutputError,
    _check_port,
)

# Live Link Face's control port: Unreal's source settings start with it (Port = 14785).
METAHUMAN_CONTROL_DEFAULT_PORT = 14785
CPS_MAGIC = b"CPSCONTROL\x00"
CPS_VERSION = 1
_HEADER = struct.Struct("<11sHI")  # magic, version, payload length: 17 bytes
# Unreal sends a keep-alive every 5 s and gives up after 3 unanswered; a peer silent for
# three intervals is gone (a pulled cable sends no FIN).
KEEP_ALIVE_INTERVAL_S = 5.0

# Address paths (Constants.cpp, CPS::AddressPaths)
KEEP_ALIVE = "/session/keep-alive"
START_SESSION = "/session/start"
STOP_SESSION = "/session/stop"
SERVER_INFORMATION = "/information"
STREAMING_SUBJECTS = "/stream/subjects"
START_STREAMING = "/stream/start"
STOP_STREAMING = "/stream/stop"

# Error names (Constants.cpp, CPS::ErrorNames)
UNSUPPORTED_VERSION = "unsupportedProtocolVersion"
REQUEST_FAILED = "requestFailed"
PARSING_FAILED = "parsingRequestFailed"
NOT_SUPPORTED = "notSupported"
NO_SESSION = "noSession"
MISSING_BODY = "missingBody"

_PLATFORM_NAMES = {"Linux": "linux", "Windows": "windows", "Darwin": "macOS"}


def _software_version() -> str:
    from avrig import __version__

    return __version__


@dataclass(frozen=True)
class MetaHumanControlConfig:
    """Where the control server listens and what it says about itself and its subject.

    ``host``: the interface (``0.0.0.0``, every IPv4 interface, since Unreal usually runs on
    another machine; Unreal's source only takes an IPv4 address). ``port``: the TCP port
    to type into Unreal's Live Link Face source (default Live Link Face's, 14785; 0 picks
    a free one, see :attr:`MetaHumanControlServer.port`). ``subject_name`` is the name
    Unreal shows (it may override it); the subject's id and control names are the
    sender's (:class:`~inference.outputs.MetaHumanLinkConfig`), so the packets match.
    ``animation_version``: the ``version`` of the subject's animation metadata (Unreal
    passes it on as the ``MHFDSVersion`` property). ``idle_timeout_s``: a session that
    sends nothing for this long is closed (three of Unreal's keep-alive intervals).
    ``server_id``: a UUID; empty (the default) makes it from the host name and the bound
    port (:func:`~inference.metahuman_discovery.stable_server_id`), so it survives restarts.

    Raises:
        OutputError: a bad port or server id, an empty name or a timeout that is not
            positive.
    """

    host: str = "0.0.0.0"
    port: int = METAHUMAN_CONTROL_DEFAULT_PORT
    server_name: str = field(default_factory=lambda: f"avrig on {socket.gethostname()}")
    server_id: str = ""
    subject_name: str = "avrig"
    animation_version: int = 1
    idle_timeout_s: float = 3 * KEEP_ALIVE_INTERVAL_S
    max_payload_bytes: int = 1 << 20
    poll_s: float = 0.1

    def __post_init__(self) -> None:
        if self.port != 0:
            _check_port(self.port, "MetaHuman control")
        if not self.server_name or not self.subject_name:
            raise OutputError(
                "the server and subject names must not be empty.", hint="Use 'avrig'."
            )
        if not (self.idle_timeout_s > 0 and self.poll_s > 0 and self.max_payload_bytes > 0):
            raise OutputError(
                "idle_timeout_s, poll_s and max_payload_bytes must be positive.",
                hint="Keep the defaults.",
            )
        if self.server_id:
            try:
                uuid.UUID(self.server_id)
            except ValueError:
                raise OutputError(
                    f"server id {self.server_id!r} is not a UUID.",
                    hint="Leave it empty: avrig makes one from the host name and port.",
                ) from None


@dataclass
class ControlStats:
    """Counts of one control server: connections, requests, error responses, streams."""

    connections: int = 0
    requests: int = 0
    errors: int = 0
    streams_started: int = 0
    last_error: str | None = None


# ---------------------------------------------------------------------------------------------
# Framing: header + JSON payload


def encode_message(message: dict[str, Any]) -> bytes:
    """One control packet: the header, then ``message`` as compact UTF-8 JSON."""
    payload = json.dumps(message, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    return _HEADER.pack(CPS_MAGIC, CPS_VERSION, len(payload)) + payload


class _Closed(Exception):
    """The peer closed the connection, went silent, or the server is closing."""


class _RequestError(Exception):
    """A request that gets an error response; ``fatal``: the stream is out of step, so the
    connection closes after the response."""

    def __init__(self, name: str, description: str, *, fatal: bool = False) -> None:
        super().__init__(description)
        self.name = name
        self.description = description
        self.fatal = fatal


@dataclass(frozen=True)
class ControlRequest:
    """One request's envelope, checked."""

    session_id: str
    address_path: str
    transaction_id: int
    body: dict[str, Any] | None


def _envelope_echo(payload: Any) -> tuple[str, str, int]:
    """Whatever of sessionId, addressPath and transactionId a bad request carried, for
    its error response ("" and 0 for what is missing)."""
    if not isinstance(payload, dict):
        return "", "", 0
    sid, path, tid = (
        payload.get("sessionId"),
        payload.get("addressPath"),
        payload.get("transactionId"),
    )
    if isinstance(tid, bool) or not isinstance(tid, int) or not 0 <= tid < 1 << 32:
        tid = 0
    return (sid if isinstance(sid, str) else "", path if isinstance(path, str) else "", tid)


def parse_request(payload: Any) -> ControlRequest:
    """The checked envelope of a decoded JSON payload.

    Raises:
        _RequestError: a field missing or of the wrong type, or not a request.
    """
    if not isinstance(payload, dict):
        raise _RequestError(PARSING_FAILED, "the payload is not a JSON object")
    for key, kind in (("sessionId", str), ("addressPath", str), ("type", str)):
        if not isinstance(payload.get(key), kind):
            raise _RequestError(PARSING_FAILED, f"missing or non-string key: {key}")
    tid = payload.get("transactionId")
    if isinstance(tid, bool) or not isinstance(tid, int) or not 0 <= tid < 1 << 32:
        raise _RequestError(PARSING_FAILED, "transactionId must be an integer in 0..2^32-1")
    ts = payload.get("timestamp")
    if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not math.isfinite(ts):
        raise _RequestError(PARSING_FAILED, "missing or non-numeric key: timestamp")
    if payload["type"] != "request":
        raise _RequestError(PARSING_FAILED, f"type {payload['type']!r}: a server takes requests")
    body = payload.get("body")
    if body is not None and not isinstance(body, dict):
        raise _RequestError(PARSING_FAILED, "body must be a JSON object")
    return ControlRequest(payload["sessionId"], payload["addressPath"], tid, body)


def _response(
    session_id: str,
    address_path: str,
    transaction_id: int,
    body: dict[str, Any] | None = None,
    error: tuple[str, str] | None = None,
) -> dict[str, Any]:
    message: dict[str, Any] = {
        "sessionId": session_id,
        "addressPath": address_path,
        "transactionId": transaction_id,
        "timestamp": time.time_ns() // 1_000_000,
        "type": "response",
    }
    if body is not None:
        message["body"] = body
    if error is not None:
        message["error"] = {"name": error[0], "description": error[1]}
    return message


# ---------------------------------------------------------------------------------------------
# One connection


class _Connection:
    """One peer's TCP connection and its session: reads requests, answers them in order."""

    def __init__(self, server: MetaHumanControlServer, sock: socket.socket) -> None:
        self.server = server
        self.sock = sock
        self.peer_host = str(sock.getpeername()[0])
        self.session_id: str | None = None
        self._last_rx = time.monotonic()
        self._handlers = {
            START_SESSION: self._start_session,
            STOP_SESSION: self._stop_session,
            KEEP_ALIVE: lambda _req: None,
            SERVER_INFORMATION: lambda _req: self.server.information(),
            STREAMING_SUBJECTS: lambda _req: self.server.subjects(),
            START_STREAMING: self._start_streaming,
            STOP_STREAMING: self._stop_streaming,
        }

    def run(self) -> None:
        try:
            while True:
                self._serve_one()
        except (_Closed, OSError):
            pass
        finally:
            self.server.release_stream(self)
            self.sock.close()
            self.server.forget(self)

    # Reading

    def _recv_exact(self, n: int) -> bytes:
        chunks, got = [], 0
        cfg = self.server.config
        while got < n:
            if self.server.closing:
                raise _Closed
            try:
                chunk = self.sock.recv(min(n - got, 65536))
            except TimeoutError:
                if time.monotonic() - self._last_rx > cfg.idle_timeout_s:
                    raise _Closed from None
                continue
            if not chunk:
                raise _Closed
            self._last_rx = time.monotonic()
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)

    def _serve_one(self) -> None:
        magic, version, length = _HEADER.unpack(self._recv_exact(_HEADER.size))
        echo: tuple[str, str, int] = ("", "", 0)
        try:
            if magic != CPS_MAGIC:
                raise _RequestError(PARSING_FAILED, "header doesn't match CPSCONTROL", fatal=True)
            if length > self.server.config.max_payload_bytes:
                raise _RequestError(
                    PARSING_FAILED, f"payload of {length} bytes is too large", fatal=True
                )
            raw = self._recv_exact(length)
            try:
                payload = json.loads(raw.decode("utf-8"))
            except (UnicodeDecodeError, ValueError):
                raise _RequestError(PARSING_FAILED, "payload is not UTF-8 JSON") from None
            echo = _envelope_echo(payload)
            if version != CPS_VERSION:
                raise _RequestError(UNSUPPORTED_VERSION, f"version {version}; this server speaks 1")
            request = parse_request(payload)
            body = self._dispatch(request)
        except _RequestError as exc:
            self.server.count_error(f"{exc.name}: {exc.description}")
            self._send(_response(*echo, error=(exc.name, exc.description)))
            if exc.fatal:
                raise _Closed from None
            return
        self._send(
            _response(request.session_id, request.address_path, request.transaction_id, body)
        )

    def _send(self, message: dict[str, Any]) -> None:
        self.sock.sendall(encode_message(message))

    # Requests

    def _dispatch(self, request: ControlRequest) -> dict[str, Any] | None:
        self.server.count_request()
        handler = self._handlers.get(request.address_path)
        if handler is None:
            raise _RequestError(NOT_SUPPORTED, f"no such request: {request.address_path}")
        if request.address_path != START_SESSION and (
            self.session_id is None or request.session_id != self.session_id
        ):
            raise _RequestError(NO_SESSION, "start a session first (/session/start)")
        return handler(request)

    def _start_session(self, _request: ControlRequest) -> dict[str, Any]:
        self.session_id = str(uuid.uuid4())
        return {"sessionId": self.session_id}

    def _stop_session(self, _request: ControlRequest) -> None:
        self.server.release_stream(self)
        self.session_id = None

    def _start_streaming(self, request: ControlRequest) -> None:
        body = request.body
        if body is None:
            raise _RequestError(MISSING_BODY, "start streaming needs streamPort and subjects")
        port = body.get("streamPort")
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise _RequestError(PARSING_FAILED, "streamPort must be an integer in 1..65535")
        subjects = body.get("subjects")
        if not isinstance(subjects, list) or not all(
            isinstance(s, dict) and isinstance(s.get("id"), str) for s in subjects
        ):
            raise _RequestError(PARSING_FAILED, "subjects must be a list of {id, name}")
        ours = self.server.subject_id
        if ours not in [s["id"] for s in subjects]:
            raise _RequestError(REQUEST_FAILED, f"unknown subject; this server streams {ours!r}")
        self.server.claim_stream(self, self.peer_host, port)

    def _stop_streaming(self, request: ControlRequest) -> None:
        ids = (request.body or {}).get("subjectIds")
        if ids is not None and not (isinstance(ids, list) and all(isinstance(i, str) for i in ids)):
            raise _RequestError(PARSING_FAILED, "subjectIds must be a list of strings")
        if ids is None or self.server.subject_id in ids:
            self.server.release_stream(self)


# ---------------------------------------------------------------------------------------------
# The server


class MetaHumanControlServer:
    """Serves Live Link Face control sessions for one :class:`MetaHumanLinkSender`.

    Opening binds the port and starts the accept thread; :meth:`close` (or leaving the
    ``with`` block) stops streaming and closes every connection. One stream at a time: the
    latest start-streaming wins, and a session's stop or disconnect ends the stream only if
    it is that session's.

    Raises:
        OutputError: the port is in use or not ours to bind (at construction).
    """

    def __init__(self, config: MetaHumanControlConfig, sender: MetaHumanLinkSender) -> None:
        self.config = config
        self.sender = sender
        self.stats = ControlStats()
        self.closing = False
        self._lock = threading.Lock()
        self._owner: _Connection | None = None
        self._connections: dict[_Connection, threading.Thread] = {}
        self._listener = self._bind()
        self.port = int(self._listener.getsockname()[1])
        self.server_id = config.server_id or stable_server_id(self.port)
        self._accept_thread = threading.Thread(
            target=self._accept_loop, name="metahuman-control", daemon=True
        )
        self._accept_thread.start()

    def _bind(self) -> socket.socket:
        cfg = self.config
        try:
            sock = socket.create_server((cfg.host, cfg.port))
        except OSError as exc:
            where = f"{cfg.host}:{cfg.port}"
            if exc.errno == errno.EADDRINUSE:
                raise OutputError(
                    f"the MetaHuman control port {where} is in use (another Live Link Face "
                    "server or avrig?).",
                    hint="Stop the other program or pick a free port: --metahuman-control PORT.",
                ) from None
            if exc.errno == errno.EACCES:
                raise OutputError(
                    f"no permission to listen on {where}.", hint="Use a port above 1023."
                ) from None
            raise OutputError(
                f"cannot listen on {where} for MetaHuman control ({exc}).",
                hint="Give an address of this machine, or 0.0.0.0 for every interface.",
            ) from None
        sock.settimeout(cfg.poll_s)
        return sock

    # What the server says

    @property
    def subject_id(self) -> str:
        return self.sender.config.subject_id

    def information(self) -> dict[str, Any]:
        """The /information body: every field Unreal's parser requires. avrig serves no
        take export, so ``exportPort`` is 0."""
        return {
            "id": self.server_id,
            "name": self.config.server_name,
            "model": "avrig",
            "platformName": _PLATFORM_NAMES.get(platform.system(), platform.system().lower()),
            "platformVersion": platform.release(),
            "softwareName": "avrig",
            "softwareVersion": _software_version(),
            "exportPort": 0,
        }

    def subjects(self) -> dict[str, Any]:
        """The /stream/subjects body: the sender's one subject, its controls in packet order."""
        return {
            "subjects": [
                {
                    "id": self.subject_id,
                    "name": self.config.subject_name,
                    "animationMetadata": {
                        "type": "arkit",
                        "version": self.config.animation_version,
                        "controls": list(self.sender.config.control_names),
                    },
                }
            ]
        }

    # The stream

    def claim_stream(self, owner: _Connection, host: str, port: int) -> None:
        try:
            with self._lock:
                self.sender.stream_to(host, port)
                self._owner = owner
                self.stats.streams_started += 1
        except OutputError as exc:
            raise _RequestError(REQUEST_FAILED, exc.message) from None

    def release_stream(self, owner: _Connection) -> None:
        with self._lock:
            if self._owner is owner:
                self.sender.stop_streaming()
                self._owner = None

    # Bookkeeping (connection threads)

    def count_request(self) -> None:
        with self._lock:
            self.stats.requests += 1

    def count_error(self, text: str) -> None:
        with self._lock:
            self.stats.errors += 1
            self.stats.last_error = text

    def forget(self, conn: _Connection) -> None:
        with self._lock:
            self._connections.pop(conn, None)

    def _accept_loop(self) -> None:
        while not self.closing:
            try:
                sock, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return  # the listener was closed
            sock.settimeout(self.config.poll_s)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                conn = _Connection(self, sock)
            except OSError:  # the peer left before we asked its address
                sock.close()
                continue
            thread = threading.Thread(target=conn.run, name="metahuman-session", daemon=True)
            with self._lock:
                self._connections[conn] = thread
                self.stats.connections += 1
            thread.start()

    def close(self) -> None:
        """Stop streaming, close every connection and the port; waits for the threads."""
        self.closing = True
        self._accept_thread.join(timeout=5.0)
        self._listener.close()
        with self._lock:
            threads = list(self._connections.values())
        for thread in threads:
            thread.join(timeout=5.0)
        self.sender.stop_streaming()

    def __enter__(self) -> MetaHumanControlServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ControlledMetaHumanOutput:
    """A live output: a MetaHuman Live Link sender that waits for Unreal's control session,
    the server that runs it and, with ``discovery``, the discovery server that lists it in
    Unreal's Live Link Face panel (``avrig live --metahuman-control``). ``send`` sends the
    frame if a session asked for the stream, else counts it in ``sender.held``.

    Discovery is an aid, not a requirement: if its port is taken the output still opens,
    ``discovery`` is None and ``discovery_error`` says why and what still works.

    Raises:
        OutputError: the control port is in use, or a bad config.
    """

    def __init__(
        self,
        control: MetaHumanControlConfig | None = None,
        link: MetaHumanLinkConfig | None = None,
        discovery: MetaHumanDiscoveryConfig | None = None,
    ) -> None:
        link = link if link is not None else MetaHumanLinkConfig()
        if not link.wait_for_control:
            link = dataclasses.replace(link, wait_for_control=True)
        self.sender = MetaHumanLinkSender(link)
        self.discovery: MetaHumanDiscoveryServer | None = None
        self.discovery_error: str | None = None
        try:
            self.server = MetaHumanControlServer(
                control if control is not None else MetaHumanControlConfig(), self.sender
            )
        except BaseException:
            self.sender.close()
            raise
        if discovery is not None:
            try:
                self.discovery = MetaHumanDiscoveryServer(
                    discovery,
                    server_id=self.server.server_id,
                    server_name=self.server.config.server_name,
                    control_port=self.server.port,
                    control_host=self.server.config.host,
                )
            except OutputError as exc:
                self.discovery_error = str(exc)
            except BaseException:
                self.server.close()
                self.sender.close()
                raise
        self.stats = self.sender.stats

    def send(self, frame: LiveFrame) -> None:
        self.sender.send(frame)

    def close(self) -> None:
        if self.discovery is not None:
            self.discovery.close()
        self.server.close()
        self.sender.close()

    def __enter__(self) -> ControlledMetaHumanOutput:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
