"""systemd's notification protocol (sd_notify(3)), in a few lines and no dependency: a datagram of
``KEY=VALUE`` lines to the AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a leading ``@`` is the
abstract namespace).

With the unit's ``Type=notify`` the service says ``READY=1`` once its control loop runs (the
kernels are loaded and the link is open) and ``STOPPING=1`` when it shuts down; with
``WatchdogSec=`` systemd sets ``$WATCHDOG_USEC`` and the service sends ``WATCHDOG=1`` from its loop
at half that period (:meth:`Notifier.tick`), so a loop that hangs is killed and restarted
(``Restart=on-failure``). ``STATUS=`` carries the engagement state, shown by ``systemctl status``.
Without ``$NOTIFY_SOCKET`` (not started by systemd) every call does nothing.
"""

from __future__ import annotations

import math
import os
import socket


class Notifier:
    """``env``: the environment to read (default ``os.environ``); ``clock``: seconds (monotonic)."""

    def __init__(self, env: dict[str, str] | None = None):
        env = dict(os.environ if env is None else env)
        addr = env.get("NOTIFY_SOCKET", "")
        self.address = ("\0" + addr[1:]) if addr.startswith("@") else addr
        self.sent = 0
        self.errors = 0
        self.watchdogs = 0
        self._sock: socket.socket | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        try:
            period = int(usec) / 1e6
        except ValueError:
            period = 0.0
        if pid and pid != str(os.getpid()):
            period = 0.0  # the watchdog is someone else's
        self.watchdog_s = period / 2.0 if period > 0 else math.inf
        self._next = -math.inf
        self._status = ""

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def notify(self, text: str) -> bool:
        """Send one notification (``KEY=VALUE`` lines); False when not under systemd or it failed."""
        if not self.address:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.sendto(text.encode(), self.address)
            self.sent += 1
            return True
        except OSError:
            self.errors += 1
            return False

    def ready(self, status: str = "") -> None:
        self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    def tick(self, now: float, status: str = "") -> None:
        """From the service loop: ``WATCHDOG=1`` when due; ``STATUS=`` when it changed."""
        if not self.address:
            return
        parts = []
        if now >= self._next and math.isfinite(self.watchdog_s):
            parts.append("WATCHDOG=1")
            self.watchdogs += 1
            self._next = now + self.watchdog_s
        if status and status != self._status:
            parts.append(f"STATUS={status}")
            self._status = status
        if parts:
            self.notify("\n".join(parts))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
