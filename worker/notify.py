"""systemd's sd_notify, without libsystemd: datagrams to $NOTIFY_SOCKET.

A Type=notify unit with WatchdogSec= needs READY=1 once the worker is serving, WATCHDOG=1 more
often than the watchdog interval, and shows STATUS= in `systemctl status`. Without
$NOTIFY_SOCKET (run by hand, in tests) every call is a no-op. A socket path starting with '@'
is in the abstract namespace. Sending never raises: a lost notification must not stop the
measurements (systemd restarts a worker whose watchdog it does not hear).
"""

from __future__ import annotations

import os
import socket

NOTIFY_ENV = "NOTIFY_SOCKET"
WATCHDOG_ENV = "WATCHDOG_USEC"


class Notifier:
    def __init__(self, address: str | None = None):
        address = os.environ.get(NOTIFY_ENV) if address is None else address
        self.address: str | None = None
        if address:
            self.address = "\0" + address[1:] if address.startswith("@") else address
        self.sock: socket.socket | None = None
        self.last_error: str | None = None
        self.sent = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, *fields: str) -> bool:
        """One datagram of KEY=VALUE lines; False when it could not be sent (or no socket)."""
        if self.address is None:
            return False
        try:
            if self.sock is None:
                self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self.sock.setblocking(False)
            self.sock.sendto("\n".join(fields).encode("utf-8"), self.address)
        except OSError as exc:
            self.last_error = f"{NOTIFY_ENV}: {exc.strerror or exc}"
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.send("READY=1", *([f"STATUS={_line(status)}"] if status else []))

    def watchdog(self, status: str | None = None) -> bool:
        return self.send("WATCHDOG=1", *([f"STATUS={_line(status)}"] if status else []))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={_line(text)}")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def watchdog_interval_s(default_s: float = 1.0) -> float:
    """How often to send WATCHDOG=1: half of systemd's WatchdogSec=, at most default_s."""
    try:
        usec = int(os.environ.get(WATCHDOG_ENV, "0"))
    except ValueError:
        usec = 0
    return min(default_s, usec / 2e6) if usec > 0 else default_s


def _line(text: str) -> str:
    return " ".join(text.split())
