"""Zenoh session configurations that say where every packet goes: explicit endpoints, no scouting.

A default ``zenoh.Config`` listens on every interface and finds peers by UDP multicast and gossip.
The simulator, the tests, the benchmarks, the examples and the tools instead open sessions with
explicit ``tcp/127.0.0.1`` endpoints and scouting off, so that nothing leaves the host and no
session connects to anything it was not told to. :func:`loopback_config` builds that
configuration in one place; :func:`loopback_json5` is the same as JSON5 text (standard Zenoh
configuration, usable as a file or with ``zenoh.Config.from_json5``).

Every endpoint is checked: one that is not on the loopback interface (``127.0.0.0/8``, ``::1``,
``localhost``, or a local socket) is a :class:`ValueError` unless the caller passes
``allow_non_loopback=True`` (a program whose endpoints come from its user, e.g. a client
connecting to a remote service, or a container health probe connecting to its router).

The protocol package does not depend on Zenoh: :func:`loopback_config` imports it when called.
The service builds its own configuration from ``[zenoh]`` (``solenoid_service.config``), where
multicast scouting is the operator's choice, with :func:`explicit_json5`.
"""

from __future__ import annotations

import ipaddress
import json
from collections.abc import Iterable
from typing import Any

__all__ = [
    "LOCAL_SOCKET_PROTOCOLS",
    "is_loopback_endpoint",
    "check_endpoints",
    "explicit_json5",
    "loopback_json5",
    "loopback_config",
]

#: Zenoh locator protocols that never leave the host (their address is a path, not a host).
LOCAL_SOCKET_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe"})
#: Locator protocols whose address is ``host:port``.
_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
MODES = ("peer", "client", "router")


def is_loopback_endpoint(endpoint: str) -> bool:
    """True if a Zenoh endpoint (``<proto>/<address>[?metadata][#config]``) stays on this host.

    ``tcp/127.0.0.1:7447``, ``udp/[::1]:7447``, ``tcp/localhost:7447`` and
    ``unixsock-stream//tmp/z.sock`` do; ``tcp/0.0.0.0:7447`` (every interface), a LAN address, a
    host name other than ``localhost`` and a serial line do not.
    """
    proto, sep, rest = str(endpoint).partition("/")
    if not sep or not rest:
        return False
    if proto in LOCAL_SOCKET_PROTOCOLS:
        return True
    if proto not in _IP_PROTOCOLS:
        return False
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if address.startswith("["):  # [v6]:port
        host, bracket, _ = address[1:].partition("]")
        if not bracket:
            return False
    else:
        host, colon, _ = address.rpartition(":")
        if not colon:
            return False
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


def check_endpoints(endpoints: Iterable[str], what: str, *, allow_non_loopback: bool = False) -> list[str]:
    """``endpoints`` as a list of strings, each a loopback endpoint unless ``allow_non_loopback``.

    ``what`` names the list in the error (``"listen"``, ``"connect"``). A single string is refused
    rather than read as a sequence of one-character endpoints.
    """
    if isinstance(endpoints, (str, bytes)):
        raise ValueError(f"zenoh {what} endpoints: expected a sequence of endpoints, got the string {endpoints!r}")
    out = []
    for ep in endpoints:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"zenoh {what} endpoint {ep!r}: expected '<proto>/<address>', e.g. 'tcp/127.0.0.1:7447'")
        if not allow_non_loopback and not is_loopback_endpoint(ep):
            raise ValueError(
                f"zenoh {what} endpoint {ep!r} is not on the loopback interface "
                f"(127.0.0.0/8, ::1, localhost or a local socket); pass "
                f"allow_non_loopback=True if it is meant to leave this host"
            )
        out.append(ep)
    return out


def _explicit(
    mode: str,
    listen: Iterable[str],
    connect: Iterable[str],
    multicast_scouting: bool,
    gossip: bool | None,
    allow_non_loopback: bool,
) -> dict[str, Any]:
    if mode not in MODES:
        raise ValueError(f"zenoh mode must be one of {', '.join(MODES)}, got {mode!r}")
    # Both lists are always written: an unset listen makes a peer listen on every interface.
    conf: dict[str, Any] = {
        "mode": mode,
        "listen": {"endpoints": check_endpoints(listen, "listen", allow_non_loopback=allow_non_loopback)},
        "connect": {"endpoints": check_endpoints(connect, "connect", allow_non_loopback=allow_non_loopback)},
        "scouting": {"multicast": {"enabled": bool(multicast_scouting)}},
    }
    if gossip is not None:
        conf["scouting"]["gossip"] = {"enabled": bool(gossip)}
    return conf


def explicit_json5(
    *,
    mode: str = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    multicast_scouting: bool = False,
    gossip: bool | None = None,
    allow_non_loopback: bool = False,
) -> str:
    """JSON5 text of a configuration with exactly these endpoints (JSON is valid JSON5).

    The general form behind :func:`loopback_json5`: multicast scouting as asked, gossip left at
    Zenoh's default when ``gossip`` is ``None``. Everything not named keeps Zenoh's default.
    """
    return json.dumps(_explicit(mode, listen, connect, multicast_scouting, gossip, allow_non_loopback))


def loopback_json5(
    *, mode: str = "peer", listen: Iterable[str] = (), connect: Iterable[str] = (), allow_non_loopback: bool = False
) -> str:
    """JSON5 text of :func:`loopback_config` (no Zenoh needed to build it)."""
    return explicit_json5(
        mode=mode,
        listen=listen,
        connect=connect,
        multicast_scouting=False,
        gossip=False,
        allow_non_loopback=allow_non_loopback,
    )


def loopback_config(
    *, mode: str = "peer", listen: Iterable[str] = (), connect: Iterable[str] = (), allow_non_loopback: bool = False
) -> Any:
    """A ``zenoh.Config`` that listens and connects exactly where told, with no scouting.

    Parameters
    ----------
    mode : {"peer", "client", "router"}
    listen, connect : sequence of str
        Endpoints such as ``"tcp/127.0.0.1:7447"``; both lists are always set (empty: none).
    allow_non_loopback : bool
        Accept endpoints off the loopback interface (default: :class:`ValueError`).

    Returns
    -------
    zenoh.Config
        Multicast scouting and gossip off; everything else at Zenoh's defaults.
    """
    text = loopback_json5(mode=mode, listen=listen, connect=connect, allow_non_loopback=allow_non_loopback)
    import zenoh

    return zenoh.Config.from_json5(text)
