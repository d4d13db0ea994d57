"""Network endpoints: `HOST[:PORT]` and the device URLs built from them, parsed in one place.

`parse_host_port` checks one `HOST:PORT` (an IPv4 address or a host name; an IPv6 address in
brackets where asked) and names the problem; the robot and sensor drivers parse their URLs
with it (`udp://HOST:PORT`, `netft://HOST[:PORT],HOST[:PORT]`), and the server's settings
read single URLs with `parse_endpoint`.

    parse_endpoint("udp://192.168.0.10:30200")        # ("192.168.0.10", 30200)
    parse_endpoint("netft://[::1]")                   # ("::1", 49152)
    parse_host_port("127.0.0.1:0", "--listen", allow_port_zero=True)
"""

from __future__ import annotations

import ipaddress
import re
from typing import Final

from controller.errors import InputError

_HOSTNAME_LABEL: Final = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?$")
_FORBIDDEN: Final = "/?#@[],"


def parse_host_port(
    text: str,
    prefix: str,
    *,
    subject: str = "the",
    default_port: int | None = None,
    allow_port_zero: bool = False,
    allow_ipv6: bool = False,
) -> tuple[str, int]:
    """'HOST:PORT' -> (host, port); InputError starting with `prefix` (the option and its value,
    "--robot '10.0.0.5:7600'") and naming `subject`'s part ("the human sensor's port ...").

    Without `default_port` the port is required; port 0 (any free port) only with
    allow_port_zero; with allow_ipv6 a bracketed IPv6 host ("[::1]:7") is accepted, its
    brackets removed.
    """
    form = "HOST:PORT" if default_port is None else "HOST[:PORT]"
    if not isinstance(text, str):
        raise InputError(f"{prefix}: expected {form}")
    if allow_ipv6 and text.startswith("["):
        host, close, rest = text[1:].partition("]")
        if not close or (rest and not rest.startswith(":")):
            raise InputError(f"{prefix}: expected [IPV6]{form[4:]}")
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise InputError(f"{prefix}: {host!r} is not a valid IPv6 address") from None
        sep, port_text = rest[:1], rest[1:]
    else:
        if any(c.isspace() or c in _FORBIDDEN for c in text):
            raise InputError(f"{prefix}: expected {form} (no spaces, paths, queries or IPv6)")
        host, sep, port_text = text.partition(":")
        if not host:
            raise InputError(f"{prefix}: {subject} host is empty")
    if not sep:
        if default_port is None:
            raise InputError(f"{prefix}: expected {form}, {subject} port is missing")
        port = default_port
    else:
        if not port_text.isascii() or not port_text.isdigit():
            raise InputError(f"{prefix}: {subject} port {port_text!r} is not a number")
        port = int(port_text)
    low = 0 if allow_port_zero else 1
    if not low <= port <= 65535:
        raise InputError(f"{prefix}: {subject} port {port} is not in {low}..65535")
    if allow_ipv6 and text.startswith("["):
        return host, port
    if re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise InputError(f"{prefix}: {host!r} is not a valid IPv4 address") from None
    elif len(host) > 253 or not all(_HOSTNAME_LABEL.match(p) for p in host.split(".")):
        raise InputError(f"{prefix}: {host!r} is not a valid host name")
    return host, port


def split_url(url: str) -> tuple[str, str]:
    """(scheme in lower case, the rest) of `SCHEME://REST`; ("sim", "") for a bare name such as
    "sim" (no "://")."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        return url.strip().lower(), ""
    return scheme.lower(), rest


def parse_endpoint(url: str) -> tuple[str, int]:
    """(host, port) of one `udp://HOST:PORT` or `netft://HOST[:PORT]` URL (a Net F/T box
    defaults to its RDT port); an IPv6 host may be given in brackets. InputError (a
    ValueError) naming the URL."""
    from controller.drivers.netft import RDT_PORT  # the protocol's port, defined with it

    defaults: dict[str, int | None] = {"udp": None, "netft": RDT_PORT}
    scheme, rest = split_url(url) if isinstance(url, str) else ("", "")
    if scheme not in defaults or "://" not in url:
        raise InputError(f"{url!r} is not of the form udp://HOST:PORT or netft://HOST[:PORT]")
    return parse_host_port(rest, repr(url), default_port=defaults[scheme], allow_ipv6=True)
