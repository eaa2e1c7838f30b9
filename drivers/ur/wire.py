"""The UR controller's wire, in pure Python: a bounded RTDE handshake, the dashboard server, RTDE codes.

Used by the backend (drivers.ur.robot: every connect starts with probe_rtde) and by the loopback simulator
(drivers.sim.ur_controller reads its RTDE streams with recv_exact), so neither needs ur-rtde for this.
ur-rtde's constructors have no timeout of their own and hold the GIL (a listener on 30004 that never answers
keeps RTDEReceiveInterface() waiting forever), so every connection is first probed here, within a bound;
the handshake also reads the controller's version (10.x: its control program is the operator's).
"""

from __future__ import annotations

import socket
import struct
import time

from drivers.base import DriverError, SafetyMode, one_line
from drivers.ur.errors import HandshakeTimeout, Unreachable

# UR joint speed / acceleration range accepted by the control script (ur-rtde checks the same range)
UR_MAX_SPEED_RAD_S = 3.14
UR_MAX_ACCEL_RAD_S2 = 40.0
# RTDE safety_mode and robot_mode codes (RTDE guide)
SAFETY_MODES = {1: SafetyMode.NORMAL, 2: SafetyMode.REDUCED, 3: SafetyMode.PROTECTIVE_STOP,
                4: SafetyMode.FAULT, 5: SafetyMode.PROTECTIVE_STOP, 6: SafetyMode.EMERGENCY_STOP,
                7: SafetyMode.EMERGENCY_STOP, 8: SafetyMode.FAULT, 9: SafetyMode.FAULT, 10: SafetyMode.FAULT,
                12: SafetyMode.PROTECTIVE_STOP, 13: SafetyMode.PROTECTIVE_STOP}
ROBOT_MODES = {-1: "no_controller", 0: "disconnected", 1: "confirm_safety", 2: "booting", 3: "power_off",
               4: "power_on", 5: "idle", 6: "backdrive", 7: "running", 8: "updating_firmware"}
RUNTIME_STATES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
PLAYING = 2
PAUSED = 4
RTDE_PORT = 30004
DASHBOARD_PORT = 29999  # 3.x / 5.x only: PolyScope X (10.x) has no dashboard server
DASHBOARD_TIMEOUT_S = 2.0


def ur_one_line(exc: BaseException) -> str:
    """one_line without the "Error: " ur-rtde puts before its C++ messages."""
    return one_line(exc).removeprefix("Error: ")


def _recv_message(sock: socket.socket, kind: str) -> bytes:
    """The payload of the next RTDE message of `kind` (others, e.g. text messages, are skipped)."""
    while True:
        head = recv_exact(sock, 3)
        size, got = struct.unpack(">HB", head)
        payload = recv_exact(sock, size - 3) if size > 3 else b""
        if chr(got) == kind:
            return payload


def recv_exact(sock: socket.socket, n: int) -> bytes:
    """Exactly n bytes of an RTDE stream (also the loopback controller's reader); ConnectionError at EOF."""
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("the controller closed the connection")
        buf += chunk
    return bytes(buf)


def probe_rtde(host: str, timeout_s: float) -> tuple[int, int, int, int]:
    """The controller's software version from an RTDE handshake bounded by timeout_s (connect included).

    ur-rtde's constructors have no bound of their own (a listener that never answers holds the receive
    constructor forever, in C++, with the GIL), so every connection is first probed here.
    """
    where = f"the UR controller at {host} (RTDE port {RTDE_PORT})"
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host, RTDE_PORT), timeout=timeout_s) as sock:
            sock.settimeout(max(deadline - time.monotonic(), 0.05))
            sock.sendall(struct.pack(">HBH", 5, ord("V"), 2))
            if _recv_message(sock, "V")[:1] != b"\x01":
                raise DriverError(f"{where} refused RTDE protocol version 2: is it a UR controller?")
            sock.settimeout(max(deadline - time.monotonic(), 0.05))
            sock.sendall(struct.pack(">HB", 3, ord("v")))
            major, minor, bugfix, build = struct.unpack(">IIII", _recv_message(sock, "v")[:16])
    except TimeoutError:
        raise HandshakeTimeout(f"{where} did not answer the RTDE handshake within {timeout_s:.3g} s "
                          "(frozen, busy, or not a UR controller)") from None
    except (OSError, ConnectionError, struct.error) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else ur_one_line(exc)
        raise Unreachable(f"cannot connect to {where}: {reason}; check it is on and the address") from None
    return major, minor, bugfix, build


def dashboard_query(host: str, command: str, timeout_s: float = DASHBOARD_TIMEOUT_S) -> str:
    """One command on the controller's dashboard server (port 29999), its one-line answer; the whole
    exchange (connect, welcome line, answer) bounded by timeout_s. OSError / ConnectionError on failure."""
    deadline = time.monotonic() + timeout_s
    with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout_s) as sock, \
            sock.makefile("rb") as rfile:

        def line() -> str:
            sock.settimeout(max(deadline - time.monotonic(), 0.05))
            raw = rfile.readline()
            if not raw:
                raise ConnectionError("the dashboard server closed the connection")
            return raw.decode(errors="replace").strip()

        line()  # "Connected: Universal Robots Dashboard Server"
        sock.sendall(command.encode() + b"\n")
        return line()
