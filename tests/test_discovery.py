"""Target discovery: real zeroconf (mDNS multicast) on the loopback interface only."""

from __future__ import annotations

import json
import os
import socket
import sys
import time
import uuid

import pytest
from rich.console import Console
from zeroconf import ServiceInfo

from firmware_sim.advertise import (
    SERVICE_TYPE,
    AdvertiseError,
    Advertiser,
    TargetAdvert,
    name_in_use,
    service_info,
)
from spmdaq import discovery
from spmdaq.discovery import DiscoveredTarget, cli_discover, discover, target_from_info, to_json

# Serials unique to this run: other sessions on this host may run the same tests at once.
RUN = f"{os.getpid():x}{uuid.uuid4().hex[:4]}"
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
BROWSE_S = 2.5  # > the 1 s QM re-query of a browser, with margin for a loaded machine


def make_advert(tag: str, port: int, **changes) -> TargetAdvert:
    fields = dict(model="SPM-EMU", serial=f"T{RUN}{tag}", protocol_version=1,
                  sample_rate_min=10e3, sample_rate_max=200e3, channels=("ao0", "ai0"),
                  can_endpoint="socketcand://127.0.0.1:29536/can0",
                  url=f"tcp://127.0.0.1:{port}")
    fields.update(changes)
    return TargetAdvert(**fields)


def ours(targets: list[DiscoveredTarget]) -> dict[str, DiscoveredTarget]:
    prefix = f"T{RUN}".upper()
    return {t.serial: t for t in targets if t.serial and t.serial.upper().startswith(prefix)}


def assert_matches(found: DiscoveredTarget, advert: TargetAdvert) -> None:
    assert found.name == advert.instance_name
    assert found.url == advert.url
    assert found.host == "127.0.0.1"
    assert found.addresses == ("127.0.0.1",)
    assert found.port == advert.port
    assert found.model == advert.model
    assert found.serial == advert.serial
    assert found.protocol_version == advert.protocol_version
    assert found.sample_rate_min == advert.sample_rate_min
    assert found.sample_rate_max == advert.sample_rate_max
    assert found.channels == advert.channels
    assert found.can_endpoint == advert.can_endpoint
    assert found.txt == advert.to_txt()


def test_two_targets_are_discovered_and_an_unregistered_one_is_gone():
    a = make_advert("A", 41001)
    b = make_advert("B", 41002, model="SPM-EMU-2", protocol_version=2, sample_rate_min=5e3,
                    sample_rate_max=123456.75, channels=("ao0", "ao1", "ai0", "ai1"),
                    can_endpoint="socketcand://127.0.0.1:29537/vcan1")
    with Advertiser(a):
        with Advertiser(b):
            found = ours(discover(timeout=BROWSE_S))
            assert set(found) == {a.serial, b.serial}
            assert_matches(found[a.serial], a)
            assert_matches(found[b.serial], b)
        after = ours(discover(timeout=BROWSE_S))
        assert set(after) == {a.serial}
        assert_matches(after[a.serial], a)


def test_advertiser_defaults_to_loopback_only():
    adv = Advertiser(make_advert("L", 41003))
    assert adv.interfaces == ("127.0.0.1",)
    assert adv.service_info.parsed_addresses() == ["127.0.0.1"]
    with adv:
        zc = adv.zeroconf
        [registered] = zc.registry.async_get_service_infos()  # read-only look at the registry
        assert registered is adv.service_info
        assert registered.parsed_addresses() == ["127.0.0.1"]
        assert registered.port == 41003
        senders = [w.sock for w in zc.engine.senders]
        assert senders, "no sending socket"
        for sock in senders:  # everything sent leaves through 127.0.0.1
            assert sock.getsockname()[0] == "127.0.0.1"
            mif = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
            assert socket.inet_ntoa(mif) == "127.0.0.1"
        if sys.platform == "linux":  # the 0.0.0.0:5353 listener ignores unjoined interfaces
            wildcard = [w.sock for w in zc.engine.readers if w.sock.getsockname()[0] == "0.0.0.0"]
            assert wildcard
            assert all(s.getsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL) == 0 for s in wildcard)
    assert adv.zeroconf is None


def test_duplicate_serial_is_refused():
    advert = make_advert("D", 41004)
    assert not name_in_use(f"{advert.instance_name}.{SERVICE_TYPE}")
    with Advertiser(advert) as first:
        assert name_in_use(first.name)
        twin = make_advert("D", 41005, model="other", serial=advert.serial.lower())  # DNS: same
        with pytest.raises(AdvertiseError, match="already advertised"):
            with Advertiser(twin):
                pass
        assert first.zeroconf is not None and name_in_use(first.name)  # the first stays


def test_discover_with_nothing_advertised_returns_empty_list():
    # A service type of this run alone, so targets of concurrent sessions cannot show up.
    private_type = f"_spmdaq-{RUN[-6:]}._tcp.local."
    start = time.monotonic()
    assert discover(timeout=1.0, service_type=private_type) == []
    assert time.monotonic() - start < 1.0 + 5.0  # honours the timeout (generous: no hang)


def test_discover_rejects_negative_timeout_and_unnamed_interfaces():
    with pytest.raises(ValueError):
        discover(timeout=-1.0)
    with pytest.raises(ValueError):
        discover(timeout=0.1, interfaces=("0.0.0.0",))
    with pytest.raises(ValueError):
        discover(timeout=0.1, interfaces="127.0.0.1")


@pytest.mark.parametrize("changes, message", [
    (dict(serial="bad serial"), "serial"),
    (dict(serial="a.b"), "serial"),
    (dict(url="tcp://127.0.0.1"), "no port"),
    (dict(sample_rate_min=2e5, sample_rate_max=1e4), "sample-rate"),
    (dict(channels=("ai0,ai1",)), "channel"),
    (dict(can_endpoint="x" * 300), "longer than 255"),
    (dict(protocol_version=-1), "protocol_version"),
])
def test_target_advert_validation(changes, message):
    with pytest.raises(ValueError, match=message):
        make_advert("V", 41006, **changes)


def test_service_info_lists_exactly_the_requested_addresses():
    info = service_info(make_advert("S", 41007), ["127.0.0.1", "127.0.0.2"])
    assert sorted(info.parsed_addresses()) == ["127.0.0.1", "127.0.0.2"]
    assert info.name == f"spmdaq-T{RUN}S.{SERVICE_TYPE}"
    with pytest.raises(ValueError):
        service_info(make_advert("S", 41007), "127.0.0.1")


def test_garbled_txt_keeps_the_target_with_unknown_fields():
    info = ServiceInfo(SERVICE_TYPE, f"odd.{SERVICE_TYPE}", port=4242, server="odd.local.",
                       addresses=[socket.inet_aton("127.0.0.5")],
                       properties={"model": "X", "proto": "one", "rate_min": "fast",
                                   "flag": None})
    t = target_from_info(info)
    assert (t.name, t.host, t.port, t.model) == ("odd", "127.0.0.5", 4242, "X")
    assert t.protocol_version is None and t.sample_rate_min is None and t.serial is None
    assert t.url == "tcp://127.0.0.5:4242"  # no url key: built from the SRV/A records
    assert t.channels == ()
    assert t.txt == {"model": "X", "proto": "one", "rate_min": "fast", "flag": None}


def fake_targets() -> list[DiscoveredTarget]:
    a = make_advert("J", 41008)
    info = service_info(a)
    return [target_from_info(info)]


def test_json_and_table_output():
    targets = fake_targets()
    rows = json.loads(to_json(targets))
    assert len(rows) == 1
    assert rows[0]["serial"] == f"T{RUN}J"
    assert rows[0]["url"] == "tcp://127.0.0.1:41008"
    assert rows[0]["channels"] == ["ao0", "ai0"]
    assert rows[0]["sample_rate_max"] == 200e3
    console = Console(record=True, width=200)
    console.print(discovery.format_table(targets))
    text = console.export_text()
    assert f"T{RUN}J" in text and "tcp://127.0.0.1:41008" in text
    assert "socketcand://127.0.0.1:29536/can0" in text


def test_cli_discover_prints(monkeypatch, capsys):
    monkeypatch.setattr(discovery, "discover", lambda timeout, interfaces: [])
    assert cli_discover(0.1, as_json=False) == 0
    assert capsys.readouterr().out.strip() == "no targets found"
    assert cli_discover(0.1, as_json=True) == 0
    out = capsys.readouterr()
    assert json.loads(out.out) == [] and "no targets found" in out.err

    monkeypatch.setattr(discovery, "discover", lambda timeout, interfaces: fake_targets())
    assert cli_discover(0.1, as_json=True) == 0
    assert json.loads(capsys.readouterr().out)[0]["serial"] == f"T{RUN}J"

    def broken(timeout, interfaces):
        raise OSError("no mDNS socket")

    monkeypatch.setattr(discovery, "discover", broken)
    assert cli_discover(0.1, as_json=False) == 1
    assert "no mDNS socket" in capsys.readouterr().err
