"""Live Link Face discovery: how avrig appears in Unreal's list of Live Link Face servers.

Unreal's Live Link Face source panel (``FLiveLinkFaceDiscovery``, built on the Capture
Protocol Stack's ``FDiscoveryMessenger``) finds apps without an address typed in: it joins
the multicast group 239.255.137.139 on UDP port 27838, sends a discovery request there three
times at start and once every 3 s, lists every server that answers (its id, name, the
answer's source address and the control port it names) and drops one it has not heard
from for 6 s. A server may also say "online" or "offline" unasked (a notification).

This module is the server side, beside :class:`~inference.metahuman_control.
MetaHumanControlServer`: it answers each request with a response naming the control port,
and sends an online notification at start and every ``announce_interval_s`` and an offline
one at close. Wire format (docs/live_outputs.md, "Discovery", from Unreal's
``DiscoveryCommunication.cpp``, ``DiscoveryPacket.cpp``/``.h``, ``DiscoveryRequest.cpp``,
``DiscoveryResponse.cpp``, ``DiscoveryNotify.cpp``): ``"CPSDISCOVER\\0"`` (12 bytes),
``uint16`` version 2, ``uint8`` message type (0 request, 1 response, 2 notify), then for a
response the 16-byte server id, ``uint8`` name length, the UTF-8 name, ``uint16`` control
port, and for a notification the same and a ``uint8`` state (0 offline, 1 online); integers
little-endian (copied from memory on Unreal's platforms).

Answers leave from a second socket on an ephemeral port: Unreal ignores datagrams whose
source is one of its own addresses at port 27838 (its own requests looping back), which
would include avrig's if avrig ran on Unreal's machine and answered from 27838.

One thread receives and announces; it ends within ``poll_s`` of :meth:`close`. Nothing here
touches the live pipeline's thread.
"""

from __future__ import annotations

import errno
import ipaddress
import socket
import struct
import threading
import time
import uuid
from dataclasses import dataclass

from inference.outputs import OutputError, _check_port

DISCOVERY_GROUP = "239.255.137.139"  # DiscoveryCommunication.cpp, "according to the specification"
DISCOVERY_PORT = 27838
DISCOVERY_MAGIC = b"CPSDISCOVER\x00"
DISCOVERY_VERSION = 2  # DiscoveryPacket.cpp; Unreal drops any other
_HEADER = struct.Struct("<12sHB")  # magic, version, message type: 15 bytes
REQUEST, RESPONSE, NOTIFY = 0, 1, 2
OFFLINE, ONLINE = 0, 1
MAX_NAME_BYTES = 255  # the name's length is one byte
# Unreal re-asks every 3 s and forgets a server after 6 s of silence (LiveLinkFaceDiscovery.h)
UNREAL_REFRESH_S = 3.0
UNREAL_EXPIRY_S = 6.0

# Fixed, so an id made from the same host name and control port is the same on every run
_ID_NAMESPACE = uuid.UUID("5b1f0c8e-2a47-4d6b-9c3e-7f15a2d04e91")


def stable_server_id(control_port: int, hostname: str | None = None) -> str:
    """The server id avrig announces: a UUID made from the host name and the control port,
    so Unreal's list keeps one entry per avrig across restarts (Unreal tells servers apart
    by id) and two avrigs on one machine (two control ports) are two entries."""
    host = hostname if hostname is not None else socket.gethostname()
    return str(uuid.uuid5(_ID_NAMESPACE, f"avrig:{host}:{control_port}"))


@dataclass(frozen=True)
class MetaHumanDiscoveryConfig:
    """Where discovery listens and where it announces.

    ``host``/``port``: the UDP address to receive requests on (default every interface,
    Unreal's port 27838; tests give 127.0.0.1 and 0, a free port). ``group``: the multicast
    group to join on ``interface`` (the address of a local interface; 0.0.0.0 lets the OS
    pick the one of the default route), or None to join none. ``announce_to``: where the
    online and offline notifications go (default the group), None for none.
    ``announce_interval_s``: how often "online" is repeated, under Unreal's 6 s expiry so
    one lost datagram does not drop avrig from the list.

    Raises:
        OutputError: a bad port, group or interval.
    """

    host: str = "0.0.0.0"
    port: int = DISCOVERY_PORT
    group: str | None = DISCOVERY_GROUP
    interface: str = "0.0.0.0"
    announce_to: tuple[str, int] | None = (DISCOVERY_GROUP, DISCOVERY_PORT)
    announce_interval_s: float = 2.0
    poll_s: float = 0.1

    def __post_init__(self) -> None:
        if self.port != 0:
            _check_port(self.port, "MetaHuman discovery")
        if self.announce_to is not None:
            _check_port(self.announce_to[1], "MetaHuman discovery announce")
        if self.group is not None and not ipaddress.ip_address(self.group).is_multicast:
            raise OutputError(
                f"{self.group} is not a multicast group.",
                hint=f"Use Unreal's, {DISCOVERY_GROUP}, or None.",
            )
        if not (0 < self.announce_interval_s < UNREAL_EXPIRY_S and self.poll_s > 0):
            raise OutputError(
                f"announce_interval_s must be in (0, {UNREAL_EXPIRY_S}) s and poll_s positive.",
                hint="Keep the defaults.",
            )


@dataclass
class DiscoveryStats:
    """Counts of one discovery server."""

    requests: int = 0
    responses: int = 0
    notifications: int = 0
    ignored: int = 0
    send_errors: int = 0
    last_error: str | None = None


# ---------------------------------------------------------------------------------------------
# Packets


def _name_bytes(name: str) -> bytes:
    """The name as UTF-8, cut at a character boundary to fit its one-byte length."""
    raw = name.encode("utf-8")
    if len(raw) <= MAX_NAME_BYTES:
        return raw
    return raw[:MAX_NAME_BYTES].decode("utf-8", errors="ignore").encode("utf-8")


def encode_announcement(
    kind: int, server_id: uuid.UUID, name: str, control_port: int, state: int | None = None
) -> bytes:
    """A response (``kind`` RESPONSE) or a notification (NOTIFY, with ``state``)."""
    name_raw = _name_bytes(name)
    packet = (
        _HEADER.pack(DISCOVERY_MAGIC, DISCOVERY_VERSION, kind)
        + server_id.bytes
        + bytes([len(name_raw)])
        + name_raw
        + struct.pack("<H", control_port)
    )
    if kind == NOTIFY:
        assert state in (OFFLINE, ONLINE)
        packet += bytes([state])
    return packet


def is_request(packet: bytes) -> bool:
    """Whether a datagram is a discovery request of version 2 (Unreal's sends no payload)."""
    if len(packet) < _HEADER.size:
        return False
    magic, version, kind = _HEADER.unpack_from(packet)
    return magic == DISCOVERY_MAGIC and version == DISCOVERY_VERSION and kind == REQUEST


# ---------------------------------------------------------------------------------------------
# The server


class MetaHumanDiscoveryServer:
    """Answers Live Link Face discovery for one control server.

    ``control_host`` is where the control server listens: answers leave from that address
    (unless 0.0.0.0), since Unreal connects to the answer's source address.

    Raises:
        OutputError: the discovery port is taken (``in use``: the control session still
            works, by its address), the group cannot be joined, or no socket can be made.
    """

    def __init__(
        self,
        config: MetaHumanDiscoveryConfig,
        *,
        server_id: str,
        server_name: str,
        control_port: int,
        control_host: str = "0.0.0.0",
    ) -> None:
        self.config = config
        self.server_id = uuid.UUID(server_id)
        self.server_name = server_name
        self.control_port = control_port
        self.stats = DiscoveryStats()
        self._closing = threading.Event()
        self._rx = self._bind_receiver()
        try:
            self._tx = self._bind_sender(control_host)
        except BaseException:
            self._rx.close()
            raise
        self.port = int(self._rx.getsockname()[1])
        self._thread = threading.Thread(target=self._run, name="metahuman-discovery", daemon=True)
        self._thread.start()

    def _bind_receiver(self) -> socket.socket:
        cfg = self.config
        where = f"{cfg.host}:{cfg.port}"
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # Unreal binds 27838 as reusable too, so both can run on one machine; a program
            # that bound it exclusively makes this bind fail (EADDRINUSE) below.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((cfg.host, cfg.port))
            if cfg.group is not None:
                mreq = socket.inet_aton(cfg.group) + socket.inet_aton(cfg.interface)
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            sock.settimeout(cfg.poll_s)
        except OSError as exc:
            sock.close()
            if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                raise OutputError(
                    f"the MetaHuman discovery port {where} is in use by another program, so "
                    f"avrig will not appear in Unreal's Live Link Face server list; the "
                    f"control session still works.",
                    hint=f"Type this machine's address and control port {self.control_port} "
                    "in Unreal's Live Link Face source, or stop the other program "
                    "(--no-discovery silences this).",
                ) from None
            raise OutputError(
                f"cannot receive MetaHuman discovery on {where} (group {cfg.group}): {exc}; "
                "the control session still works.",
                hint=f"Type this machine's address and control port {self.control_port} in "
                "Unreal's source, or check the network has a multicast route.",
            ) from None
        return sock

    def _bind_sender(self, control_host: str) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((control_host, 0))
            # One hop: Unreal's subnet. A notification to the group stays on the LAN.
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            if self.config.interface != "0.0.0.0":
                sock.setsockopt(
                    socket.IPPROTO_IP,
                    socket.IP_MULTICAST_IF,
                    socket.inet_aton(self.config.interface),
                )
        except OSError as exc:
            sock.close()
            raise OutputError(
                f"cannot send MetaHuman discovery answers from {control_host} ({exc}).",
                hint="Give the control session an address of this machine, or 0.0.0.0.",
            ) from None
        return sock

    # What is sent

    def _send(self, packet: bytes, to: tuple[str, int]) -> bool:
        try:
            self._tx.sendto(packet, to)
        except OSError as exc:  # no route (cable out, no multicast route): try again later
            self.stats.send_errors += 1
            self.stats.last_error = f"to {to[0]}:{to[1]}: {exc}"
            return False
        return True

    def _announce(self, state: int) -> None:
        if self.config.announce_to is None:
            return
        packet = encode_announcement(
            NOTIFY, self.server_id, self.server_name, self.control_port, state
        )
        if self._send(packet, self.config.announce_to):
            self.stats.notifications += 1

    def _answer(self, to: tuple[str, int]) -> None:
        self.stats.requests += 1
        packet = encode_announcement(RESPONSE, self.server_id, self.server_name, self.control_port)
        if self._send(packet, to):
            self.stats.responses += 1

    def _run(self) -> None:
        next_announce = time.monotonic()
        while not self._closing.is_set():
            if time.monotonic() >= next_announce:
                self._announce(ONLINE)
                next_announce = time.monotonic() + self.config.announce_interval_s
            try:
                packet, peer = self._rx.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return  # the socket was closed
            if is_request(packet):
                self._answer((str(peer[0]), int(peer[1])))
            else:  # another server's answer, our own notification looping back, noise
                self.stats.ignored += 1

    def close(self) -> None:
        """Say "offline", stop the thread and close both sockets."""
        if self._closing.is_set():
            return
        self._closing.set()
        self._thread.join(timeout=5.0)
        self._announce(OFFLINE)
        self._rx.close()
        self._tx.close()

    def __enter__(self) -> MetaHumanDiscoveryServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
