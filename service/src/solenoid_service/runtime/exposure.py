"""Does a Zenoh configuration let unauthenticated nodes in? The start-up warning.

Whoever can open a Zenoh session with the service can command the boards' coils and publish
look-alike STATE. On loopback only (the default) that is a local user; once the session listens
on another address, or discovers peers by multicast, it is anyone on the network, unless the
session authenticates them: TLS with client certificates (``transport/link/tls/enable_mtls``
and a ``root_ca_certificate``) on a ``tls``/``quic`` endpoint, or user/password
(``transport/auth/usrpwd/dictionary_file``) on any. :func:`exposure` reads a ``zenoh.Config``
through its own ``get_json`` (the values Zenoh will use, its defaults included: a peer with no
``listen`` listens on ``tcp/[::]:0``, and multicast scouting is on unless turned off) and says
why it is exposed; :func:`warn_if_exposed` logs that once at start. Access control proper is
the router's job (deploy/zenoh/, deploy/README.md "Securing a deployment"); this only makes the
unsafe case loud.
"""

from __future__ import annotations

import ipaddress
import json
import logging
from typing import Any

log = logging.getLogger(__name__)

# Links that never leave the host, whatever their address says.
LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe")
TLS_PROTOCOLS = ("tls", "quic")


def _get(config: Any, key: str) -> Any:
    try:
        return json.loads(config.get_json(key))
    except Exception:  # zenoh.ZError for a key this Zenoh release does not have: treat as unset
        return None


def is_loopback_endpoint(endpoint: str) -> bool:
    """True if a Zenoh endpoint (``proto/address[?metadata][#config]``) can only be reached from this host.

    A host name other than ``localhost`` counts as reachable from elsewhere: nothing is resolved
    here, and a name may resolve differently tomorrow.
    """
    proto, _, rest = endpoint.partition("/")
    if proto in LOCAL_PROTOCOLS:
        return True
    address = rest.split("?", 1)[0].split("#", 1)[0]
    host = address.rsplit(":", 1)[0] if address.count(":") == 1 or address.startswith("[") else address
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False


def exposure(config: Any) -> list[str]:
    """Why ``config`` (a ``zenoh.Config``) lets unauthenticated nodes in: one phrase per reason, ``[]`` if none."""
    mode = _get(config, "mode") or "peer"
    listen = _get(config, "listen/endpoints")
    if isinstance(listen, dict):  # Zenoh's default depends on the mode: {"router": [...], "peer": [...]}
        listen = listen.get(mode, [])
    listen = listen or []
    dictionary = _get(config, "transport/auth/usrpwd/dictionary_file")
    mtls = bool(_get(config, "transport/link/tls/enable_mtls")) and bool(
        _get(config, "transport/link/tls/root_ca_certificate")
    )
    if dictionary:  # every link, whatever its protocol, needs a user/password to open a session
        return []
    reasons = []
    open_endpoints = [
        e for e in listen if not is_loopback_endpoint(e) and not (mtls and e.partition("/")[0] in TLS_PROTOCOLS)
    ]
    if open_endpoints:
        reasons.append(f"listens on {', '.join(open_endpoints)} without client authentication")
    scouting = _get(config, "scouting/multicast/enabled")
    if mode in ("peer", "router") and scouting is not False:  # unset means Zenoh's default: on
        reasons.append(f"{mode} mode with multicast scouting on (peers on the LAN connect by themselves)")
    return reasons


def warn_if_exposed(config: Any, logger: logging.Logger = log) -> Any:
    """Log one WARNING if ``config`` lets unauthenticated nodes in; return ``config`` unchanged."""
    reasons = exposure(config)
    if reasons:
        logger.warning(
            "Zenoh session %s: any host that can reach it can command the boards and publish "
            "look-alike estimates; for production use TLS with client certificates and the "
            'router\'s access control (deploy/README.md, "Securing a deployment")',
            "; ".join(reasons),
        )
    return config
