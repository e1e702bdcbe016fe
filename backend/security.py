"""HTTP-level defences: safe redirect targets, the client's real address behind trusted
proxies, and the security headers of every answer (see docs/security.md).
"""

from __future__ import annotations

import ipaddress
import logging
import re
from collections.abc import Awaitable, Callable, MutableMapping, Sequence
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from backend.settings import IpNetwork

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

log = logging.getLogger(__name__)
DEFAULT_AFTER_LOGIN = "/patients"
# RFC 3986 characters of a path, query and fragment; no backslash, space, control character or
# brace, which browsers rewrite ("\" -> "/", tabs and newlines dropped) into another origin
_URL_CHARS = re.compile(r"[A-Za-z0-9\-._~!$&'()*+,;=:@/?%#]*")


def safe_redirect_path(target: str | None, default: str = DEFAULT_AFTER_LOGIN) -> str:
    """``target`` if it is a path of this origin, else ``default``.

    The value is parsed, not prefix-checked: it must consist of URL characters only, have no
    scheme and no authority, and its path must start with exactly one ``/``. So
    ``/%5Cexample.invalid`` (decoded ``/\\example.invalid``), ``/%09/example.invalid``,
    ``//example.invalid``, ``https://example.invalid`` and ``javascript:...`` all give
    ``default``.
    """
    if not target or not _URL_CHARS.fullmatch(target) or target.startswith("//"):
        return default
    parts = urlsplit(target)
    if parts.scheme or parts.netloc or not parts.path.startswith("/") \
            or parts.path.startswith("//"):
        return default
    return urlunsplit(("", "", parts.path, parts.query, parts.fragment))


def _parse_ip(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(text.strip().strip("[]"))
    except ValueError:
        return None


def _trusted(address: str, proxies: Sequence[IpNetwork]) -> bool:
    ip = _parse_ip(address)
    return ip is not None and any(ip in net for net in proxies)


def real_client_address(peer: str, forwarded_for: Sequence[str],
                        proxies: Sequence[IpNetwork]) -> str:
    """The client's address: ``peer`` unless it is a trusted proxy.

    From a trusted proxy, ``X-Forwarded-For`` is read right to left and the first address that
    is not itself a trusted proxy is the client (what a client writes at the left cannot pass
    for the address the proxy saw). From anyone else the header is ignored.

    Parameters
    ----------
    peer
        The socket's remote address.
    forwarded_for
        Every ``X-Forwarded-For`` header of the request, in order.
    proxies
        The trusted proxies' networks (``NMES_TRUSTED_PROXIES``).
    """
    if not proxies or not _trusted(peer, proxies):
        return peer
    hops = [h.strip() for header in forwarded_for for h in header.split(",") if h.strip()]
    for hop in reversed(hops):
        if not _trusted(hop, proxies):
            ip = _parse_ip(hop)
            return str(ip) if ip is not None else peer
    return peer


_WARNED_FORWARDERS: set[str] = set()


def warn_untrusted_forwarder(peer: str, forwarded_for: Sequence[str],
                             proxies: Sequence[IpNetwork]) -> bool:
    """Log once per peer (and process) a request that carries ``X-Forwarded-For`` from a peer
    not in ``NMES_TRUSTED_PROXIES``: most likely a reverse proxy left out of the setting, so
    every client behind it shares its address (one address counter of the login throttle for a
    whole clinic, one address in the audit log). Whether it warned now."""
    if not forwarded_for or peer in _WARNED_FORWARDERS or (proxies and _trusted(peer, proxies)):
        return False
    _WARNED_FORWARDERS.add(peer)
    log.warning("requests from %s carry X-Forwarded-For, but %s is not in NMES_TRUSTED_PROXIES: "
                "the header is ignored and every client behind it shares its address (login "
                "throttling, audit log); list the proxy's address if it is yours", peer, peer)
    return True


CSP = "; ".join((
    "default-src 'self'", "script-src 'self'", "style-src 'self' 'unsafe-inline'",
    "img-src 'self' data: blob:", "font-src 'self' data:", "connect-src 'self'",
    "object-src 'none'", "base-uri 'none'", "form-action 'self'", "frame-ancestors 'none'",
))
"""No inline or foreign script (JSON page data in ``<script type="application/json">`` is not
executed); inline styles are allowed because plotly.js styles its SVG through them."""

STATIC_PREFIXES = ("/static/", "/vendor/")


def security_headers(path: str, *, hsts: bool) -> list[tuple[bytes, bytes]]:
    """The headers every answer gets (``no-store`` outside the static files)."""
    headers = [
        (b"content-security-policy", CSP.encode()),
        (b"x-frame-options", b"DENY"),
        (b"x-content-type-options", b"nosniff"),
        (b"referrer-policy", b"same-origin"),
        (b"cross-origin-opener-policy", b"same-origin"),
        (b"permissions-policy", b"camera=(), microphone=(), geolocation=()"),
    ]
    if not path.startswith(STATIC_PREFIXES):
        headers.append((b"cache-control", b"no-store"))
    if hsts:
        headers.append((b"strict-transport-security", b"max-age=31536000"))
    return headers


class SecurityHeaders:
    """Add :func:`security_headers` to every HTTP answer, errors included (pure ASGI)."""

    def __init__(self, app: ASGIApp, *, hsts: bool = False) -> None:
        self.app = app
        self.hsts = hsts

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = security_headers(scope["path"], hsts=self.hsts)
        names = {name for name, _ in extra}

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                kept = [(k, v) for k, v in message.get("headers", []) if k.lower() not in names]
                message["headers"] = kept + extra
            await send(message)

        await self.app(scope, receive, send_with_headers)
