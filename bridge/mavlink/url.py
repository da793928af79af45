"""Vehicle URLs: the forms an operator types, and the pymavlink connection strings they mean.

One URL syntax for every transport (udpin://, udpout://, tcp://, serial://) so that a bad URL
fails at once with the list of accepted forms, before any socket or serial port is opened.
A link often carries several vehicles (a mesh or telemetry radio, a mavlink-router endpoint):
`URL#sysid=N` names one of them; every URL naming the same connection shares it (bridge.link.connection).
"""

from __future__ import annotations

import re

_URL_FORMS = ("udpin://HOST:PORT (listen; the vehicle sends to us, e.g. udpin://0.0.0.0:14540), "
              "udpout://HOST:PORT (we send to the vehicle first), tcp://HOST:PORT, "
              "serial:///dev/ttyUSB0:57600")
_SYSID = re.compile(r"^sysid=(?P<sysid>\d{1,3})$")
_HOSTPORT = re.compile(r"^(?P<host>[A-Za-z0-9.\-_]*):(?P<port>\d{1,5})$")


def parse_url(url: str) -> str:
    """The pymavlink mavutil connection string for a vehicle URL; ValueError lists the forms.

    udpin://HOST:PORT -> 'udpin:HOST:PORT', udpout://HOST:PORT -> 'udpout:HOST:PORT',
    tcp://HOST:PORT -> 'tcp:HOST:PORT', serial:///dev/ttyUSB0:57600 -> '/dev/ttyUSB0,57600'
    (baud optional, default 57600). A `#sysid=N` suffix is checked (url_sysid) and left out.
    """
    def bad(why: str) -> ValueError:
        return ValueError(f"bad vehicle URL {url!r}: {why}; accepted forms: {_URL_FORMS}")

    if not isinstance(url, str) or "://" not in url:
        raise bad("no scheme")
    url_sysid(url)
    scheme, rest = url.split("#", 1)[0].split("://", 1)
    scheme = scheme.lower()
    if scheme in ("udpin", "udpout", "tcp"):
        m = _HOSTPORT.match(rest)
        if m is None:
            raise bad("expected HOST:PORT")
        host, port = m["host"], int(m["port"])
        if not 1 <= port <= 65535:
            raise bad(f"port {port} out of range 1..65535")
        if not host:
            if scheme != "udpin":
                raise bad("a host is needed")
            host = "0.0.0.0"
        return f"{scheme}:{host}:{port}"
    if scheme == "serial":
        path, baud = rest, 57600
        m = re.match(r"^(?P<path>.+?):(?P<baud>\d+)$", rest)
        if m is not None:
            path, baud = m["path"], int(m["baud"])
        if not path or baud <= 0:
            raise bad("expected a device path and an optional baud rate")
        return f"{path},{baud}"
    raise bad(f"unknown scheme {scheme!r}")


def url_sysid(url: str) -> int | None:
    """The N of a `URL#sysid=N` (1..255), None without one; ValueError for any other suffix."""
    if "#" not in url:
        return None
    m = _SYSID.match(url.split("#", 1)[1])
    if m is None or not 1 <= int(m["sysid"]) <= 255:
        raise ValueError(f"bad vehicle URL {url!r}: after '#' only sysid=N (1..255) is accepted")
    return int(m["sysid"])


def with_sysid(url: str, sysid: int) -> str:
    """The URL naming one vehicle of the connection `url` (whose own #sysid, if any, is replaced)."""
    return f"{url.split('#', 1)[0]}#sysid={sysid}"
