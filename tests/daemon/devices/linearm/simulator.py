"""A simulated linearm on a Unix socket: joints integrate the commanded velocities, within
their limits, and stop when told to hold. Serves one client at a time, on a thread."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Sequence

from . import protocol


class LineArmSimulator:
    def __init__(self, path: str, start: Sequence[float], limits: Sequence[tuple[float, float]]
                 ) -> None:
        self.path = path
        self.positions = [float(p) for p in start]
        self.limits = list(limits)
        self.velocities = [0.0] * len(self.positions)
        self.moves: list[list[float]] = []  # every MOVE received
        self._t = time.monotonic()
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.bind(path)
        self._sock.listen(1)
        self._sock.settimeout(0.05)

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        for i, (lo, hi) in enumerate(self.limits):
            self.positions[i] = min(hi, max(lo, self.positions[i] + self.velocities[i] * dt))

    def answer(self, line: bytes) -> bytes:
        try:
            verb, values = protocol.parse_line(line)
        except protocol.LineProtocolError as exc:
            return f"ERR {exc}\n".encode()
        self._advance()
        if verb == "HELLO":
            return protocol.request("LINEARM", len(self.positions))
        if verb == "READ":
            return protocol.state_reply(self.positions, self.velocities)
        if verb == "MOVE" and len(values) == len(self.positions):
            self.velocities = values
            self.moves.append(values)
            return b"OK\n"
        if verb in ("HOLD", "TORQUE"):
            self.velocities = [0.0] * len(self.positions)
            return b"OK\n"
        return b"ERR unknown request\n"

    def serve(self) -> None:
        """Until `stop()`."""
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            with conn, conn.makefile("rb") as lines:
                conn.settimeout(None)
                for line in lines:
                    conn.sendall(self.answer(line.rstrip()))
                    if self._stop.is_set():
                        break
        self._sock.close()

    def stop(self) -> None:
        self._stop.set()
