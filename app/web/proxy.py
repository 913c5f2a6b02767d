"""Client addresses behind a reverse proxy: ``X-Forwarded-For`` is believed only from a trusted proxy.

The login limit counts bad logins per (client address, name) (``app.store.login_limit``). Behind a proxy
every request comes from the proxy's address, so one guesser would slow down everyone's logins to that
name; believing the header from anyone would let a guesser pick a fresh address per try. Werkzeug's
``ProxyFix`` does the parsing; it is applied only to requests whose peer is in
``PREFLAB_TRUSTED_PROXIES`` (addresses or networks, comma-separated), so the header means nothing from
anyone else (RELIABILITY 36).
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable

from werkzeug.middleware.proxy_fix import ProxyFix


class TrustedProxies:
    """WSGI middleware: ``ProxyFix`` (one hop of ``X-Forwarded-For`` / ``-Proto``) for requests from
    ``networks``; every other request is passed on as it came."""

    def __init__(self, wsgi_app, networks: Iterable[str], hops: int = 1):
        self.plain = wsgi_app
        self.fixed = ProxyFix(wsgi_app, x_for=hops, x_proto=hops)
        self.networks = [ipaddress.ip_network(n, strict=False) for n in networks]

    def trusted(self, peer: str) -> bool:
        """Whether ``peer`` (the TCP peer's address) is one of the trusted proxies."""
        try:
            addr = ipaddress.ip_address(peer)
        except ValueError:
            return False
        return any(addr in net for net in self.networks)

    def __call__(self, environ, start_response):
        app = self.fixed if self.trusted(environ.get("REMOTE_ADDR", "")) else self.plain
        return app(environ, start_response)
