"""sd_notify over a datagram socket the test owns."""

import os
import socket

from solenoid_service.runtime.sdnotify import SystemdNotifier


def test_notify_messages_reach_the_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(2)
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.enabled and n.watchdog_interval_s() == 1.0
    n.ready("1 board")
    assert srv.recv(4096) == b"READY=1\nSTATUS=1 board"
    n.watchdog()
    assert srv.recv(4096) == b"WATCHDOG=1"
    n.stopping()
    assert srv.recv(4096) == b"STOPPING=1"
    srv.close()


def test_without_socket_everything_is_a_noop():
    n = SystemdNotifier({})
    assert not n.enabled and n.watchdog_interval_s() is None
    assert n.ready() is False


def test_watchdog_for_another_pid_is_ignored():
    n = SystemdNotifier({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
    assert n.watchdog_interval_s() is None
