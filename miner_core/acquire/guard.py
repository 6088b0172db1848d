"""SSRF guard: which URLs the downloader may fetch.

Only ``http`` and ``https``; the host is resolved and **every** address it resolves to must be public
(``ipaddress`` ``is_global``, not multicast): loopback, private, link-local (cloud metadata at
169.254.169.254), carrier-grade NAT, unique-local and reserved ranges are refused -- unless the URL's
``host:port`` is in the allow-list (``SHAPEMINER_DOWNLOAD_ALLOW_HOSTS``; for tests and private mirrors;
the configured service endpoints are added to it). The downloader checks every hop, redirects included.
A name is resolved again at connection time by the HTTP client, so a DNS answer that changes between the
check and the connection (rebinding) is not covered; the guard's own resolution is what is checked.
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Callable, Iterable
from urllib.parse import urlsplit

Resolver = Callable[[str, int], list[str]]


class Blocked(Exception):
    """A URL the guard refuses; the message is the reason recorded for it."""


def system_resolver(host: str, port: int) -> list[str]:
    """Every address ``host`` resolves to (IPv4 and IPv6)."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return sorted({str(info[4][0]) for info in infos})


def host_port(url: str) -> tuple[str, str, int]:
    """(scheme, host, port) of ``url``; Blocked for a scheme other than http(s) or no host."""
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme not in ("http", "https"):
        raise Blocked(f"scheme {scheme or '(none)'!r} is not allowed (http and https only)")
    if not parts.hostname:
        raise Blocked("URL has no host")
    try:
        port = parts.port or (443 if scheme == "https" else 80)
    except ValueError:
        raise Blocked("URL has an invalid port") from None
    return scheme, parts.hostname.lower(), port


class HostGuard:
    """Decides whether a URL may be fetched (see the module docstring).

    Args:
        allow: ``host:port`` entries that skip the public-address rule.
        resolver: name resolution (the system's by default; tests substitute a table).
    """

    def __init__(self, allow: Iterable[str] = (), resolver: Resolver = system_resolver) -> None:
        self.allow = {a.strip().lower() for a in allow if a.strip()}
        self.resolver = resolver

    def trust(self, url: str) -> None:
        """Allow ``url``'s host:port (a configured service endpoint)."""
        _, host, port = host_port(url)
        self.allow.add(f"{host}:{port}")

    def check(self, url: str) -> None:
        """Return when ``url`` may be fetched; raise :class:`Blocked` with the reason otherwise."""
        _, host, port = host_port(url)
        if f"{host}:{port}" in self.allow:
            return
        try:
            literal = ipaddress.ip_address(host.strip("[]"))
            addresses = [str(literal)]
        except ValueError:
            try:
                addresses = self.resolver(host, port)
            except OSError as e:
                raise Blocked(f"cannot resolve {host} ({e})") from None
        if not addresses:
            raise Blocked(f"{host} resolves to no address")
        for a in addresses:
            ip = ipaddress.ip_address(a.split("%")[0])
            if not ip.is_global or ip.is_multicast:
                raise Blocked(f"{host} resolves to non-public address {a}")
