"""Which pages may use the viewer: the ``Host`` and ``Origin`` checks of its web server.

The viewer serves the live world on localhost, and any web page open in the same browser
can reach localhost too: by a cross-site WebSocket (the browser sends that page's
``Origin``) or by DNS rebinding (a hostile name resolving to 127.0.0.1; the browser sends
that name as ``Host``). So a request is served only when its ``Host`` names this server
(127.0.0.1, localhost or [::1] with the served port, or a name the user allowed) and its
``Origin``, when it has one, names one of the same. Requests without an ``Origin`` (the
page itself, curl) come from no other site. Everything else gets 403.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from urllib.parse import urlsplit

from aiohttp import hdrs, web

#: The names of this machine's loopback interface, as ``urlsplit`` spells their hosts.
LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1"})
_DEFAULT_PORTS = {"http": 80, "https": 443, "ws": 80, "wss": 443}
#: What a host name or address may hold (DNS labels, IPv4, IPv6 without its brackets): a
#: name with a space or a quote could never match a ``Host`` header, so it is a typo.
_HOST_CHARS = re.compile(r"[a-z0-9.:-]+")


class AllowedNameError(ValueError):
    """An ``--allow-origin`` value that is not ``NAME`` or ``NAME:PORT``."""


def _authority(text: str, scheme: str = "http") -> tuple[str, int | None] | None:
    """(host in lower case, port or None) of ``host[:port]``, None when it does not parse."""
    try:
        parts = urlsplit(f"{scheme}://{text}")
        port = parts.port
    except ValueError:
        return None
    if (not parts.hostname or parts.path or parts.query or parts.fragment
            or parts.username is not None):
        return None
    return parts.hostname, port


def _host_port(text: str, scheme: str = "http") -> tuple[str, int] | None:
    """:func:`_authority` with the scheme's default port filled in."""
    found = _authority(text, scheme)
    if found is None:
        return None
    host, port = found
    return host, port if port is not None else _DEFAULT_PORTS[scheme]


@dataclass(frozen=True)
class AllowedName:
    """A name the user allowed (``--allow-origin``): on any port, or only on ``port``."""

    host: str
    port: int | None = None

    @classmethod
    def parse(cls, text: str) -> AllowedName:
        found = _authority(text)
        if found is None or not _HOST_CHARS.fullmatch(found[0]):
            raise AllowedNameError(f"{text!r} is not a host name or NAME:PORT")
        return cls(*found)


@dataclass(frozen=True)
class OriginPolicy:
    """The hosts a request may name: loopback on the served port, and ``allowed``."""

    allowed: tuple[AllowedName, ...] = field(default=())

    @classmethod
    def of(cls, names: Iterable[str]) -> OriginPolicy:
        return cls(tuple(AllowedName.parse(name) for name in names))

    def permits(self, host_port: tuple[str, int] | None, served_port: int | None) -> bool:
        if host_port is None:
            return False
        host, port = host_port
        if host in LOOPBACK_NAMES and port == served_port:
            return True
        return any(name.host == host and name.port in (None, port) for name in self.allowed)

    def refusal(self, host: str | None, origin: str | None, served_port: int | None
                ) -> str | None:
        """Why a request with these headers is refused (a reject reason), or None."""
        if host is None or not self.permits(_host_port(host), served_port):
            return "forbidden_host"
        if origin is None:
            return None
        try:
            parts = urlsplit(origin)
        except ValueError:
            return "forbidden_origin"
        if parts.scheme not in ("http", "https") or parts.path not in ("", "/"):
            return "forbidden_origin"
        if not self.permits(_host_port(parts.netloc, parts.scheme), served_port):
            return "forbidden_origin"
        return None


def origin_middleware(policy: OriginPolicy, refused: Callable[[str, web.Request], None]
                      ) -> Callable:
    """An aiohttp middleware answering 403 (and calling ``refused``) to what ``policy``
    refuses, before any handler runs."""

    @web.middleware
    async def check(request: web.Request, handler: Callable) -> web.StreamResponse:
        sockname = request.transport.get_extra_info("sockname") if request.transport else None
        served_port = sockname[1] if isinstance(sockname, tuple) else None
        reason = policy.refusal(request.headers.get(hdrs.HOST),
                                request.headers.get(hdrs.ORIGIN), served_port)
        if reason is not None:
            refused(reason, request)
            raise web.HTTPForbidden(text=f"{reason.replace('_', ' ')}\n")
        return await handler(request)

    return check
