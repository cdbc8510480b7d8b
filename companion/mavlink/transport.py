"""Bytes to and from a MAVLink peer: UDP, TCP or a serial port through a pymavlink connection
string, one datagram per frame on UDP. No protocol state (that is
:class:`companion.mavlink.link.CompanionLink`'s)."""

from __future__ import annotations

import select
import time

from protocols.mavlink_frames import split_frames


class Transport:
    """Bytes to and from a MAVLink peer through a pymavlink connection string.

    ``udpin:HOST:PORT`` (listen, answer whoever sent), ``udpout:HOST:PORT`` (send first: what the
    built-in SITL and MAVProxy ``--out`` ports expect), ``tcp:HOST:PORT`` (ArduPilot SITL's
    serial ports 5760, 5762, ...), ``tcpin:``, or a serial device ``/dev/ttyUSB0[,BAUD]``.
    Uses ``pymavlink.mavutil.mavlink_connection`` for the socket / port only. ``datagram`` tells
    whether each read is a whole number of frames (UDP) or a piece of a stream.
    """

    def __init__(self, url: str, *, source_system: int = 1, source_component: int = 191, baud: int = 115200):
        from pymavlink import mavutil

        self.url = url
        self.datagram = url.startswith(("udpin:", "udpout:", "udp:", "udpbcast:"))
        self.conn = mavutil.mavlink_connection(
            url, source_system=source_system, source_component=source_component, baud=baud, autoreconnect=True
        )
        self.write_errors = 0

    def fileno(self) -> int | None:
        return getattr(self.conn, "fd", None)

    def read(self, timeout: float) -> list[bytes]:
        """Wait up to ``timeout`` s for input; return what is there (datagrams or stream chunks)."""
        fd = self.fileno()
        if fd is not None:
            try:
                r, _, _ = select.select([fd], [], [], max(0.0, timeout))
            except (OSError, ValueError):
                return []
            if not r:
                return []
        elif timeout > 0:
            time.sleep(min(timeout, 0.005))
        out: list[bytes] = []
        for _ in range(256):
            try:
                data = self.conn.recv(65535)
            except (OSError, ValueError):
                break
            if not data:
                break
            out.append(bytes(data) if not isinstance(data, str) else data.encode("latin-1"))
            if not self.datagram:
                break
        return out

    def write(self, data: bytes) -> None:
        if not data:
            return
        try:
            if self.datagram:
                # one datagram per frame, as autopilots and routers send them
                for frame in split_frames(data):
                    self.conn.write(frame)
            else:
                self.conn.write(data)
        except (OSError, ValueError):
            self.write_errors += 1

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:
            pass
