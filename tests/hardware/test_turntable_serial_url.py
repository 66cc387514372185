"""Serial endpoints as URLs (station/hardware/serial_url.py)."""

from __future__ import annotations

import pytest

from firmware_sim.pty_link import PtyLink
from station.hardware.serial_url import SerialUrlError, open_serial_url, parse_serial_url


@pytest.mark.parametrize("url,kind,host,port", [
    ("/dev/ttyUSB0", "device", None, None),
    ("/dev/pts/7", "device", None, None),
    ("socket://127.0.0.1:5020", "socket", "127.0.0.1", 5020),
    ("socket://[::1]:5020", "socket", "::1", 5020),
    ("socket://sim.local:65535", "socket", "sim.local", 65535),
    ("rfc2217://10.0.0.2:4000", "rfc2217", "10.0.0.2", 4000),
    ("loop://", "loop", None, None),
])
def test_parse_good(url, kind, host, port):
    ep = parse_serial_url(url)
    assert (ep.kind, ep.host, ep.port) == (kind, host, port)
    assert ep.is_network == (kind in ("socket", "rfc2217"))


@pytest.mark.parametrize("url,why", [
    ("", "empty"),
    (" /dev/ttyUSB0", "whitespace"),
    ("socket://127.0.0.1", "HOST:PORT"),
    ("socket://:5020", "HOST:PORT"),
    ("socket://127.0.0.1:0", "port"),
    ("socket://127.0.0.1:70000", "port"),
    ("socket://127.0.0.1:http", "port"),
    ("tcp://127.0.0.1:5020", "unknown scheme 'tcp'"),
    ("ttyUSB0", "not a device path"),
])
def test_parse_bad_names_the_url_and_the_problem(url, why):
    with pytest.raises(SerialUrlError) as err:
        parse_serial_url(url)
    assert why in str(err.value) and repr(url) in str(err.value)


def test_open_a_pty_and_loop():
    with PtyLink() as link:
        port = open_serial_url(link.url, timeout_s=0.5)
        assert port.is_open
        port.close()
    loop = open_serial_url("loop://", timeout_s=0.1)
    loop.write(b"abc")
    assert loop.read(3) == b"abc"
    loop.close()


def test_open_failures_name_the_url():
    with pytest.raises(SerialUrlError, match="/dev/no-such-port"):
        open_serial_url("/dev/no-such-port")
    with pytest.raises(SerialUrlError, match="socket://127.0.0.1:1"):
        open_serial_url("socket://127.0.0.1:1", timeout_s=0.2)
