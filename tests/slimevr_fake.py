"""A fake SlimeVR tracker for the tests, written from the protocol (big-endian
``i32 type | i64 packet number | body``; docs/gateways.md), not from either
project's code: it builds its datagrams with ``struct`` by hand, so the
gateway's parser is checked against an independent writer."""
from __future__ import annotations

import socket
import struct

import numpy as np


def header(kind: int, number: int) -> bytes:
    return struct.pack(">iq", kind, number)


def handshake_body(mac: bytes, firmware: bytes = b"0.5.0", protocol: int = 19) -> bytes:
    return (struct.pack(">iiiiiii", 4, 11, 2, 0, 0, 0, protocol)
            + bytes([len(firmware)]) + firmware + mac)


def rotation_body(sensor: int, q_wxyz, data_type: int = 1, accuracy: int = 3) -> bytes:
    w, x, y, z = (float(v) for v in q_wxyz)
    return struct.pack(">BBffffB", sensor, data_type, x, y, z, w, accuracy)


def sensor_info_body(sensor: int, position: int | None, status: int = 1) -> bytes:
    base = struct.pack(">BBBHB", sensor, status, 11, 0, 1)
    return base if position is None else base + bytes([position, 1])


class FakeTracker:
    """One tracker (an ESP with one or more sensors) on its own UDP socket."""

    def __init__(self, server: tuple[str, int], mac: bytes, positions: dict[int, int | None]):
        self.server = server
        self.mac = mac
        self.positions = positions
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.0)
        self.number = 0
        self.received: list[bytes] = []

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def send(self, kind: int, body: bytes = b"", number: int | None = None) -> None:
        if number is None:
            self.number += 1
            number = self.number
        self.sock.sendto(header(kind, number) + body, self.server)

    def raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.server)

    def hello(self) -> None:
        """Handshake (numbered 0, as a tracker that just started) and sensor infos."""
        self.number = 0
        self.send(3, handshake_body(self.mac), number=0)
        for sensor, position in self.positions.items():
            self.send(15, sensor_info_body(sensor, position))

    def rotate(self, quats: dict[int, np.ndarray], bundle: str | None = None) -> None:
        """One reading per sensor: single packets, or one bundle ("full", "compact")."""
        bodies = [rotation_body(s, q) for s, q in quats.items()]
        if bundle is None:
            for body in bodies:
                self.send(17, body)
        elif bundle == "full":
            self.send(100, b"".join(struct.pack(">hi", 4 + len(b), 17) + b for b in bodies))
        else:
            self.send(101, b"".join(struct.pack(">BB", 1 + len(b), 17) + b for b in bodies))

    def pump(self) -> list[bytes]:
        """Read what the server sent; echo its pings (as the firmware does)."""
        got = []
        while True:
            try:
                data = self.sock.recv(2048)
            except (BlockingIOError, OSError):
                break
            got.append(data)
            if len(data) >= 16 and struct.unpack_from(">i", data)[0] == 10:
                self.send(10, data[12:16])
        self.received += got
        return got

    def close(self) -> None:
        self.sock.close()
