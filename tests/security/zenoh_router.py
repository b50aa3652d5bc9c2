"""Stand-in for zenohd: a router-mode session of the Python binding, from a Zenoh config file.

The official zenohd image cannot run here, so the secured tests run this instead: the same
routing and the same access-control and TLS code of the Zenoh release the binding is built from,
configured by the same file (deploy/zenoh/router-secure.json5). It prints "ready" once it
listens and exits 0 on SIGTERM or SIGINT.
"""

from __future__ import annotations

import signal
import sys
import threading

import zenoh


def main(config_path: str) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    zenoh.init_log_from_env_or("warn")  # TLS handshake refusals are logged at WARN: the tests read them
    with zenoh.open(zenoh.Config.from_file(config_path)):
        print("ready", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
