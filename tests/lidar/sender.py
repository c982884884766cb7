"""Send a recording's point packets over UDP at a steady rate, from a process of its own.

``python -m tests.lidar.sender CAPTURE.pcap HOST PORT [--rate PKT_PER_S] [--iface ADDR]``

Used by the live tests and ``make bench``. The schedule is absolute (packet i is due at
i / rate), so a late wake-up is caught up and the mean rate holds.
"""

from __future__ import annotations

import argparse
import socket
import sys
import time

from drivers.pcap import read_udp


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pcap")
    ap.add_argument("host")
    ap.add_argument("port", type=int)
    ap.add_argument("--rate", type=float, default=1600.0, help="packets per second")
    ap.add_argument("--data-port", type=int, default=2368, help="which datagrams of the file")
    ap.add_argument("--iface", default=None, help="local address for multicast")
    ap.add_argument("--repeat", type=int, default=1, help="send the file this many times")
    args = ap.parse_args(argv)
    payloads = [d.payload for d in read_udp(args.pcap, port=args.data_port)]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    if args.iface:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(args.iface))
    period = 1.0 / args.rate
    t0 = time.perf_counter()
    i = 0
    for _ in range(args.repeat):
        for p in payloads:
            wait = t0 + i * period - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            sock.sendto(p, (args.host, args.port))
            i += 1
    sys.stdout.write(f"{i} {time.perf_counter() - t0:.6f}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
