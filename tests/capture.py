"""A packet capture on one interface, for the tests that look at what crosses the wire.

Run as ``python tests/capture.py IFACE OUT`` (inside a namespace: ``ip netns exec NS ...``):
waits up to 30 s for IFACE to exist and be up, then appends every frame seen on it (both
directions, an ``AF_PACKET`` raw socket, so root) to OUT as a 4-byte big-endian length and the
frame, until SIGTERM and all it had queued is read, or until IFACE goes (the run removed its
namespaces); then prints how many frames the kernel dropped for want of buffer.
``tcp_payloads`` is the reading side: the TCP payload bytes of the frames to or from a port.
"""

from __future__ import annotations

import errno
import signal
import socket
import struct
import sys
import time
from pathlib import Path

ETH_P_ALL = 0x0003
SO_RCVBUFFORCE = 33  # Linux's, as root: past net.core.rmem_max
SOL_PACKET, PACKET_STATISTICS = 263, 6


IFF_UP = 0x1


def _is_up(iface: str) -> bool:
    try:
        return bool(int(Path(f"/sys/class/net/{iface}/flags").read_text(), 16) & IFF_UP)
    except FileNotFoundError:  # not made yet
        return False


def capture(iface: str, out: Path) -> None:
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda signum, _f: stop.append(signum))
    deadline = time.monotonic() + 30
    # bound only once the interface is up: a socket bound to it while down holds ENETDOWN as
    # its error, and its first recv ends the capture, even after a second bind once it is up
    # (the bridge of one suite run: "dropped 0" and not a frame)
    while not _is_up(iface):
        if time.monotonic() > deadline:
            raise TimeoutError(f"{iface} is not up")
        time.sleep(0.02)
    sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
    # a burst of critics overflows the default buffer: frames would be lost to the capture
    sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 64 << 20)
    sock.bind((iface, 0))
    sock.settimeout(0.2)
    with out.open("ab") as f:
        print("capturing", flush=True)
        while True:
            try:
                frame = sock.recv(262144)
            except TimeoutError:
                if stop:  # and everything queued before it read: a loaded machine lags
                    break
                continue
            except OSError as e:  # the interface is gone: the run ended and removed it
                if e.errno in (errno.ENETDOWN, errno.ENODEV, errno.ENXIO):
                    break
                raise
            f.write(struct.pack(">I", len(frame)) + frame)
            f.flush()
    # frames the kernel could not queue for this socket since it was opened
    _, dropped = struct.unpack("II", sock.getsockopt(SOL_PACKET, PACKET_STATISTICS, 8))
    print(f"dropped {dropped}", flush=True)


def frames(path: Path) -> list[bytes]:
    data, out, i = path.read_bytes(), [], 0
    while i + 4 <= len(data):
        (n,) = struct.unpack(">I", data[i : i + 4])
        out.append(data[i + 4 : i + 4 + n])
        i += 4 + n
    return out


def tcp_payloads(path: Path, port: int) -> list[bytes]:
    """The TCP payload of every IPv4 frame of the capture to or from ``port``."""
    out = []
    for frame in frames(path):
        if len(frame) < 34 or frame[12:14] != b"\x08\x00":
            continue
        ihl = (frame[14] & 0x0F) * 4
        if frame[23] != 6:  # not TCP
            continue
        tcp = 14 + ihl
        sport, dport = struct.unpack(">HH", frame[tcp : tcp + 4])
        if port not in (sport, dport):
            continue
        total = struct.unpack(">H", frame[16:18])[0]
        start = tcp + (frame[tcp + 12] >> 4) * 4
        payload = frame[start : 14 + total] if total else frame[start:]
        if payload:
            out.append(payload)
    return out


if __name__ == "__main__":
    capture(sys.argv[1], Path(sys.argv[2]))
