"""Prepare a fresh network namespace for the test suite, then exec the command.

Run as the first thing inside ``unshare --net``: brings ``lo`` up and routes
multicast (224.0.0.0/4) to ``lo``, so python-can's ``udp_multicast`` bus and
Zenoh on 127.0.0.1 work while no packet can leave the namespace (it has no other
interface). Uses ioctls rather than iproute2 so a machine with only python3 works.
"""

from __future__ import annotations

import fcntl
import os
import socket
import struct
import sys

SIOCGIFFLAGS = 0x8913
SIOCSIFFLAGS = 0x8914
SIOCADDRT = 0x890B
IFF_UP = 0x1
RTF_UP = 0x1


def lo_up(sock: socket.socket) -> None:
    ifr = struct.pack("16sH14s", b"lo", 0, b"\0" * 14)
    flags = struct.unpack("16sH14s", fcntl.ioctl(sock, SIOCGIFFLAGS, ifr))[1]
    fcntl.ioctl(sock, SIOCSIFFLAGS, struct.pack("16sH14s", b"lo", flags | IFF_UP, b"\0" * 14))


def multicast_route_on_lo(sock: socket.socket) -> None:
    def sockaddr(ip: str) -> bytes:
        return struct.pack("HH4s8s", socket.AF_INET, 0, socket.inet_aton(ip), b"\0" * 8)

    dev = b"lo\0"
    dev_buf = __import__("ctypes").create_string_buffer(dev)
    dev_ptr = __import__("ctypes").addressof(dev_buf)
    # struct rtentry (x86_64): rt_pad1, rt_dst, rt_gateway, rt_genmask, rt_flags,
    # rt_pad2, rt_pad3, rt_pad4..., rt_metric, rt_dev, rt_mtu, rt_window, rt_irtt
    rt = struct.pack(
        "L16s16s16sHhLPhPLLH",
        0,
        sockaddr("224.0.0.0"),
        sockaddr("0.0.0.0"),
        sockaddr("240.0.0.0"),
        RTF_UP,
        0,
        0,
        0,
        0,
        dev_ptr,
        0,
        0,
        0,
    )
    try:
        fcntl.ioctl(sock, SIOCADDRT, rt)
    except FileExistsError:
        pass


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: netns_setup.py COMMAND [ARGS...]", file=sys.stderr)
        return 2
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        lo_up(sock)
        multicast_route_on_lo(sock)
    os.execvp(argv[0], argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
