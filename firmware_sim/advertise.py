"""Advertise an emulated target on mDNS/DNS-SD as `_spmdaq._tcp.local.`.

`Advertiser(TargetAdvert(...))` is a context manager: it registers the service on enter
(after the usual mDNS probing, so the target is discoverable when `__enter__` returns) and
sends goodbye packets, unregisters and closes on exit. By default it runs on 127.0.0.1 only;
other interfaces are used only when passed explicitly. The TXT keys are documented in
docs/discovery.md and parsed by `spmdaq.discovery`.
"""

from __future__ import annotations

import ipaddress
import re
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from urllib.parse import urlsplit

from zeroconf import NonUniqueNameException, ServiceInfo, Zeroconf

SERVICE_TYPE = "_spmdaq._tcp.local."
TXT_VERSION = "1"
DEFAULT_INTERFACES: tuple[str, ...] = ("127.0.0.1",)

_SERIAL_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,39}")
_MAX_TXT_STRING = 255  # bytes per "key=value" string (RFC 6763 section 6.1)
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # Linux; absent from Python 3.11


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


def _packed_address(address: str) -> bytes:
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        raise ValueError(f"interface {address!r} is not an IP address") from None
    if ip.is_unspecified:
        raise ValueError(f"interface {address!r}: name the addresses to advertise on")
    return ip.packed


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
        addresses=[_packed_address(a) for a in interfaces],
    )


def _receive_only_joined_groups(zc: Zeroconf) -> None:
    # zeroconf's listen socket is bound to 0.0.0.0:5353. On Linux such a socket also receives
    # mDNS multicast arriving on interfaces it never joined (if any other socket joined there)
    # unless IP_MULTICAST_ALL is cleared; clearing it keeps us deaf to those interfaces.
    sock = getattr(getattr(zc, "engine", None), "_listen_socket", None)
    if sock is None or sock.family != socket.AF_INET:
        return
    try:
        sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
    except OSError:
        pass


def open_zeroconf(interfaces: Sequence[str] = DEFAULT_INTERFACES) -> Zeroconf:
    """A Zeroconf instance that sends and listens on exactly the given interface addresses."""
    for address in interfaces:
        _packed_address(address)
    zc = Zeroconf(interfaces=list(interfaces))
    _receive_only_joined_groups(zc)
    return zc


class Advertiser:
    """Registers `advert` on enter, unregisters (goodbye packets) and closes on exit.

    Raises `AdvertiseError` on enter if another responder already owns the instance name
    (a target with the same serial number is advertised on the link).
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
    def registered(self) -> bool:
        return self._zc is not None

    def __enter__(self) -> Advertiser:
        if self._zc is not None:
            raise RuntimeError("Advertiser is already registered")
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

