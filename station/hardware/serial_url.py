"""Serial endpoints as URLs, so production, demo and tests differ only in config.

A device path (/dev/ttyUSB0, a pseudo-terminal /dev/pts/7), `socket://HOST:PORT`
(raw bytes over TCP, e.g. `station sim --socket`), `rfc2217://HOST:PORT`, or
`loop://`: whatever `serial.serial_for_url` opens. `parse_serial_url` checks one and
says which kind it is (drivers pick their transport from that: Modbus RTU over a TCP
socket needs pymodbus's TCP client with the RTU framer); `open_serial_url` opens it
with pyserial, with errors that name the URL.
"""

from __future__ import annotations

from dataclasses import dataclass


class SerialUrlError(ValueError):
    """A serial URL that cannot name an endpoint, or one that cannot be opened."""


@dataclass(frozen=True)
class SerialEndpoint:
    url: str
    kind: str  # "device", "socket", "rfc2217", "loop"
    host: str | None = None
    port: int | None = None  # TCP port for socket:// and rfc2217://
    path: str | None = None  # device path

    @property
    def is_network(self) -> bool:
        return self.kind in ("socket", "rfc2217")


def _host_port(url: str, scheme: str) -> tuple[str, int]:
    rest = url[len(scheme) + 3:]
    rest = rest.split("?", 1)[0].rstrip("/")
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise SerialUrlError(f"serial URL {url!r}: expected {scheme}://HOST:PORT")
    host = host.strip("[]")  # [::1]:5020
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise SerialUrlError(f"serial URL {url!r}: port {port!r} is not 1..65535")
    return host, int(port)


def parse_serial_url(url: str) -> SerialEndpoint:
    """Check `url` and say what it names; SerialUrlError (naming the URL) if it can't."""
    if not isinstance(url, str) or not url.strip():
        raise SerialUrlError(f"serial URL {url!r}: empty")
    if url != url.strip():
        raise SerialUrlError(f"serial URL {url!r}: leading or trailing whitespace")
    for scheme in ("socket", "rfc2217"):
        if url.startswith(scheme + "://"):
            host, port = _host_port(url, scheme)
            return SerialEndpoint(url, scheme, host=host, port=port)
    if url.startswith("loop://"):
        return SerialEndpoint(url, "loop")
    if "://" in url:
        scheme = url.split("://", 1)[0]
        raise SerialUrlError(f"serial URL {url!r}: unknown scheme {scheme!r} "
                             "(use a device path, socket://, rfc2217:// or loop://)")
    if url.startswith("/") or url.upper().startswith("COM"):
        return SerialEndpoint(url, "device", path=url)
    raise SerialUrlError(f"serial URL {url!r}: not a device path (/dev/...) nor a URL")


def open_serial_url(url: str, *, baudrate: int = 115200, timeout_s: float = 0.3,
                    exclusive: bool = True):
    """Open `url` with pyserial (`serial.serial_for_url`); SerialUrlError naming it."""
    import serial

    ep = parse_serial_url(url)
    kwargs = {"baudrate": baudrate, "timeout": timeout_s, "write_timeout": timeout_s}
    if ep.kind == "device":
        kwargs["exclusive"] = exclusive
    try:
        return serial.serial_for_url(url, **kwargs)
    except (serial.SerialException, OSError, ValueError) as e:
        raise SerialUrlError(f"cannot open serial URL {url!r}: {e}") from e
