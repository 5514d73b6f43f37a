"""Who may use the dashboard, checked on every request (pure: no aiohttp in here).

* **Where it listens.** Loopback by default. Any other address needs a token: without one,
  `bento-lfd dashboard` refuses to start (exit 2).
* **The token** (when there is one, also on loopback): every request and WebSocket carries it,
  as the ``bento_lfd_token`` cookie (set when the page is opened with ``?token=...``, which
  then redirects to the bare URL), an ``Authorization: Bearer`` header or the ``token`` query
  parameter; otherwise 401.
* **The Host header** must name the loopback address the dashboard listens on when it listens
  on loopback (a DNS-rebinding page cannot then reach it through a name of its own); 403
  otherwise.
* **Control actions** (mode, clear faults) are POSTs of JSON only, with an ``Origin`` equal
  to the page's own and an ``X-CSRF-Token`` that the page was served with (an HMAC of a
  per-page nonce under a per-process secret, so nothing needs storing); the WebSocket too
  needs a same-origin ``Origin``. Cross-site requests get 403.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import ipaddress
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, field

COOKIE = "bento_lfd_token"
CSRF_HEADER = "X-CSRF-Token"
TOKEN_ENV = "BENTO_LFD_DASHBOARD_TOKEN"
MIN_TOKEN_CHARS = 16


class ListenError(ValueError):
    """A bad --listen / dashboard.listen, or a non-loopback one without a token."""


def split_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) as (host, port)."""
    host, sep, port = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ListenError(f"listen address {text!r} must be HOST:PORT, e.g. 127.0.0.1:8787")
    return host, int(port)


def is_loopback(host: str) -> bool:
    """Whether `host` is a loopback address or ``localhost`` (a name we cannot vouch for
    counts as not loopback)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def choose_token(host: str, given: str | None, env: Mapping[str, str]) -> str | None:
    """The token the dashboard requires: --token (``auto``: a new random one), else the
    environment's; None on loopback without one. Raises `ListenError` for a non-loopback
    address without a token, or a token too short to be a secret."""
    token = given if given is not None else env.get(TOKEN_ENV) or None
    if token == "auto":
        return secrets.token_urlsafe(24)
    if token is not None and len(token) < MIN_TOKEN_CHARS:
        raise ListenError(f"the dashboard token must be at least {MIN_TOKEN_CHARS} characters "
                          "(or --token auto for a random one)")
    if token is None and not is_loopback(host):
        raise ListenError(
            f"listening on {host!r} (not loopback) needs a token: --token auto (a random one, "
            f"printed), --token TOKEN or ${TOKEN_ENV}; or keep the default 127.0.0.1")
    return token


def _b64(raw: bytes) -> str:
    return base64.urlsafe_b64encode(raw).rstrip(b"=").decode()


@dataclass
class Guard:
    """The checks of one dashboard process; `port` is set once it is bound."""

    host: str
    port: int
    token: str | None = None
    _secret: bytes = field(default_factory=lambda: secrets.token_bytes(32), repr=False)

    @property
    def loopback(self) -> bool:
        return is_loopback(self.host)

    def allowed_hosts(self) -> set[str]:
        p = self.port
        return {f"127.0.0.1:{p}", f"localhost:{p}", f"[::1]:{p}",
                f"[{self.host}]:{p}" if ":" in self.host else f"{self.host}:{p}"}

    def host_ok(self, host_header: str | None) -> bool:
        return not self.loopback or (host_header or "").lower() in self.allowed_hosts()

    def token_ok(self, cookie: str | None, authorization: str | None,
                 query: str | None) -> bool:
        if self.token is None:
            return True
        bearer = authorization[7:] if authorization and authorization.startswith(
            "Bearer ") else None
        return any(v is not None and hmac.compare_digest(v.encode(), self.token.encode())
                   for v in (cookie, bearer, query))

    @staticmethod
    def same_origin(origin: str | None, scheme: str, host_header: str | None) -> bool:
        return (origin is not None and host_header is not None
                and origin.lower() == f"{scheme}://{host_header}".lower())

    def new_csrf(self) -> str:
        """A token for one page: a nonce and its HMAC."""
        nonce = _b64(secrets.token_bytes(16))
        return f"{nonce}.{self._sign(nonce)}"

    def csrf_ok(self, value: str | None) -> bool:
        nonce, _, sig = (value or "").partition(".")
        return bool(nonce and sig) and hmac.compare_digest(sig.encode(),
                                                           self._sign(nonce).encode())

    def _sign(self, nonce: str) -> str:
        return _b64(hmac.new(self._secret, nonce.encode(), hashlib.sha256).digest())
