"""Find SPM targets advertised as `_spmdaq._tcp.local.` (mDNS/DNS-SD, python-zeroconf).

`discover()` browses for `timeout` seconds on the given interface addresses (127.0.0.1 by
default) and returns every target resolved in that window, sorted by model and serial.
TXT keys are described in docs/discovery.md; a target with missing or garbled TXT values is
still listed, with those fields set to None and the raw TXT in `txt`.
"""

from __future__ import annotations

import ipaddress
import json
import queue
import socket
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from zeroconf import IPVersion, ServiceBrowser, ServiceInfo, ServiceStateChange, Zeroconf

SERVICE_TYPE = "_spmdaq._tcp.local."
DEFAULT_INTERFACES: tuple[str, ...] = ("127.0.0.1",)
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # Linux; absent from Python 3.11
_ADDED = (ServiceStateChange.Added, ServiceStateChange.Updated)


@dataclass(frozen=True)
class DiscoveredTarget:
    """One resolved target. Rates in S/s (Hz); `name` is the instance label ("spmdaq-<sn>")."""

    name: str
    url: str
    host: str
    port: int
    model: str | None
    serial: str | None
    protocol_version: int | None
    sample_rate_min: float | None
    sample_rate_max: float | None
    channels: tuple[str, ...]
    can_endpoint: str | None
    txt: dict[str, str | None] = field(default_factory=dict)
    addresses: tuple[str, ...] = ()


def decode_txt(properties: Mapping[bytes | str, bytes | str | None]) -> dict[str, str | None]:
    """TXT properties as str -> str (None for a key present without "=")."""
    def text(v: bytes | str) -> str:
        return v.decode("utf-8", "replace") if isinstance(v, bytes) else v

    return {text(k): None if v is None else text(v) for k, v in properties.items()}


def _int(value: str | None) -> int | None:
    try:
        return int(value) if value is not None else None
    except ValueError:
        return None


def _float(value: str | None) -> float | None:
    try:
        return float(value) if value is not None else None
    except ValueError:
        return None


def target_from_info(info: ServiceInfo) -> DiscoveredTarget:
    """Build a `DiscoveredTarget` from a resolved zeroconf `ServiceInfo`."""
    txt = decode_txt(info.properties)
    addresses = tuple(info.parsed_addresses(IPVersion.V4Only)) + tuple(
        info.parsed_addresses(IPVersion.V6Only))
    host = addresses[0] if addresses else (info.server or "").rstrip(".")
    port = int(info.port or 0)
    channels = txt.get("channels")
    suffix = "." + info.type
    name = info.name[: -len(suffix)] if info.name.endswith(suffix) else info.name
    return DiscoveredTarget(
        name=name,
        url=txt.get("url") or f"tcp://{host}:{port}",
        host=host,
        port=port,
        model=txt.get("model"),
        serial=txt.get("serial"),
        protocol_version=_int(txt.get("proto")),
        sample_rate_min=_float(txt.get("rate_min")),
        sample_rate_max=_float(txt.get("rate_max")),
        channels=tuple(c for c in channels.split(",") if c) if channels else (),
        can_endpoint=txt.get("can"),
        txt=txt,
        addresses=addresses,
    )


def packed_address(address: str) -> bytes:
    """`address` (an interface's IP address) packed; ValueError for names or 0.0.0.0/::."""
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        raise ValueError(f"interface {address!r} is not an IP address") from None
    if ip.is_unspecified:
        raise ValueError(f"interface {address!r}: name the addresses to advertise on")
    return ip.packed


def _receive_only_joined_groups(zc: Zeroconf) -> None:
    # zeroconf's listen socket is bound to 0.0.0.0:5353. On Linux such a socket also receives
    # mDNS multicast arriving on interfaces it never joined (if any other socket joined there)
    # unless IP_MULTICAST_ALL is cleared; clearing it keeps us deaf to those interfaces.
    for reader in getattr(zc.engine, "readers", ()):
        sock = getattr(reader, "sock", None)
        if sock is None or sock.family != socket.AF_INET or sock.getsockname()[0] != "0.0.0.0":
            continue
        try:
            sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
        except OSError:
            pass


def open_zeroconf(interfaces: Sequence[str] = DEFAULT_INTERFACES) -> Zeroconf:
    """A Zeroconf instance that sends and listens on exactly the given interface addresses."""
    if isinstance(interfaces, str) or not interfaces:
        raise ValueError("interfaces must be a non-empty sequence of IP address strings")
    for address in interfaces:
        packed_address(address)
    zc = Zeroconf(interfaces=list(interfaces))
    _receive_only_joined_groups(zc)
    return zc


def discover(timeout: float = 2.0, interfaces: Sequence[str] = DEFAULT_INTERFACES, *,
             service_type: str = SERVICE_TYPE) -> list[DiscoveredTarget]:
    """Browse for `timeout` seconds and return the targets found, sorted by (model, serial).

    Targets that send a goodbye during the window are dropped. Returns [] if none answer.
    Raises OSError if the mDNS sockets cannot be opened on `interfaces`.
    """
    if not timeout >= 0:
        raise ValueError(f"timeout {timeout!r} s must be >= 0")
    deadline = time.monotonic() + timeout
    events: queue.Queue[tuple[ServiceStateChange, str]] = queue.Queue()

    def on_change(zeroconf: Any, service_type: str, name: str,
                  state_change: ServiceStateChange) -> None:
        events.put((state_change, name))

    found: dict[str, DiscoveredTarget] = {}
    unresolved: set[str] = set()
    zc = open_zeroconf(interfaces)
    try:
        # zeroconf's default questions: the first is QU (answered at once by unicast), then
        # QM from t = 1 s. The QM repeat is what makes this reliable here: every mDNS socket
        # on the host shares 127.0.0.1:5353, so a unicast answer can land on another
        # instance's socket, and a responder that multicast a record less than 1 s ago stays
        # silent to a QM question (RFC 6762 section 6). Hence timeouts below ~1.5 s can miss.
        browser = ServiceBrowser(zc, service_type, handlers=[on_change])
        try:
            while (remaining := deadline - time.monotonic()) > 0:
                try:
                    change, name = events.get(timeout=remaining)
                except queue.Empty:
                    break
                if change not in _ADDED:
                    found.pop(name, None)
                    unresolved.discard(name)
                    continue
                wait_ms = max(1, int((deadline - time.monotonic()) * 1000))
                info = zc.get_service_info(service_type, name, timeout=wait_ms)
                if info is None:
                    unresolved.add(name)
                else:
                    found[name] = target_from_info(info)
                    unresolved.discard(name)
            for name in unresolved:  # answers may have arrived after the last request
                info = ServiceInfo(service_type, name)
                if info.load_from_cache(zc):
                    found[name] = target_from_info(info)
        finally:
            browser.cancel()
    finally:
        zc.close()
    return sorted(found.values(), key=lambda t: (t.model or "", t.serial or "", t.name))


def _rate_range(t: DiscoveredTarget) -> str:
    def fmt(x: float | None) -> str:
        return "?" if x is None else f"{x:g}"

    return f"{fmt(t.sample_rate_min)} .. {fmt(t.sample_rate_max)}"


def format_table(targets: Sequence[DiscoveredTarget]):
    """A rich Table of `targets` (one row each) for `spmdaq discover`."""
    from rich.table import Table

    table = Table(title="spmdaq targets", title_justify="left")
    for column in ("serial", "model", "url", "proto", "rate (S/s)", "channels", "CAN"):
        table.add_column(column, overflow="fold")
    for t in targets:
        table.add_row(t.serial or t.name, t.model or "?", t.url,
                      "?" if t.protocol_version is None else str(t.protocol_version),
                      _rate_range(t), ",".join(t.channels), t.can_endpoint or "")
    return table


def to_json(targets: Sequence[DiscoveredTarget]) -> str:
    """`targets` as a JSON array of objects with the `DiscoveredTarget` field names."""
    return json.dumps([asdict(t) for t in targets], indent=2, sort_keys=True)


def cli_discover(timeout: float, as_json: bool, *,
                 interfaces: Sequence[str] = DEFAULT_INTERFACES) -> int:
    """`spmdaq discover`: print the targets found; 0 even when none (then "no targets found").

    With `as_json` stdout is always a JSON array ("[]" when none; the note goes to stderr).
    Returns 1 if discovery itself fails (e.g. the mDNS sockets cannot be opened).
    """
    try:
        targets = discover(timeout, interfaces)
    except (OSError, ValueError) as exc:
        print(f"spmdaq discover: {exc}", file=sys.stderr)
        return 1
    if as_json:
        print(to_json(targets))
        if not targets:
            print("no targets found", file=sys.stderr)
        return 0
    if not targets:
        print("no targets found")
        return 0
    from rich.console import Console

    Console().print(format_table(targets))
    return 0
