"""Advertise an emulated target on mDNS/DNS-SD as `_spmdaq._tcp.local.`.

`Advertiser(TargetAdvert(...))` is a context manager: it registers the service on enter
(after the usual mDNS probing, so the target is discoverable when `__enter__` returns) and
sends goodbye packets, unregisters and closes on exit. By default it runs on 127.0.0.1 only;
other interfaces are used only when passed explicitly. The TXT keys are documented in
docs/discovery.md and parsed by `spmdaq.discovery`.
"""

from __future__ import annotations

import ipaddress
import random
import re
import select
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from urllib.parse import urlsplit

from zeroconf import (
    DNSIncoming,
    DNSOutgoing,
    DNSQuestion,
    NonUniqueNameException,
    ServiceInfo,
    Zeroconf,
)

from spmdaq.discovery import DEFAULT_INTERFACES, SERVICE_TYPE, open_zeroconf, packed_address

TXT_VERSION = "1"

_SERIAL_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,39}")
_MAX_TXT_STRING = 255  # bytes per "key=value" string (RFC 6763 section 6.1)
_MDNS_GROUP_V4 = "224.0.0.251"
_MDNS_PORT = 5353
_TYPE_SRV, _CLASS_IN = 33, 1


class AdvertiseError(RuntimeError):
    """The service could not be registered (e.g. its name is already taken on the link)."""


@dataclass(frozen=True)
class TargetAdvert:
    """What a target announces about itself.

    `sample_rate_min`/`sample_rate_max` in S/s (Hz). `channels` are channel names (no commas).
    `url` is what a host opens, e.g. "tcp://127.0.0.1:5025"; its port is the SRV port.
    `can_endpoint` is the stage's CAN bus, e.g. "socketcand://127.0.0.1:29536/can0".
    `serial` names the instance ("spmdaq-<serial>"), so it must be unique on the link.
    """

    model: str
    serial: str
    protocol_version: int
    sample_rate_min: float
    sample_rate_max: float
    channels: tuple[str, ...]
    can_endpoint: str
    url: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(self.channels))
        if not _SERIAL_RE.fullmatch(self.serial):
            raise ValueError(f"serial {self.serial!r}: use 1-40 of A-Z a-z 0-9 _ -, "
                             "starting with a letter or digit")
        if not self.model:
            raise ValueError("model must not be empty")
        if isinstance(self.protocol_version, bool) or not isinstance(self.protocol_version, int) \
                or self.protocol_version < 0:
            raise ValueError(f"protocol_version {self.protocol_version!r} is not an int >= 0")
        if not 0 < self.sample_rate_min <= self.sample_rate_max:
            raise ValueError(f"sample-rate range {self.sample_rate_min!r}.."
                             f"{self.sample_rate_max!r} S/s is not 0 < min <= max")
        for name in self.channels:
            if not name or "," in name:
                raise ValueError(f"channel name {name!r}: must be non-empty, without commas")
        _ = self.port  # validates the URL
        self.to_txt()  # validates the TXT string lengths

    @property
    def instance_name(self) -> str:
        """The DNS-SD instance label, unique per serial number."""
        return f"spmdaq-{self.serial}"

    @property
    def port(self) -> int:
        """The TCP port of `url` (the SRV record's port)."""
        try:
            port = urlsplit(self.url).port
        except ValueError as exc:
            raise ValueError(f"url {self.url!r}: {exc}") from None
        if port is None:
            raise ValueError(f"url {self.url!r} has no port")
        return port

    def to_txt(self) -> dict[str, str]:
        """The TXT record as key -> value strings (keys and meaning: docs/discovery.md)."""
        txt = {
            "txtvers": TXT_VERSION,
            "model": self.model,
            "serial": self.serial,
            "proto": str(self.protocol_version),
            "rate_min": repr(float(self.sample_rate_min)),
            "rate_max": repr(float(self.sample_rate_max)),
            "channels": ",".join(self.channels),
            "can": self.can_endpoint,
            "url": self.url,
        }
        for key, value in txt.items():
            if len(f"{key}={value}".encode()) > _MAX_TXT_STRING:
                raise ValueError(f"TXT {key}=... is longer than {_MAX_TXT_STRING} bytes")
        return txt


def service_info(advert: TargetAdvert, interfaces: Sequence[str] = DEFAULT_INTERFACES,
                 *, service_type: str = SERVICE_TYPE) -> ServiceInfo:
    """The zeroconf record set for `advert`, with A/AAAA records for exactly `interfaces`."""
    if isinstance(interfaces, str) or not interfaces:
        raise ValueError("interfaces must be a non-empty sequence of IP address strings")
    host = advert.serial.lower().replace("_", "-")
    return ServiceInfo(
        service_type,
        f"{advert.instance_name}.{service_type}",
        port=advert.port,
        properties=advert.to_txt(),
        server=f"spmdaq-{host}.local.",
        addresses=[packed_address(a) for a in interfaces],
    )


def name_in_use(name: str, interfaces: Sequence[str] = DEFAULT_INTERFACES,
                wait: float = 0.25) -> bool:
    """True if some responder answers for service `name` on one of the IPv4 `interfaces`.

    A one-shot (legacy unicast) SRV query from an ephemeral port: responders must answer it
    by unicast to that port at once. `wait` is in seconds. IPv6 interfaces are not asked.
    """
    # zeroconf's own probes are QU questions answered by unicast to port 5353; on one host
    # every mDNS socket shares 127.0.0.1:5353 and the kernel hands such an answer to one of
    # them, often another instance's, so a duplicate on the same host can go unnoticed.
    socks = []
    try:
        for address in interfaces:
            if ipaddress.ip_address(address).version != 4:
                continue
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(sock)
            sock.bind((address, 0))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(address))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
        if not socks:
            return False
        query = DNSOutgoing(0, multicast=False, id_=random.randint(1, 0xFFFF))
        query.add_question(DNSQuestion(name, _TYPE_SRV, _CLASS_IN))
        packets = query.packets()
        deadline = time.monotonic() + wait
        for attempt in range(2):  # a repeat halfway, in case one datagram was dropped
            for sock in socks:
                for packet in packets:
                    sock.sendto(packet, (_MDNS_GROUP_V4, _MDNS_PORT))
            until = deadline - wait / 2 if attempt == 0 else deadline
            while (remaining := until - time.monotonic()) > 0:
                readable, _, _ = select.select(socks, [], [], remaining)
                for sock in readable:
                    data, _ = sock.recvfrom(9000)
                    incoming = DNSIncoming(data)
                    if incoming.valid and incoming.id == query.id and any(
                            r.name.lower() == name.lower() for r in incoming.answers()):
                        return True
        return False
    finally:
        for sock in socks:
            sock.close()


class Advertiser:
    """Registers `advert` on enter, unregisters (goodbye packets) and closes on exit.

    Raises `AdvertiseError` on enter if another responder already owns the instance name
    (a target with the same serial number, compared case-insensitively as DNS does, is
    advertised): first `name_in_use` asks (0.25 s), then zeroconf's standard probing runs.
    """

    def __init__(self, info: TargetAdvert, interfaces: Sequence[str] = DEFAULT_INTERFACES,
                 *, service_type: str = SERVICE_TYPE):
        self.advert = info
        self.interfaces = tuple(interfaces)
        self.service_info = service_info(info, self.interfaces, service_type=service_type)
        self._zc: Zeroconf | None = None

    @property
    def name(self) -> str:
        """The full service name, e.g. "spmdaq-SN1._spmdaq._tcp.local."."""
        return self.service_info.name

    @property
    def zeroconf(self) -> Zeroconf | None:
        """The running Zeroconf instance while registered, else None."""
        return self._zc

    def __enter__(self) -> Advertiser:
        if self._zc is not None:
            raise RuntimeError("Advertiser is already registered")
        if name_in_use(self.name, self.interfaces):
            raise AdvertiseError(f"{self.name} is already advertised (duplicate serial "
                                 f"{self.advert.serial!r})")
        zc = open_zeroconf(self.interfaces)
        try:
            zc.register_service(self.service_info)
        except NonUniqueNameException:
            zc.close()
            raise AdvertiseError(f"{self.name} is already advertised (duplicate serial "
                                 f"{self.advert.serial!r})") from None
        except BaseException:
            zc.close()
            raise
        self._zc = zc
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        zc, self._zc = self._zc, None
        if zc is None:
            return
        try:
            zc.unregister_service(self.service_info)
        finally:
            zc.close()

