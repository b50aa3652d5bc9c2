"""How the client reaches Zenoh: an endpoint list, JSON5 text, a JSON5 file, or a ready ``zenoh.Config``.

Pure set-up, no session: :func:`zenoh_config` returns the ``zenoh.Config`` that
:class:`~solenoid_client.Client` opens. Zenoh settings are handed to Zenoh as Zenoh spells them
(``insert_json5``, ``Config.from_json5``, ``Config.from_file``); nothing here re-invents them. The
default (endpoints only) is :func:`solenoid_protocol.zenoh_config.explicit_json5`, the block every
package shares.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import zenoh

from solenoid_protocol.zenoh_config import explicit_json5

from .errors import ClientConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # the service's default listen endpoint


def _endpoints(endpoint: str | Sequence[str]) -> list[str]:
    eps = [endpoint] if isinstance(endpoint, str) else list(endpoint)
    if not eps:
        raise ClientConfigError("endpoint: expected at least one Zenoh endpoint such as 'tcp/127.0.0.1:7447'")
    for ep in eps:
        # Zenoh's own parser is lenient about some typos (it retries them forever in the background),
        # so the obvious mistakes are caught here, by name.
        if not isinstance(ep, str) or "/" not in ep or any(c.isspace() for c in ep) or ep.startswith("/"):
            raise ClientConfigError(
                f"endpoint: {ep!r} is not a Zenoh endpoint '<protocol>/<address>', e.g. 'tcp/127.0.0.1:7447'"
            )
    return eps


def zenoh_config(
    endpoint: str | Sequence[str] | None = None, config: zenoh.Config | str | os.PathLike | None = None
) -> zenoh.Config:
    """The ``zenoh.Config`` for a client session.

    Parameters
    ----------
    endpoint : str or sequence of str, optional
        Zenoh endpoint(s) to connect to, e.g. ``"tcp/127.0.0.1:7447"``. Without ``config`` the session
        is a peer that connects there, listens nowhere and does no multicast scouting (no packet goes
        anywhere it was not told to). With ``config`` they replace its ``connect/endpoints``.
    config : zenoh.Config, str or path, optional
        A ``zenoh.Config`` (used as given), JSON5 text (a ``str`` whose first non-blank character is
        ``{``), or the path of a JSON5 file (a ``pathlib.Path`` or any other ``str``).

    Neither given: connect to :data:`DEFAULT_ENDPOINT`.
    """
    if config is None:
        # The service may be another host's: the endpoints are the user's, checked for form only.
        # Gossip stays at Zenoh's default, as it always was here.
        text = explicit_json5(
            mode="peer",
            connect=_endpoints(DEFAULT_ENDPOINT if endpoint is None else endpoint),
            multicast_scouting=False,
            allow_non_loopback=True,
        )
        try:
            return zenoh.Config.from_json5(text)
        except zenoh.ZError as err:
            raise ClientConfigError(f"endpoint: {err}") from err
    if isinstance(config, zenoh.Config):
        conf = config
    elif isinstance(config, str) and config.lstrip().startswith("{"):
        try:
            conf = zenoh.Config.from_json5(config)
        except zenoh.ZError as err:
            raise ClientConfigError(f"config: invalid Zenoh JSON5: {err}") from err
    elif isinstance(config, (str, os.PathLike)):
        path = Path(config)
        if not path.is_file():
            raise ClientConfigError(f"config: no such Zenoh configuration file: {path}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as err:
            raise ClientConfigError(f"config: {path}: {err}") from err
    else:
        raise ClientConfigError(
            f"config: expected a zenoh.Config, JSON5 text or a file path, got {type(config).__name__}"
        )
    if endpoint is not None:
        _insert(conf, "connect/endpoints", json.dumps(_endpoints(endpoint)))
    return conf


def _insert(conf: zenoh.Config, key: str, value: str) -> None:
    try:
        conf.insert_json5(key, value)
    except zenoh.ZError as err:
        raise ClientConfigError(f"config: {key} = {value}: {err}") from err
